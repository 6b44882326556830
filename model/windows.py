"""Sliding-window inference (paper Sec. 3.4, Eq. 9), metric scale matching (Sec. 3.5,
Eqs. 10-11) and the streaming API shared by the node, replay and bench.

numpy in, numpy out; torch is used only inside `WindowPredictor`.

Shapes: N query tracks, M supporting tracks, W window length, S stride, T frames.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from seurat_ros.model.lifting.fusion import CausalFusion, FusionParams, lookahead_init

# ----------------------------------------------------------------------------------------
# Supporting grid
# ----------------------------------------------------------------------------------------
def select_support_grid(
    uv: np.ndarray,
    vis: np.ndarray,
    alive: np.ndarray,
    height: int,
    width: int,
    grid: int = 24,
) -> np.ndarray:
    """Pick one dense track per cell of a `grid` x `grid` partition of the image.

    uv (M, 2) pixels at one frame, vis (M,) bool, alive (M,) bool. The image spans
    [-0.5, width - 0.5] x [-0.5, height - 0.5] (OpenCV pixel centres); cell (r, c) covers
    rows r*height/grid .. (r+1)*height/grid of that span and its centre is
    ((c + 0.5) * width / grid - 0.5, (r + 0.5) * height / grid - 0.5).

    Returns (grid*grid,) int64, row-major over cells: the index of the track that is visible
    (and alive, finite, inside the image) at this frame and lies in the cell nearest its centre
    (ties: the lower index), or -1 where the cell holds no such track.
    """
    uv = np.asarray(uv)
    vis = np.asarray(vis, dtype=bool)
    alive = np.asarray(alive, dtype=bool)
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise ValueError(f"uv must be (M, 2), got {uv.shape}")
    m = uv.shape[0]
    if vis.shape != (m,) or alive.shape != (m,):
        raise ValueError(f"vis and alive must be ({m},), got {vis.shape} and {alive.shape}")
    if int(height) <= 0 or int(width) <= 0 or int(grid) <= 0:
        raise ValueError(f"height, width and grid must be positive, got {height}, {width}, {grid}")
    height, width, grid = int(height), int(width), int(grid)
    out = np.full(grid * grid, -1, dtype=np.int64)
    if m == 0:
        return out
    x = uv[:, 0].astype(np.float64) + 0.5  # (M,) in [0, width]
    y = uv[:, 1].astype(np.float64) + 0.5
    ok = vis & alive & np.isfinite(x) & np.isfinite(y)
    ok &= (x >= 0.0) & (x <= width) & (y >= 0.0) & (y <= height)
    idx = np.flatnonzero(ok)  # (K,)
    if idx.size == 0:
        return out
    cw, ch = width / grid, height / grid
    col = np.minimum((x[idx] / cw).astype(np.int64), grid - 1)  # (K,)
    row = np.minimum((y[idx] / ch).astype(np.int64), grid - 1)
    dist2 = (x[idx] - (col + 0.5) * cw) ** 2 + (y[idx] - (row + 0.5) * ch) ** 2
    cell = row * grid + col  # (K,)
    order = np.lexsort((idx, dist2, cell))  # by cell, then distance, then index
    cell_sorted = cell[order]
    first = np.ones(order.size, dtype=bool)
    first[1:] = cell_sorted[1:] != cell_sorted[:-1]
    out[cell_sorted[first]] = idx[order[first]]
    return out


def fill_empty_cells(sel: np.ndarray) -> np.ndarray:
    """(G,) selection with -1 for empty cells -> (G,) with empty cells repeating the chosen
    tracks cyclically (deterministic; training repeats chosen tracks at random), so M = G as in
    training. An all-empty selection is returned unchanged (the caller falls back)."""
    sel = np.asarray(sel, dtype=np.int64)
    ok = sel[sel >= 0]
    if ok.size == 0 or ok.size == sel.size:
        return sel
    out = sel.copy()
    missing = np.flatnonzero(sel < 0)
    out[missing] = ok[np.arange(missing.size) % ok.size]
    return out


# ----------------------------------------------------------------------------------------
# Window inputs
# ----------------------------------------------------------------------------------------
def _last_index(mask: np.ndarray) -> np.ndarray:
    """mask (W, N) -> (W, N) index of the last True at or before each frame, -1 if none."""
    ar = np.arange(mask.shape[0])[:, None]
    return np.maximum.accumulate(np.where(mask, ar, -1), axis=0)


def _next_index(mask: np.ndarray) -> np.ndarray:
    """mask (W, N) -> (W, N) index of the first True at or after each frame, -1 if none."""
    w = mask.shape[0]
    ar = np.arange(w)[:, None]
    idx = np.minimum.accumulate(np.where(mask, ar, w)[::-1], axis=0)[::-1]
    return np.where(idx >= w, -1, idx)


def prepare_window(
    uv: np.ndarray,
    vis: np.ndarray,
    known: np.ndarray,
    prev_vis_uv: np.ndarray | None = None,
    prev_known_uv: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Model inputs of one window from per-frame observations (the same fill as training).

    uv (W, N, 2) tracker positions (anything where not `known`), vis (W, N) bool, known (W, N)
    bool: the track is in the frame's input. prev_vis_uv / prev_known_uv (N, 2): the last
    visible / last known position before the window (NaN or None: none).

    A frame where the track is not visible takes, in order of preference: the last visible
    position (this window or before it); the first visible position later in the window; the
    last known (tracker) position; the first known position later in the window; 0.

    Returns q_uv (N, W, 2) float32 finite, q_vis (N, W) bool.
    """
    uv = np.asarray(uv, dtype=np.float32)
    w, n = np.asarray(known).shape
    if uv.shape != (w, n, 2):
        raise ValueError(f"uv must be {(w, n, 2)}, got {uv.shape}")
    known = np.asarray(known, dtype=bool) & np.isfinite(uv).all(-1)
    vis = np.asarray(vis, dtype=bool) & known
    if vis.shape != (w, n):
        raise ValueError(f"vis must be {(w, n)}, got {vis.shape}")
    prev_v = _prev(prev_vis_uv, n)
    prev_k = _prev(prev_known_uv, n)
    out = np.zeros((w, n, 2), np.float32)
    done = np.zeros((w, n), bool)

    def take(idx: np.ndarray) -> None:  # idx (W, N) frame indices, -1 = none
        sel = (idx >= 0) & ~done
        tt, nn = np.nonzero(sel)
        out[tt, nn] = uv[idx[tt, nn], nn]
        done[sel] = True

    def take_prev(prev: np.ndarray) -> None:  # prev (N, 2) NaN = none
        sel = ~done & np.isfinite(prev).all(-1)[None, :]
        tt, nn = np.nonzero(sel)
        out[tt, nn] = prev[nn]
        done[sel] = True

    take(_last_index(vis))
    take_prev(prev_v)
    take(_next_index(vis))
    take(_last_index(known))
    take_prev(prev_k)
    take(_next_index(known))
    return np.ascontiguousarray(out.transpose(1, 0, 2)), np.ascontiguousarray(vis.T)


def _prev(prev: np.ndarray | None, n: int) -> np.ndarray:
    if prev is None:
        return np.full((n, 2), np.nan, np.float32)
    prev = np.asarray(prev, dtype=np.float32)
    if prev.shape != (n, 2):
        raise ValueError(f"previous positions must be {(n, 2)}, got {prev.shape}")
    return prev


def prepare_support(
    uv: np.ndarray,
    vis: np.ndarray,
    known: np.ndarray,
    height: int,
    width: int,
    grid: int = 24,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Supporting tracks of one window: grid selection at the window's first frame, then those
    tracks followed through the window (occluded / missing frames filled as for queries).

    uv (W, M, 2), vis (W, M), known (W, M) dense per-window observations of the candidates.
    Returns (index (M',) into M, s_uv (M', W, 2) float32, s_vis (M', W) bool); M' = grid*grid
    (empty cells repeat chosen tracks), or 0 when no candidate is visible at frame 0.
    """
    uv = np.asarray(uv, dtype=np.float32)
    known = np.asarray(known, dtype=bool)
    vis = np.asarray(vis, dtype=bool) & known
    sel = fill_empty_cells(select_support_grid(uv[0], vis[0], known[0], height, width, grid))
    sel = sel[sel >= 0]
    s_uv, s_vis = prepare_window(uv[:, sel], vis[:, sel], known[:, sel])
    return sel, s_uv, s_vis


# ----------------------------------------------------------------------------------------
# Eq. 9 chaining (shared arithmetic of the offline and the streaming paths)
# ----------------------------------------------------------------------------------------
def check_window_stride(window: int, stride: int) -> tuple[int, int]:
    window, stride = int(window), int(stride)
    if window < 1:
        raise ValueError(f"window={window} must be >= 1")
    if not 1 <= stride <= window:
        raise ValueError(f"stride={stride} must be in 1..window ({window})")
    return window, stride


def link_index(window: int, stride: int) -> int:
    """Local frame of window k through which the chain passes to window k+1.

    Frame S of window k is frame 0 of window k+1 (paper Eq. 9). With S == W the windows do not
    overlap: the link goes through the last frame, i.e. the one-frame step between windows is
    taken as no depth change (the only approximation; use S < W for exact chaining)."""
    return stride if stride < window else window - 1


def num_windows(num_frames: int, window: int, stride: int) -> int:
    """Windows a stream of T frames runs: the full windows k (kS + W <= T), plus one last
    window (padded by repeating the last frame) when frames after the last full window remain."""
    t = int(num_frames)
    if t <= 0:
        return 0
    full = (t - window) // stride + 1 if t >= window else 0
    if full == 0 or t > (full - 1) * stride + window:
        return full + 1
    return full


def decided_window(t: np.ndarray | int, stride: int, windows: int) -> np.ndarray:
    """The window that decides frame t: the last window containing it (Eq. 9's k)."""
    return np.minimum(np.asarray(t) // stride, windows - 1)


def chain_windows(
    log_ratios: list[np.ndarray],
    first: np.ndarray,
    known: np.ndarray,
    window: int,
    stride: int,
) -> np.ndarray:
    """Eq. 9 offline: per-window log ratios -> (T, N) ratio of each track to its first frame.

    log_ratios[k] (N, W): window k (starting at frame k*S; the last one may be padded) predicted
    for all N tracks relative to its frame 0; K = len(log_ratios) must be
    `num_windows(T, W, S)`. first (N,) int: the track's first frame (ratio 1 there).
    known (T, N) bool: frames at which a ratio is wanted (NaN elsewhere and before `first`).

    Frame t is decided by window k = min(t // S, K-1): log r(t) = base_k + l^k[t - kS], where a
    track starts in window k0 = min(first // S, K-1) with base = -l^k0[first - k0 S] and
    base_{k+1} = base_k + l^k[link_index(W, S)].
    """
    window, stride = check_window_stride(window, stride)
    known = np.asarray(known, dtype=bool)
    t_all, n = known.shape
    k_all = num_windows(t_all, window, stride)
    if len(log_ratios) != k_all:
        raise ValueError(f"{t_all} frames with W={window}, S={stride} need {k_all} windows, got {len(log_ratios)}")
    first = np.asarray(first, dtype=np.int64)
    if first.shape != (n,):
        raise ValueError(f"first must be ({n},), got {first.shape}")
    out = np.full((t_all, n), np.nan, np.float32)
    if t_all == 0 or n == 0:
        return out
    k0 = decided_window(np.clip(first, 0, t_all - 1), stride, k_all)  # (N,)
    base = np.full(n, np.nan, np.float64)
    link = link_index(window, stride)
    ar = np.arange(n)
    for k in range(k_all):
        lr = np.asarray(log_ratios[k], dtype=np.float32)
        if lr.shape != (n, window):
            raise ValueError(f"log_ratios[{k}] must be {(n, window)}, got {lr.shape}")
        start = k0 == k
        base = start_chain(base, lr, start, first - k * stride)
        lo = k * stride
        hi = t_all if k == k_all - 1 else min(lo + stride, t_all)
        for t in range(lo, hi):
            sel = known[t] & (first <= t)
            out[t, sel] = ratio_at(base[sel], lr[ar[sel], t - lo])
        if k < k_all - 1:
            base = advance_chain(base, lr[:, link])
    return out


def start_chain(base: np.ndarray, lr: np.ndarray, start: np.ndarray, local_first: np.ndarray) -> np.ndarray:
    """Tracks `start` (N,) begin in this window at local frame `local_first` (N,): base = -l[first]."""
    base = base.copy()
    idx = np.flatnonzero(start)
    j = np.clip(local_first[idx], 0, lr.shape[1] - 1)
    base[idx] = -lr[idx, j].astype(np.float64)
    return base


def advance_chain(base: np.ndarray, lr_link: np.ndarray) -> np.ndarray:
    """base_{k+1} = base_k + l^k[link] (NaN bases, tracks not started yet, stay NaN)."""
    return base + lr_link.astype(np.float64)


def ratio_at(base: np.ndarray, lr: np.ndarray) -> np.ndarray:
    return np.exp(base + lr.astype(np.float64)).astype(np.float32)


# ----------------------------------------------------------------------------------------
# Eqs. 10-11 metric scale matching
# ----------------------------------------------------------------------------------------
def bilinear_sample(depth: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """NaN-aware bilinear samples of a depth map (H, W) at uv (N, 2) pixels -> (N,) float32.

    Pixel centres at integers (OpenCV); points within the image span [-0.5, W-0.5] are clamped
    to the border pixels, points outside (or non-finite) give NaN. Invalid depth pixels
    (NaN, Inf, <= 0) are left out and the weights of the valid neighbours renormalised; NaN
    when no neighbour with a positive weight is valid.
    """
    depth = np.asarray(depth)
    if depth.ndim != 2 or depth.shape[0] < 1 or depth.shape[1] < 1:
        raise ValueError(f"depth must be (H, W), got {depth.shape}")
    uv = np.asarray(uv, dtype=np.float64)
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise ValueError(f"uv must be (N, 2), got {uv.shape}")
    h, w = depth.shape
    u, v = uv[:, 0], uv[:, 1]
    with np.errstate(invalid="ignore"):
        inside = np.isfinite(u) & np.isfinite(v) & (u >= -0.5) & (u <= w - 0.5) & (v >= -0.5) & (v <= h - 0.5)
    uc = np.clip(np.where(inside, u, 0.0), 0.0, w - 1.0)
    vc = np.clip(np.where(inside, v, 0.0), 0.0, h - 1.0)
    u0 = np.floor(uc).astype(np.int64)
    v0 = np.floor(vc).astype(np.int64)
    u1, v1 = np.minimum(u0 + 1, w - 1), np.minimum(v0 + 1, h - 1)
    a, b = uc - u0, vc - v0
    num = np.zeros(uv.shape[0])
    den = np.zeros(uv.shape[0])
    for vv, uu, wt in ((v0, u0, (1 - a) * (1 - b)), (v0, u1, a * (1 - b)), (v1, u0, (1 - a) * b), (v1, u1, a * b)):
        d = depth[vv, uu].astype(np.float64)
        with np.errstate(invalid="ignore"):
            ok = np.isfinite(d) & (d > 0) & (wt > 0)
        num += np.where(ok, wt * np.where(ok, d, 0.0), 0.0)
        den += np.where(ok, wt, 0.0)
    good = inside & (den > 1e-12)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(good, num / np.where(good, den, 1.0), np.nan).astype(np.float32)


def _masked_median(x: np.ndarray, count: np.ndarray) -> np.ndarray:
    """Row medians of x (R, L) where each row's first entries (after sorting, NaN last) hold its
    `count` (R,) valid values; NaN where count == 0. The same arithmetic as np.median."""
    xs = np.sort(x, axis=1)
    c = np.asarray(count, dtype=np.int64)
    lo = np.clip((c - 1) // 2, 0, max(x.shape[1] - 1, 0))
    hi = np.clip(c // 2, 0, max(x.shape[1] - 1, 0))
    rows = np.arange(x.shape[0])
    if x.shape[1] == 0:
        return np.full(x.shape[0], np.nan)
    med = (xs[rows, lo].astype(np.float64) + xs[rows, hi]) / 2.0
    return np.where(c > 0, med, np.nan)


def _median(x: np.ndarray) -> float:
    x = np.asarray(x, dtype=np.float64)
    return float(_masked_median(x[None, :], np.array([x.size]))[0])


def visible_runs(vis: np.ndarray) -> np.ndarray:
    """vis (T, N) -> (T, N) int run id per visible frame (consecutive visible frames of a
    track share an id, unique over the array), -1 where not visible."""
    vis = np.asarray(vis, dtype=bool)
    t, n = vis.shape
    start = vis & ~np.concatenate([np.zeros((1, n), bool), vis[:-1]], axis=0)
    # number runs column by column so ids are unique
    order = np.cumsum(start.T.reshape(-1)).reshape(n, t).T - 1
    return np.where(vis, order, -1)


def scale_offline(ratio: np.ndarray, vis: np.ndarray, samples: np.ndarray, known: np.ndarray | None = None) -> np.ndarray:
    """Eq. 10, offline: the scale of every frame from whole visible runs.

    ratio (T, N), vis (T, N) bool, samples (T, N) metric depth sampled at the track (NaN
    invalid), known (T, N) frames that carry a ratio (default: ratio finite). A run's scale is
    median(samples) / median(ratio) over the run's frames whose sample is valid (the pairs
    are matched, so a source equal to c * ratio on a run gives c exactly). Frames that are
    occluded, or in a run without a valid sample, take the scale of the nearest frame in time
    (of the same track) that has one; ties go to the earlier one. NaN: no scale anywhere.
    Returns (T, N) float64.
    """
    ratio = np.asarray(ratio, dtype=np.float64)
    samples = np.asarray(samples, dtype=np.float64)
    known = np.isfinite(ratio) if known is None else np.asarray(known, dtype=bool) & np.isfinite(ratio)
    vis = np.asarray(vis, dtype=bool) & known
    t, n = ratio.shape
    own = _own_scale_offline(ratio, vis, samples)
    return _fill_nearest(own, known)


def _own_scale_offline(ratio: np.ndarray, vis: np.ndarray, samples: np.ndarray) -> np.ndarray:
    t, n = ratio.shape
    run = visible_runs(vis)
    valid = (run >= 0) & np.isfinite(samples) & (samples > 0) & (ratio > 0)
    own = np.full((t, n), np.nan)
    if not valid.any():
        return own
    r_ids = run[valid]
    nruns = int(run.max()) + 1
    order = np.argsort(r_ids, kind="stable")
    ids_sorted = r_ids[order]
    d_sorted = samples[valid][order]
    q_sorted = ratio[valid][order]
    bounds = np.flatnonzero(np.diff(ids_sorted)) + 1
    starts = np.concatenate([[0], bounds])
    ends = np.concatenate([bounds, [ids_sorted.size]])
    scale_of_run = np.full(nruns, np.nan)
    for s, e in zip(starts, ends):
        scale_of_run[ids_sorted[s]] = _median(d_sorted[s:e]) / _median(q_sorted[s:e])
    has = run >= 0
    own[has] = scale_of_run[run[has]]
    return own


def _fill_nearest(own: np.ndarray, known: np.ndarray) -> np.ndarray:
    """NaN entries of own (T, N) at known frames take the nearest finite value in time (ties:
    earlier); unknown frames are NaN."""
    t = own.shape[0]
    ok = np.isfinite(own)
    prev = _last_index(ok)
    nxt = _next_index(ok)
    ar = np.arange(t)[:, None]
    dp = np.where(prev >= 0, ar - prev, np.iinfo(np.int64).max)
    dn = np.where(nxt >= 0, nxt - ar, np.iinfo(np.int64).max)
    use_prev = (prev >= 0) & (dp <= dn)
    use_next = ~use_prev & (nxt >= 0)
    cols = np.broadcast_to(np.arange(own.shape[1])[None, :], own.shape)
    out = np.full_like(own, np.nan)
    out[use_prev] = own[prev[use_prev], cols[use_prev]]
    out[use_next] = own[nxt[use_next], cols[use_next]]
    out[~known] = np.nan
    return out


class CausalScaler:
    """Eq. 10, causal: per-track state of the current visible run (the run so far, at most
    `max_run` latest valid pairs), for frames arriving in order.

    At a visible frame the scale is median(samples) / median(ratio) over the valid pairs of the
    run so far; occluded frames (and visible frames of a run without a valid pair yet) take
    the last scale the track had (the previous run's), NaN before the first one. With
    max_run >= the run length, the scale at a run's last frame equals the offline scale.
    State is indexed by slot (grows with `ensure`, reset with `clear`). `dtype` of the stored
    pairs: float32 is exact for float32 inputs (the streaming lifter's) and sorts twice as fast;
    medians are computed in float64 either way."""

    def __init__(self, max_run: int = 256, dtype: type = np.float64):
        if int(max_run) < 1:
            raise ValueError(f"max_run={max_run} must be >= 1")
        self.max_run = int(max_run)
        self.dtype = np.dtype(dtype)
        self._d = np.full((0, self.max_run), np.nan, self.dtype)  # (C, R) depth samples of the current run
        self._r = np.full((0, self.max_run), np.nan, self.dtype)  # (C, R) ratios of the same frames
        self._n = np.zeros(0, np.int64)  # (C,) valid pairs pushed in the current run
        self._last = np.full(0, np.nan)  # (C,) last scale

    @property
    def capacity(self) -> int:
        return int(self._n.size)

    def ensure(self, capacity: int) -> None:
        c = self.capacity
        if capacity <= c:
            return
        extra = capacity - c
        self._d = np.concatenate([self._d, np.full((extra, self.max_run), np.nan, self.dtype)])
        self._r = np.concatenate([self._r, np.full((extra, self.max_run), np.nan, self.dtype)])
        self._n = np.concatenate([self._n, np.zeros(extra, np.int64)])
        self._last = np.concatenate([self._last, np.full(extra, np.nan)])

    def clear(self, slots: np.ndarray) -> None:
        self._d[slots] = np.nan
        self._r[slots] = np.nan
        self._n[slots] = 0
        self._last[slots] = np.nan

    def step(self, slots: np.ndarray, ratio: np.ndarray, vis: np.ndarray, samples: np.ndarray) -> np.ndarray:
        """One frame: slots (K,) unique, ratio (K,), vis (K,) bool, samples (K,) (NaN invalid)
        -> scale (K,) float64."""
        slots = np.asarray(slots, dtype=np.int64)
        ratio = np.asarray(ratio, dtype=np.float64)
        samples = np.asarray(samples, dtype=np.float64)
        vis = np.asarray(vis, dtype=bool) & np.isfinite(ratio)
        ended = slots[~vis]
        self._d[ended] = np.nan
        self._r[ended] = np.nan
        self._n[ended] = 0
        good = vis & np.isfinite(samples) & (samples > 0) & (ratio > 0)
        gs = slots[good]
        pos = self._n[gs] % self.max_run
        self._d[gs, pos] = samples[good]
        self._r[gs, pos] = ratio[good]
        self._n[gs] += 1
        vs = slots[vis]
        cnt = np.minimum(self._n[vs], self.max_run)
        width = int(cnt.max()) if cnt.size else 0  # ring entries 0..cnt-1 are the filled ones
        own = _masked_median(self._d[:, :width][vs], cnt) / _masked_median(self._r[:, :width][vs], cnt)
        upd = np.isfinite(own)
        self._last[vs[upd]] = own[upd]
        return self._last[slots].copy()


def scale_causal(ratio: np.ndarray, vis: np.ndarray, samples: np.ndarray, known: np.ndarray | None = None,
                 max_run: int = 256) -> np.ndarray:
    """Eq. 10, causal, on whole arrays (T, N) (what the live node computes frame by frame)."""
    ratio = np.asarray(ratio, dtype=np.float64)
    known = np.isfinite(ratio) if known is None else np.asarray(known, dtype=bool) & np.isfinite(ratio)
    t, n = ratio.shape
    sc = CausalScaler(max_run)
    sc.ensure(n)
    out = np.full((t, n), np.nan)
    for i in range(t):
        cols = np.flatnonzero(known[i])
        out[i, cols] = sc.step(cols, ratio[i, cols], np.asarray(vis)[i, cols], np.asarray(samples)[i, cols])
    return out


def lift_points(uv: np.ndarray, depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """uv (N, 2) pixels, depth (N,) z metres, K (3, 3) -> (N, 3) float32 optical-frame points."""
    uv = np.asarray(uv, dtype=np.float64)
    z = np.asarray(depth, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    x = (uv[:, 0] - K[0, 2]) / K[0, 0] * z
    y = (uv[:, 1] - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], axis=-1).astype(np.float32)


# ----------------------------------------------------------------------------------------
# The network wrapper
# ----------------------------------------------------------------------------------------
class Predictor(Protocol):
    def predict(self, q_uv: np.ndarray, q_vis: np.ndarray, s_uv: np.ndarray, s_vis: np.ndarray,
                height: int, width: int) -> np.ndarray: ...


#: glibc mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
_MALLOC_KEPT: bool | None = None


def keep_freed_memory() -> bool:
    """Let glibc's malloc keep freed memory for reuse instead of handing it back to the kernel.

    A window allocates hundreds of activation tensors of 0.1-4 MB. With glibc's defaults most
    of them are mapped fresh from the kernel (or the heap top is trimmed after they are freed),
    so every window touches new pages: ~29 000 minor page faults per 1000-query window at 3
    iterations, ~90 ms of a ~410 ms window on a 2-core VM. With the trim threshold raised and
    the mmap threshold at glibc's maximum (32 MiB), later windows reuse the same pages (a few
    dozen page faults, 10-25 % faster there, peak RSS 5-20 MiB higher; docs/perf.md). Process-wide and idempotent;
    the same effect as MALLOC_TRIM_THRESHOLD_ / MALLOC_MMAP_THRESHOLD_ in the environment.
    False where the C library is not glibc (nothing is changed).
    """
    global _MALLOC_KEPT
    if _MALLOC_KEPT is None:
        try:
            import ctypes
            import ctypes.util

            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            mallopt = libc.mallopt
            mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
            _MALLOC_KEPT = bool(mallopt(_M_TRIM_THRESHOLD, 2**31 - 1)) and bool(mallopt(_M_MMAP_THRESHOLD, 32 << 20))
        except (OSError, AttributeError):
            _MALLOC_KEPT = False
    return _MALLOC_KEPT


def cpu_has_fast_bf16() -> bool:
    """True when this CPU multiplies bfloat16 natively (AMX or AVX512-BF16; Linux cpuinfo flags)."""
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            flags = f.read()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


def resolve_precision(precision: str, device: str = "cpu") -> str:
    """"auto" -> bfloat16 weights on a CPU with native bfloat16 (fastest; docs/perf.md), float32
    otherwise (CUDA included); any other name is checked and returned."""
    if precision == "auto":
        return "bf16_weights" if str(device).startswith("cpu") and cpu_has_fast_bf16() else "fp32"
    if precision not in WindowPredictor.PRECISIONS:
        raise ValueError(f"precision {precision!r} is not one of auto, {', '.join(WindowPredictor.PRECISIONS)}")
    return precision


class WindowPredictor:
    """Runs a `SeuratNet` on one window: numpy in, (N, W) float32 log ratios to frame 0 out.

    Queries are independent in the network, so they are split in chunks of `chunk` that share
    the window's supporting tracks (bounded memory for many queries). With `fast` (default) and
    a two-branch model, the supporting branch runs once per window and the query chunks read
    its cached cross-attention keys/values (`seurat_ros.model.fast_infer`; the same numbers as
    `SeuratNet.forward`); `fast=False` runs the plain forward per chunk. `bf16` autocasts to
    bfloat16; `pure_bf16` runs a bfloat16 copy of the weights without autocast (fastest on CPUs
    with AMX). `precision` names these: "fp32", "bf16" (autocast) or "bf16_weights" (pure).
    `symmetric` also runs the time-reversed window and averages the two estimates for the
    queries visible at both ends of the window (test-time augmentation; up to twice the cost): a
    bias towards one direction of depth change cancels.
    Non-finite outputs are replaced by 0 (no depth change) and counted in `nonfinite`.
    On the CPU the constructor calls `keep_freed_memory()` (process-wide; see there).
    """

    PRECISIONS = ("fp32", "bf16", "bf16_weights")

    def __init__(self, net, device: str = "cpu", bf16: bool = False, iters: int | None = None,
                 chunk: int = 4096, fast: bool = True, pure_bf16: bool = False,
                 precision: str | None = None, symmetric: bool = False):
        import torch

        from seurat_ros.model.fast_infer import supports_fast_path

        if int(chunk) < 1:
            raise ValueError(f"chunk={chunk} must be >= 1")
        if str(device).startswith("cpu"):
            keep_freed_memory()  # no fresh pages (page faults) for every window's activations
        if precision is not None:
            if precision not in self.PRECISIONS:
                raise ValueError(f"precision {precision!r} is not one of {', '.join(self.PRECISIONS)}")
            bf16, pure_bf16 = precision == "bf16", precision == "bf16_weights"
        self.symmetric = bool(symmetric)
        self.fast = bool(fast) and supports_fast_path(net)
        self.pure_bf16 = bool(pure_bf16) and self.fast
        if self.pure_bf16:
            import copy

            net = copy.deepcopy(net).to(torch.bfloat16).eval()
            bf16 = False
        self.net = net
        self.device = torch.device(device)
        self.bf16 = bool(bf16)
        self.iters = iters
        self.chunk = int(chunk)
        self.nonfinite = 0
        self.calls = 0

    @property
    def precision(self) -> str:
        return "bf16_weights" if self.pure_bf16 else ("bf16" if self.bf16 else "fp32")

    @classmethod
    def from_checkpoint(cls, path=None, device: str = "cpu", bf16: bool = False, **kw) -> "WindowPredictor":
        from seurat_ros.model.network import load_model

        net, _cfg = load_model(path, device=device)
        return cls(net, device=device, bf16=bf16, **kw)

    def predict(self, q_uv: np.ndarray, q_vis: np.ndarray, s_uv: np.ndarray, s_vis: np.ndarray,
                height: int, width: int) -> np.ndarray:
        """q_uv (N, W, 2), q_vis (N, W), s_uv (M, W, 2), s_vis (M, W) -> (N, W) float32 log ratios."""
        q_uv = np.ascontiguousarray(q_uv, dtype=np.float32)
        s_uv = np.ascontiguousarray(s_uv, dtype=np.float32)
        if q_uv.ndim != 3 or q_uv.shape[-1] != 2:
            raise ValueError(f"q_uv must be (N, W, 2), got {q_uv.shape}")
        n, w, _ = q_uv.shape
        if s_uv.ndim != 3 or s_uv.shape[1:] != (w, 2):
            raise ValueError(f"s_uv must be (M, {w}, 2), got {s_uv.shape}")
        q_vis = np.ascontiguousarray(q_vis, dtype=bool)
        s_vis = np.ascontiguousarray(s_vis, dtype=bool)
        if q_vis.shape != (n, w) or s_vis.shape != s_uv.shape[:2]:
            raise ValueError(f"q_vis {q_vis.shape} / s_vis {s_vis.shape} do not match the positions")
        if n == 0:
            return np.zeros((0, w), np.float32)
        self.calls += 1
        out = self._predict(q_uv, q_vis, s_uv, s_vis, height, width)
        if self.symmetric:
            # the reversed window's log ratios r'_k = log d(W-1-k) / d(W-1), so that
            # log d(t) / d(0) = r'_{W-1-t} - r'_{W-1}
            # only for queries visible at both ends of the window: the reversed window's reference
            # frame is the last one, meaningless for a track that is occluded or gone there
            both = q_vis[:, 0] & q_vis[:, -1]
            if both.any():
                flip = lambda a: np.ascontiguousarray(a[:, ::-1])  # noqa: E731 - reverse the W axis
                rev = self._predict(flip(q_uv[both]), flip(q_vis[both]), flip(s_uv), flip(s_vis),
                                    height, width)[:, ::-1]
                out[both] = 0.5 * (out[both] + (rev - rev[:, :1]))
        return (out - out[:, :1]).astype(np.float32)

    def _predict(self, q_uv: np.ndarray, q_vis: np.ndarray, s_uv: np.ndarray, s_vis: np.ndarray,
                 height: int, width: int) -> np.ndarray:
        import torch

        from seurat_ros.model.fast_infer import encode_support, predict_queries

        n, w, _ = q_uv.shape
        dev = self.device
        s_uv_t = torch.from_numpy(s_uv)[None].to(dev)                       # (1, M, W, 2)
        s_vis_t = torch.from_numpy(s_vis)[None].to(dev)                     # (1, M, W)
        hw = torch.tensor([[float(height), float(width)]], device=dev)       # (1, 2)
        out = np.empty((n, w), np.float32)
        with torch.inference_mode(), torch.autocast(dev.type, dtype=torch.bfloat16, enabled=self.bf16):
            cache = encode_support(self.net, s_uv_t, s_vis_t, hw, self.iters) if self.fast else None
            for lo in range(0, n, self.chunk):
                hi = min(n, lo + self.chunk)
                qu = torch.from_numpy(q_uv[lo:hi])[None].to(dev)            # (1, n', W, 2)
                qv = torch.from_numpy(q_vis[lo:hi])[None].to(dev)           # (1, n', W)
                if cache is not None:
                    lr = predict_queries(self.net, qu, qv, cache)
                else:
                    lr = self.net(qu, qv, s_uv_t, s_vis_t, hw, iters=self.iters)["q_log_ratio"]
                out[lo:hi] = lr[0].float().cpu().numpy()
        bad = ~np.isfinite(out)
        if bad.any():
            self.nonfinite += int(bad.sum())
            out[bad] = 0.0
        return out - out[:, :1]


# ----------------------------------------------------------------------------------------
# Streaming
# ----------------------------------------------------------------------------------------
#: metric depth modes of `StreamingLifter`
METRICS = ("causal", "causal_median", "offline", "none")
MAX_TRACKS = 1 << 20
MAX_PIXELS = 1 << 26


@dataclass
class FrameInput:
    """One frame for `StreamingLifter.push` (arrays are validated and converted by `validate_frame`)."""

    stamp_ns: int
    K: np.ndarray                      # (3, 3)
    height: int
    width: int
    ids: np.ndarray                    # (N,) uint32 query track ids
    uv: np.ndarray                     # (N, 2) float32 pixels (tracker's estimate also when occluded)
    vis: np.ndarray                    # (N,) bool
    support_ids: np.ndarray | None = None  # (M,) uint32 dense tracks, or None: queries serve as support
    support_uv: np.ndarray | None = None   # (M, 2)
    support_vis: np.ndarray | None = None  # (M,)
    depth: np.ndarray | None = None        # (H, W) float32 metres (NaN invalid), any resolution


@dataclass
class FrameOutput:
    stamp_ns: int
    ids: np.ndarray                    # (N,) uint32, every query track known at the frame, ascending
    uv: np.ndarray                     # (N, 2) float32 the tracker's position (last known if missing)
    ratio: np.ndarray                  # (N,) float32 d(t) / d(first frame of the track)
    visible: np.ndarray                # (N,) bool
    xyz: np.ndarray | None = None      # (N, 3) float32 metres (NaN: no estimate yet); None without depth

    def finite_points(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(ids (n,), xyz (n, 3), visible (n,)) of the tracks with a finite point: what `points`
        publishes (a track without a depth estimate yet is left out)."""
        if self.xyz is None:
            raise ValueError("this frame has no metric points (no depth)")
        ok = np.isfinite(self.xyz).all(axis=1)
        return self.ids[ok], self.xyz[ok], self.visible[ok]


def _sorted_unique(a: np.ndarray) -> np.ndarray:
    """np.unique(a) for 1-D integer arrays, by sorting (much faster than np.unique's hashing)."""
    a = np.sort(a)
    keep = np.ones(a.size, bool)
    keep[1:] = a[1:] != a[:-1]
    return a[keep]


def _as_ids(x, name: str) -> np.ndarray:
    a = np.asarray(x)
    if a.ndim != 1:
        raise ValueError(f"{name} must be 1-D, got shape {a.shape}")
    if a.size and a.dtype.kind not in "ui":
        raise ValueError(f"{name} must be integers, got {a.dtype}")
    if a.size and (int(a.min()) < 0 or int(a.max()) > 0xFFFFFFFF):
        raise ValueError(f"{name} must fit in uint32")
    a = a.astype(np.uint32)
    if _sorted_unique(a).size != a.size:
        raise ValueError(f"{name} has duplicate ids")
    return a


def _as_uv(x, n: int, name: str) -> np.ndarray:
    a = np.asarray(x)
    if a.shape != (n, 2):
        raise ValueError(f"{name} must be ({n}, 2), got {a.shape}")
    if a.size and a.dtype.kind not in "fiu":
        raise ValueError(f"{name} must be numeric, got {a.dtype}")
    a = a.astype(np.float32)
    if not np.isfinite(a).all():
        raise ValueError(f"{name} must be finite")
    return a


def _as_vis(x, n: int, name: str) -> np.ndarray:
    a = np.asarray(x)
    if a.shape != (n,):
        raise ValueError(f"{name} must be ({n},), got {a.shape}")
    if a.size and a.dtype.kind not in "biu":
        raise ValueError(f"{name} must be bool, got {a.dtype}")
    return a.astype(bool)


def validate_frame(f: FrameInput) -> FrameInput:
    """A checked copy of `f` with canonical dtypes; ValueError with a one-line reason otherwise."""
    if not isinstance(f, FrameInput):
        raise ValueError(f"expected a FrameInput, got {type(f).__name__}")
    try:
        stamp = int(f.stamp_ns)
        height, width = int(f.height), int(f.width)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"stamp_ns, height and width must be integers: {exc}") from None
    if not (0 < height <= 1 << 16 and 0 < width <= 1 << 16):
        raise ValueError(f"image size {width}x{height} out of range")
    K = np.asarray(f.K, dtype=np.float64) if np.asarray(f.K).dtype.kind in "fiu" else None
    if K is None or K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] == 0 or K[1, 1] == 0:
        raise ValueError("K must be a finite (3, 3) intrinsics matrix with non-zero fx, fy")
    ids = _as_ids(f.ids, "ids")
    n = ids.size
    if n > MAX_TRACKS:
        raise ValueError(f"{n} query tracks exceed the limit {MAX_TRACKS}")
    uv = _as_uv(f.uv, n, "uv")
    vis = _as_vis(f.vis, n, "vis")
    given = [x is not None for x in (f.support_ids, f.support_uv, f.support_vis)]
    s_ids = s_uv = s_vis = None
    if any(given):
        if not all(given):
            raise ValueError("support_ids, support_uv and support_vis must be given together")
        s_ids = _as_ids(f.support_ids, "support_ids")
        if s_ids.size > MAX_TRACKS:
            raise ValueError(f"{s_ids.size} supporting tracks exceed the limit {MAX_TRACKS}")
        s_uv = _as_uv(f.support_uv, s_ids.size, "support_uv")
        s_vis = _as_vis(f.support_vis, s_ids.size, "support_vis")
    depth = None
    if f.depth is not None:
        d = np.asarray(f.depth)
        if d.ndim != 2 or d.shape[0] < 1 or d.shape[1] < 1 or d.size > MAX_PIXELS:
            raise ValueError(f"depth must be a non-empty (H, W) image, got shape {d.shape}")
        if d.dtype.kind != "f":
            raise ValueError(f"depth must be float metres (convert 16UC1 millimetres first), got {d.dtype}")
        depth = d.astype(np.float32, copy=False)
    return FrameInput(stamp, K, height, width, ids, uv, vis, s_ids, s_uv, s_vis, depth)


@dataclass
class _Frame:
    """A buffered frame (internal)."""

    t: int                      # frame index since the last reset
    stamp: int
    K: np.ndarray
    height: int
    width: int
    slots: np.ndarray           # (n,) slots of the tracks present in the input
    uv: np.ndarray              # (n, 2)
    vis: np.ndarray             # (n,)
    s_ids: np.ndarray | None    # (m,) sorted support ids
    s_uv: np.ndarray | None
    s_vis: np.ndarray | None
    known: np.ndarray           # (k,) slots known at this frame, by ascending id
    out_ids: np.ndarray         # (k,)
    out_uv: np.ndarray          # (k, 2)
    out_vis: np.ndarray         # (k,)
    samples: np.ndarray | None  # (k,) metric depth at out_uv (NaN invalid / not visible)
    ratio: np.ndarray | None = None  # (k,) once decided


class StreamingLifter:
    """Online Seurat: per-frame query tracks in, final per-frame ratios (and metric points) out.

    Windows of `window` frames start every `stride` frames (frame indices count from the
    first push, or from the last reset). Window k runs when frame kS+W-1 arrives; frames
    kS..kS+S-1 are then final (Eq. 9: the last window containing them decided them) and are
    returned, in order, once each: the latency is at most W-1 frames. `flush()` ends the
    stream: pending frames are decided by the last window that ran when it covers them, else by
    one last window padded by repeating the last frame (as `chain_windows` does offline).

    Tracks. A track is a query from the first frame it appears in (its ratio is 1 there). A
    track missing from a frame's input is occluded there (its last position is kept). A track
    not seen for more than `max_missing` frames is ended: it is no longer output, its state is
    freed once its frames are out, and its id, if it comes back, starts a new query.

    Support. Per window, `grid` x `grid` supporting tracks are chosen at the window's first
    frame from that frame's `support_*` tracks and followed through the window by id; without
    support tracks (None) the query tracks serve as support.

    Metric (`FrameOutput.xyz`, only for frames that carry `depth`): "causal" - the chained
    ratios fused frame by frame with the depth samples (`seurat_ros.model.lifting.fusion.CausalFusion`
    with `fusion`, default the fitted "mono" preset), for the live node; "causal_median" -
    Eq. 10 on the visible run so far (latest `max_run` frames; the earlier node's estimator,
    for comparison); "offline" - Eq. 10 on whole runs: every frame is held until `flush()`
    (memory grows with the stream; for bench); "none" - no xyz. xyz is NaN for a track that
    has no estimate yet (`FrameOutput.finite_points` leaves it out).

    `reset_chain()` (after dropped frames): the pending frames are finished as by `flush()`
    and returned by the next `push`/`flush`; then everything restarts as a new stream: window
    indices restart at the next pushed frame and every track is a new query from its next
    appearance (ratio 1 there, new scale runs). Ids, positions and stamps carry on unchanged.
    """

    def __init__(self, predictor: Predictor, window: int = 8, stride: int = 4, grid: int = 24,
                 metric: str = "causal", max_missing: int = 150, max_run: int = 256,
                 fusion: "FusionParams | None" = None):
        self.window, self.stride = check_window_stride(window, stride)
        if self.window < 2:
            raise ValueError("window must be >= 2")
        if not 1 <= int(grid) <= 256:
            raise ValueError(f"grid={grid} must be in 1..256")
        if metric not in METRICS:
            raise ValueError(f"metric must be one of {', '.join(METRICS)}, got {metric!r}")
        if int(max_missing) < self.window:
            raise ValueError(f"max_missing={max_missing} must be >= window ({self.window})")
        self.predictor = predictor
        self.grid = int(grid)
        self.metric = metric
        self.max_missing = int(max_missing)
        self.max_run = int(max_run)
        self.fusion = fusion if fusion is not None else FusionParams.preset("mono")
        self.link = link_index(self.window, self.stride)
        self.windows_run = 0
        self._queued: list[FrameOutput] = []
        self._last_stamp: int | None = None
        self._new_stream()

    # -------------------------------------------------------------------------- public API
    def push(self, frame: FrameInput) -> list[FrameOutput]:
        f = validate_frame(frame)
        if self._last_stamp is not None and f.stamp_ns <= self._last_stamp:
            raise ValueError(f"stamp {f.stamp_ns} is not after the previous frame's {self._last_stamp}")
        self._last_stamp = f.stamp_ns
        self._buffer.append(self._ingest(f))
        out = self._take_queued()
        if self._t - 1 == self._win_start + self.window - 1:
            try:
                out += self._run_window(final=False)
            except Exception:
                # the model failed: the pending frames are lost, the stream restarts cleanly
                self._new_stream()
                raise
        return out

    def flush(self) -> list[FrameOutput]:
        out = self._take_queued()
        try:
            out += self._finish()
        finally:
            self._new_stream()
        return out

    def reset_chain(self) -> None:
        try:
            self._queued += self._finish()
        finally:
            self._new_stream()

    def state_size(self) -> dict[str, int]:
        """Sizes of the internal state (for memory checks and diagnostics)."""
        return {
            "buffered_frames": len(self._buffer),
            "held_frames": len(self._held),
            "slot_capacity": int(self._ids.size),
            "active_tracks": int(self._act_ids.size),
            "used_slots": int(self._used.sum()),
        }

    # ---------------------------------------------------------------------------- internals
    def _new_stream(self) -> None:
        self._t = 0                   # next frame index
        self._win_start = 0           # first frame of the next window (k*S)
        self._k = 0                   # index of the next window
        self._buffer: list[_Frame] = []
        self._held: list[tuple[_Frame, np.ndarray]] = []  # offline metric: (frame, uids)
        self._last_win: tuple[int, np.ndarray, np.ndarray, np.ndarray] | None = None
        self._act_ids = np.zeros(0, np.uint32)     # (K,) ids of the active tracks, ascending
        self._act_slots = np.zeros(0, np.int64)    # (K,) their slots
        cap = 0
        self._ids = np.zeros(cap, np.uint32)
        self._uid = np.zeros(cap, np.int64)
        self._first = np.zeros(cap, np.int64)
        self._last_seen = np.zeros(cap, np.int64)
        self._retired_at = np.zeros(cap, np.int64)
        self._used = np.zeros(cap, bool)
        self._last_uv = np.zeros((cap, 2), np.float32)
        self._carry_vis = np.zeros((cap, 2), np.float32)
        self._carry_known = np.zeros((cap, 2), np.float32)
        self._base = np.zeros(cap, np.float64)
        self._free: list[int] = []
        self._next_uid = 0
        if self.metric == "causal_median":
            self._scaler = CausalScaler(self.max_run, np.float32)   # ratios and samples are float32 here
        else:
            self._scaler = CausalFusion(self.fusion)

    def _take_queued(self) -> list[FrameOutput]:
        out, self._queued = self._queued, []
        return out

    def _grow(self) -> None:
        old = self._ids.size
        cap = max(64, 2 * old)
        def ext(a: np.ndarray, fill) -> np.ndarray:
            b = np.full((cap,) + a.shape[1:], fill, a.dtype)
            b[:old] = a
            return b
        self._ids = ext(self._ids, 0)
        self._uid = ext(self._uid, -1)
        self._first = ext(self._first, 0)
        self._last_seen = ext(self._last_seen, 0)
        self._retired_at = ext(self._retired_at, np.iinfo(np.int64).max)
        self._used = ext(self._used, False)
        self._last_uv = ext(self._last_uv, np.nan)
        self._carry_vis = ext(self._carry_vis, np.nan)
        self._carry_known = ext(self._carry_known, np.nan)
        self._base = ext(self._base, np.nan)
        self._free.extend(range(cap - 1, old - 1, -1))
        self._scaler.ensure(cap)

    def _new_slot(self, track_id: int, t: int) -> int:
        if not self._free:
            self._grow()
        s = self._free.pop()
        self._ids[s] = track_id
        self._uid[s] = self._next_uid
        self._next_uid += 1
        self._first[s] = t
        self._last_seen[s] = t
        self._retired_at[s] = np.iinfo(np.int64).max
        self._used[s] = True
        self._last_uv[s] = np.nan
        self._carry_vis[s] = np.nan
        self._carry_known[s] = np.nan
        self._base[s] = np.nan
        self._scaler.clear(np.array([s]))
        return s

    def _ingest(self, f: FrameInput) -> _Frame:
        t = self._t
        self._t += 1
        # slots of the frame's tracks: active ones by a sorted lookup, new ones get a slot
        pos = np.searchsorted(self._act_ids, f.ids)                     # (n,)
        hit = pos < self._act_ids.size
        hit[hit] = self._act_ids[pos[hit]] == f.ids[hit]
        slots = np.full(f.ids.size, -1, np.int64)
        slots[hit] = self._act_slots[pos[hit]]
        new = np.flatnonzero(~hit)
        for j in new.tolist():
            slots[j] = self._new_slot(int(f.ids[j]), t)
        if new.size:
            ids = np.concatenate([self._act_ids, f.ids[new]])
            order = np.argsort(ids, kind="stable")
            self._act_ids, self._act_slots = ids[order], np.concatenate([self._act_slots, slots[new]])[order]
        self._last_seen[slots] = t
        self._last_uv[slots] = f.uv
        # end tracks not seen for too long
        gone = t - self._last_seen[self._act_slots] > self.max_missing
        if gone.any():
            self._retired_at[self._act_slots[gone]] = t
            self._act_ids, self._act_slots = self._act_ids[~gone], self._act_slots[~gone]
        known = self._act_slots                                          # (k,) by ascending id
        out_vis = np.zeros(known.size, bool)
        pos = np.searchsorted(self._ids[known], f.ids)  # present tracks are known
        out_vis[pos] = f.vis
        out_uv = self._last_uv[known].copy()
        samples = None
        if f.depth is not None and self.metric != "none":
            samples = np.full(known.size, np.nan, np.float32)
            d = f.depth
            uv = out_uv[out_vis].astype(np.float64)
            if d.shape != (f.height, f.width):  # a depth image of another resolution
                uv = (uv + 0.5) * np.array([d.shape[1] / f.width, d.shape[0] / f.height]) - 0.5
            samples[out_vis] = bilinear_sample(d, uv)
        s_ids = s_uv = s_vis = None
        if f.support_ids is not None:
            order = np.argsort(f.support_ids, kind="stable")
            s_ids, s_uv, s_vis = f.support_ids[order], f.support_uv[order], f.support_vis[order]
        return _Frame(t, f.stamp_ns, f.K, f.height, f.width, slots, f.uv, f.vis, s_ids, s_uv, s_vis,
                      known, self._ids[known].copy(), out_uv, out_vis, samples)

    # -- one window --------------------------------------------------------------------------
    def _window_inputs(self, frames: list[_Frame]):
        """Dense inputs of the window over `frames` (W frames; padding repeats the last)."""
        w = len(frames)
        q = _sorted_unique(np.concatenate([fr.known for fr in frames]))  # (N,) slots, sorted
        n = q.size
        uv = np.zeros((w, n, 2), np.float32)
        vis = np.zeros((w, n), bool)
        present = np.zeros((w, n), bool)
        for j, fr in enumerate(frames):
            p = np.searchsorted(q, fr.slots)
            uv[j, p], vis[j, p], present[j, p] = fr.uv, fr.vis, True
        q_uv, q_vis = prepare_window(uv, vis, present, self._carry_vis[q], self._carry_known[q])
        f0 = frames[0]
        s_uv = s_vis = None
        if f0.s_ids is not None and f0.s_ids.size:
            sel = fill_empty_cells(select_support_grid(f0.s_uv, f0.s_vis, np.ones(f0.s_ids.size, bool),
                                                       f0.height, f0.width, self.grid))
            sel = sel[sel >= 0]
            if sel.size:
                sid = f0.s_ids[sel]                                         # (M,) ids to follow
                m = sid.size
                suv = np.zeros((w, m, 2), np.float32)
                svis = np.zeros((w, m), bool)
                skn = np.zeros((w, m), bool)
                for j, fr in enumerate(frames):
                    if fr.s_ids is None or fr.s_ids.size == 0:
                        continue
                    p = np.minimum(np.searchsorted(fr.s_ids, sid), fr.s_ids.size - 1)
                    hit = fr.s_ids[p] == sid
                    suv[j, hit], svis[j, hit], skn[j, hit] = fr.s_uv[p[hit]], fr.s_vis[p[hit]], True
                s_uv, s_vis = prepare_window(suv, svis, skn)
        if s_uv is None and n:
            # the query tracks as support: grid over those present at the window's first frame
            sel = fill_empty_cells(select_support_grid(q_uv[:, 0], q_vis[:, 0], present[0],
                                                       f0.height, f0.width, self.grid))
            sel = sel[sel >= 0]
            if sel.size == 0:
                sel = np.arange(n)
            s_uv, s_vis = q_uv[sel], q_vis[sel]
        return q, q_uv, q_vis, s_uv, s_vis, uv, vis, present

    def _run_window(self, final: bool) -> list[FrameOutput]:
        """Run window k over the buffer; decide its frames; advance the chain."""
        k, lo = self._k, self._win_start
        frames = self._buffer[: self.window]
        real = len(frames)
        frames = frames + [frames[-1]] * (self.window - real)
        q, q_uv, q_vis, s_uv, s_vis, uv, vis, present = self._window_inputs(frames)
        f0 = frames[0]
        if q.size:
            lr = np.asarray(self.predictor.predict(q_uv, q_vis, s_uv, s_vis, f0.height, f0.width),
                            dtype=np.float32)
            if lr.shape != (q.size, self.window):
                raise ValueError(f"predictor returned {lr.shape}, expected {(q.size, self.window)}")
        else:
            lr = np.zeros((0, self.window), np.float32)
        self.windows_run += 1
        n_dec = real if final else self.stride
        base = self._start(q, lr, lo, lo + (real if final else self.stride))
        out = self._decide(frames[:n_dec], q, lr, base, lo, ahead=frames[:real])
        self._last_win = (lo, q, lr, base.copy())
        if not final:
            self._base[q] = advance_chain(base, lr[:, self.link])
            self._advance_carry(uv[: self.stride], vis[: self.stride], present[: self.stride], q)
            self._buffer = self._buffer[self.stride:]
            self._win_start += self.stride
            self._k += 1
            self._free_retired()
        else:
            self._buffer = []
        return out

    def _start(self, q: np.ndarray, lr: np.ndarray, lo: int, hi: int) -> np.ndarray:
        """Start the chain of tracks whose first frame is decided by this window ([lo, hi))."""
        first = self._first[q]
        start = np.isnan(self._base[q]) & (first < hi)
        base = start_chain(self._base[q], lr, start, first - lo)
        self._base[q] = base
        return base

    def _decide(self, frames: list[_Frame], q: np.ndarray, lr: np.ndarray, base: np.ndarray, lo: int,
                ahead: list[_Frame] | None = None) -> list[FrameOutput]:
        out: list[FrameOutput] = []
        for fr in frames:
            p = np.searchsorted(q, fr.known)
            fr.ratio = ratio_at(base[p], lr[p, fr.t - lo])
            init = self._lookahead(fr, ahead or [], q, lr, base, lo)
            out += self._emit(fr, *init)
        return out

    def _lookahead(self, fr: _Frame, ahead: list[_Frame], q: np.ndarray, lr: np.ndarray, base: np.ndarray,
                   lo: int) -> tuple[np.ndarray | None, np.ndarray | None]:
        """The causal fusion's start of the tracks of `fr` without a depth estimate yet: their
        samples at `fr` and at the window's later frames (already received), carried back by
        the window's ratios (`seurat_ros.model.lifting.fusion.lookahead_init`); (None, None) if none."""
        if self.metric != "causal":
            return None, None
        new = np.flatnonzero(~self._scaler.has(fr.known))
        if new.size == 0:
            return None, None
        later = [fr] + [g for g in ahead if g.t > fr.t and g.samples is not None]  # row 0: this frame
        slots = fr.known[new]
        p = np.searchsorted(q, slots)                                    # the window's tracks
        ratio = np.full((len(later), new.size), np.nan)
        vis = np.zeros((len(later), new.size), bool)
        samples = np.full((len(later), new.size), np.nan)
        for i, g in enumerate(later):
            order = np.argsort(g.known, kind="stable")
            j = np.minimum(np.searchsorted(g.known, slots, sorter=order), g.known.size - 1)
            hit = g.known[order[j]] == slots
            j = order[j[hit]]
            if g.samples is not None:
                samples[i, hit], vis[i, hit] = g.samples[j], g.out_vis[j]
            ratio[i, hit] = ratio_at(base[p[hit]], lr[p[hit], g.t - lo])
        init, var = lookahead_init(ratio, vis, samples, 0, len(later), self.fusion)
        full_init = np.full(fr.known.size, np.nan)
        full_var = np.full(fr.known.size, np.inf)
        full_init[new], full_var[new] = init, var
        return full_init, full_var

    def _advance_carry(self, uv: np.ndarray, vis: np.ndarray, present: np.ndarray, q: np.ndarray) -> None:
        """Last visible / known positions of the window's tracks after its first S frames."""
        for j in range(uv.shape[0]):
            v, p = vis[j] & present[j], present[j]
            self._carry_vis[q[v]] = uv[j, v]
            self._carry_known[q[p]] = uv[j, p]

    def _free_retired(self) -> None:
        """Free slots of ended tracks once none of their frames is pending."""
        done = np.flatnonzero(self._used & (self._retired_at <= self._win_start))
        if done.size == 0:
            return
        self._used[done] = False
        self._base[done] = np.nan
        self._scaler.clear(done)
        self._free.extend(done.tolist())

    def _finish(self) -> list[FrameOutput]:
        """End of stream: decide the pending frames (see class docstring)."""
        out: list[FrameOutput] = []
        if self._buffer:
            last = self._buffer[-1].t
            if self._last_win is not None and last <= self._last_win[0] + self.window - 1:
                lo, q, lr, base_prev = self._last_win
                # tracks first seen in the pending frames start in that window
                first = self._first[q]
                start = np.isnan(base_prev) & (first <= last)
                base = start_chain(base_prev, lr, start, first - lo)
                out += self._decide(self._buffer, q, lr, base, lo, ahead=self._buffer)
                self._buffer = []
            else:
                out += self._run_window(final=True)
        if self.metric == "offline":
            out += self._finish_offline()
        return out

    # -- outputs -------------------------------------------------------------------------------
    def _emit(self, fr: _Frame, init: np.ndarray | None = None, init_var: np.ndarray | None = None) -> list[FrameOutput]:
        if self.metric == "offline":
            self._held.append((fr, self._uid[fr.known].copy()))
            return []
        xyz = None
        if self.metric in ("causal", "causal_median"):
            samples = fr.samples if fr.samples is not None else np.full(fr.known.size, np.nan)
            est = (self._scaler.step(fr.known, fr.ratio, fr.out_vis, samples, init, init_var)
                   if self.metric == "causal" else self._scaler.step(fr.known, fr.ratio, fr.out_vis, samples))
            if fr.samples is not None:
                z = est if self.metric == "causal" else est * fr.ratio
                xyz = lift_points(fr.out_uv, z, fr.K)
        return [FrameOutput(fr.stamp, fr.out_ids, fr.out_uv, fr.ratio, fr.out_vis, xyz)]

    def _finish_offline(self) -> list[FrameOutput]:
        held, self._held = self._held, []
        if not held:
            return []
        uids = np.unique(np.concatenate([u for _, u in held]))
        t, n = len(held), uids.size
        ratio = np.full((t, n), np.nan)
        vis = np.zeros((t, n), bool)
        samples = np.full((t, n), np.nan)
        cols = []
        for i, (fr, u) in enumerate(held):
            c = np.searchsorted(uids, u)
            cols.append(c)
            ratio[i, c], vis[i, c] = fr.ratio, fr.out_vis
            if fr.samples is not None:
                samples[i, c] = fr.samples
        scale = scale_offline(ratio, vis, samples)
        out = []
        for i, (fr, _u) in enumerate(held):
            xyz = lift_points(fr.out_uv, scale[i, cols[i]] * fr.ratio, fr.K) if fr.samples is not None else None
            out.append(FrameOutput(fr.stamp, fr.out_ids, fr.out_uv, fr.ratio, fr.out_vis, xyz))
        return out


# ----------------------------------------------------------------------------------------
# Offline reference: the same windows on dense (T, N) arrays
# ----------------------------------------------------------------------------------------
def window_log_ratios(
    predictor: Predictor,
    uv: np.ndarray,
    vis: np.ndarray,
    present: np.ndarray,
    height: int,
    width: int,
    window: int = 8,
    stride: int = 4,
    support: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    grid: int = 24,
) -> list[np.ndarray]:
    """Run every window of a whole sequence on dense arrays (what `StreamingLifter` runs).

    uv (T, N, 2), vis (T, N), present (T, N): the query tracks as the frames' inputs hold
    them. support: (uv (T, M, 2), vis (T, M), present (T, M)) dense tracks, or None (the query
    tracks serve). Returns [(N, W) float32] for the `num_windows(T, W, S)` windows (feed to
    `chain_windows`).
    """
    window, stride = check_window_stride(window, stride)
    uv = np.asarray(uv, dtype=np.float32)
    present = np.asarray(present, dtype=bool)
    vis = np.asarray(vis, dtype=bool) & present
    t_all, n = present.shape
    k_all = num_windows(t_all, window, stride)
    last_v = _last_index(vis)       # (T, N)
    last_k = _last_index(present)
    out = []
    for k in range(k_all):
        lo = k * stride
        idx = np.minimum(np.arange(lo, lo + window), t_all - 1)  # padding repeats the last frame
        prev_v = _gather_prev(uv, last_v, lo)
        prev_k = _gather_prev(uv, last_k, lo)
        q_uv, q_vis = prepare_window(uv[idx], vis[idx], present[idx], prev_v, prev_k)
        s_uv = s_vis = None
        if support is not None:
            su, sv, sp = (np.asarray(a) for a in support)
            _, s_uv, s_vis = prepare_support(su[idx], sv[idx], sp[idx], height, width, grid)
            if s_uv.shape[0] == 0:
                s_uv = None
        if s_uv is None:
            sel = fill_empty_cells(select_support_grid(q_uv[:, 0], q_vis[:, 0], present[lo], height, width, grid))
            sel = sel[sel >= 0]
            if sel.size == 0:
                sel = np.arange(n)
            s_uv, s_vis = q_uv[sel], q_vis[sel]
        if n == 0:
            out.append(np.zeros((0, window), np.float32))
            continue
        out.append(np.asarray(predictor.predict(q_uv, q_vis, s_uv, s_vis, height, width), dtype=np.float32))
    return out


def _gather_prev(uv: np.ndarray, last: np.ndarray, lo: int) -> np.ndarray:
    """(N, 2) position at the last flagged frame before `lo` (NaN if none)."""
    n = uv.shape[1]
    if lo == 0:
        return np.full((n, 2), np.nan, np.float32)
    j = last[lo - 1]
    res = np.full((n, 2), np.nan, np.float32)
    ok = j >= 0
    res[ok] = uv[j[ok], np.flatnonzero(ok)]
    return res


def known_mask(present: np.ndarray, max_missing: int) -> np.ndarray:
    """(T, N) frames at which `StreamingLifter` outputs a track (dense, no id reuse): from its
    first appearance while it has been missing for at most `max_missing` frames, until the
    first frame it has been missing for longer."""
    present = np.asarray(present, dtype=bool)
    t = present.shape[0]
    last = _last_index(present)
    ar = np.arange(t)[:, None]
    ok = (last >= 0) & (ar - last <= max_missing)
    # once ended, a track stays ended (a later appearance would be a new query)
    ended = np.maximum.accumulate((last >= 0) & ~ok, axis=0)
    return ok & ~ended
