"""Baselines for `seurat bench`: per-frame depth of every query track from what a real system has.

Every method is a function `Scene -> (T, N) float64 depth` (metres, NaN before the track starts)
that uses only the tracker output (`scene.query`, `scene.support`), the monocular depth maps
(`scene.mono_depth`) and the intrinsics — except `oracle`, the upper bound with true depth.
3D tracks come out the same way for every method, the model included:
`xyz = lift(scene.query.uv, depth, scene.K)`.

Methods (paper Sec. 4 / supplementary):
- `constant`   ratio 1: the mono depth at the query frame, held;
- `per_frame`  per-frame lift: mono depth sampled bilinearly at the tracked uv at every frame
               (held at the last valid value while occluded or outside the image);
- `per_frame_causal`  the same without holding a track's first valid value back to its start
               (NaN until then: what a live reader of the depth source alone has);
- `per_frame_smooth`  the per-frame lift smoothed in time with a Gaussian (Table 8);
- `density`    the hand-crafted Eq. 4 baseline (Table 6): per window the k nearest supporting
               tracks fixed at the window's first frame, a Gaussian kernel density per frame,
               depth ratio = sqrt(density ratio), chained over windows like Eq. 9, metric scale
               from the mono depth at the query frame;
- `oracle`     the true depth of each point (what TAPVid-3D calls oracle depth).

`register_method(name, fn)` adds a method (the model registers "seurat" and its ablations from
its own module); `METHODS` maps names to functions.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from seurat_ros.config import DEFAULTS
from seurat_ros.model.geometry import sample_depth, unproject
from seurat_ros.model.scene import Scene

Method = Callable[[Scene], np.ndarray]
METHODS: dict[str, Method] = {}


def register_method(name: str, fn: Method, *, replace: bool = True) -> Method:
    """Add `fn` (Scene -> (T, N) depth) to `METHODS` under `name`; returns `fn`."""
    if not name or not isinstance(name, str):
        raise ValueError("method name must be a non-empty string")
    if not replace and name in METHODS:
        raise ValueError(f"method {name!r} is already registered")
    METHODS[name] = fn
    return fn


# ----------------------------------------------------------------------------------------------
# helpers


def lift(uv: np.ndarray, depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(T, N, 3) optical-frame points from pixels uv (T, N, 2) and depth z (T, N); NaN propagates
    (`seurat_ros.model.geometry.unproject` of matching shapes)."""
    uv = np.asarray(uv, dtype=np.float64)
    z = np.asarray(depth, dtype=np.float64)
    if uv.shape[:-1] != z.shape or uv.shape[-1] != 2:
        raise ValueError(f"uv {uv.shape} and depth {z.shape} do not match")
    return unproject(uv, z, K)


def track_start(scene: Scene) -> np.ndarray:
    """(N,) int: the frame each query track starts at (its query frame)."""
    return np.asarray(scene.query_first, dtype=np.int64)


def started_mask(num_frames: int, start: np.ndarray) -> np.ndarray:
    """(T, N) bool: t >= start[n]."""
    return np.arange(num_frames)[:, None] >= np.asarray(start)[None, :]


def _require_mono(scene: Scene) -> np.ndarray:
    if scene.mono_depth is None:
        raise ValueError("this baseline needs scene.mono_depth (render the scene with mono depth)")
    md = np.asarray(scene.mono_depth)
    if md.ndim != 3 or md.shape[0] != scene.num_frames:
        raise ValueError(f"mono_depth must be (T, H, W) with T={scene.num_frames}, got {md.shape}")
    return md


def sample_mono_tracks(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Mono depth at the tracked uv of every query at every frame: (depth (T, N), valid (T, N)).

    valid: the track is alive, tracker-visible, inside the image and the depth finite > 0.
    """
    md = _require_mono(scene)
    T, N = scene.query.vis.shape
    d = np.full((T, N), np.nan)
    ok = np.zeros((T, N), bool)
    for t in range(T):
        vals, valid = sample_depth(md[t], scene.query.uv[t], holes="strict")
        d[t], ok[t] = vals, valid & scene.query.vis[t] & scene.query.alive[t]
    return d, ok


def hold_last_valid(values: np.ndarray, valid: np.ndarray, start: np.ndarray, backward: bool = True) -> np.ndarray:
    """(T, N): values where valid, else the last valid value since the track's start.

    Before the first valid frame of a track (from its start) the first valid value is used
    (held backwards; with backward=False NaN there: what a causal reader has); a track with no
    valid frame at all is NaN; before start NaN.
    """
    T, N = values.shape
    t = np.arange(T)[:, None]
    idx = np.where(valid, t, -1)  # (T, N)
    last = np.maximum.accumulate(idx, axis=0)  # last valid frame index so far
    first_valid = np.where(valid.any(axis=0), np.argmax(valid, axis=0), -1)  # (N,)
    src = np.where(last >= 0, last, first_valid[None, :] if backward else -1)
    out = np.where(src >= 0, np.take_along_axis(values, np.maximum(src, 0), axis=0), np.nan)
    return np.where(started_mask(T, start), out, np.nan)


def gaussian_smooth_tracks(depth: np.ndarray, start: np.ndarray, sigma: float, iters: int = 1) -> np.ndarray:
    """Gaussian temporal smoothing of each track (T, N) over its defined frames (t >= start).

    Truncated at 3 sigma and renormalised where the kernel runs past the track's ends, so a
    constant track stays constant. `iters` applies the smoothing repeatedly (paper Table 8).
    """
    if sigma <= 0 or iters <= 0:
        return depth.copy()
    T = depth.shape[0]
    r = int(np.ceil(3 * sigma))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)  # (2r+1,)
    defined = started_mask(T, start) & np.isfinite(depth)
    out = np.where(defined, depth, 0.0)
    w = defined.astype(np.float64)
    for _ in range(iters):
        num = np.zeros_like(out)
        den = np.zeros_like(out)
        for j, kj in enumerate(k):
            s = j - r  # output t takes input t + s
            lo, hi = max(0, -s), min(T, T - s)
            if lo >= hi:
                continue
            num[lo:hi] += kj * (out * w)[lo + s:hi + s]
            den[lo:hi] += kj * w[lo + s:hi + s]
        out = np.where(defined, num / np.maximum(den, 1e-300), 0.0)
    return np.where(defined, out, np.nan)


def window_starts(num_frames: int, window: int, stride: int) -> list[int]:
    """Start frames of the sliding windows covering [0, T): 0, S, 2S, ... (the last may be short)."""
    if window < 2 or stride < 1 or stride >= window:
        raise ValueError(f"need window >= 2 and 1 <= stride < window, got {window}, {stride}")
    starts = [0]
    while starts[-1] + window < num_frames:
        starts.append(starts[-1] + stride)
    return starts


def _density_log_ratio(q_uv: np.ndarray, nb_uv: np.ndarray, nb_ok: np.ndarray, h2: np.ndarray) -> np.ndarray:
    """(L, Q) log depth ratio to the window's first frame from a Gaussian kernel density.

    q_uv (L, Q, 2) the queries, nb_uv (L, Q, k, 2) their fixed neighbours over the window's
    frames, nb_ok (Q, k) which neighbour slots are used, h2 (Q,) squared bandwidths.
    rho_t = mean_j exp(-|q_t - p_jt|^2 / (2 h2)); log r_t = 0.5 (log rho_t - log rho_0) (Eq. 4).
    """
    d2 = np.sum(np.square(nb_uv - q_uv[:, :, None, :]), axis=-1)  # (L, Q, k)
    e = np.where(nb_ok[None], -d2 / (2.0 * h2[None, :, None]), -np.inf)
    m = np.max(e, axis=-1, keepdims=True)  # log-sum-exp for stability
    m = np.where(np.isfinite(m), m, 0.0)
    log_rho = m[..., 0] + np.log(np.sum(np.exp(e - m), axis=-1))  # (L, Q) (the 1/k cancels)
    return 0.5 * (log_rho - log_rho[:1])


def calibrated_bandwidth2(d2: np.ndarray, iters: int = 40) -> np.ndarray | float:
    """Squared bandwidth h^2 at which the Gaussian kernel density of neighbours at squared
    distances d2 (..., k) (inf = unused slot) scales like the area to first order:
    d log rho / d log c = -2 at c = 1 for a uniform contraction c of the neighbourhood, i.e.
    g(h^2) = sum w d2 / (h^2 sum w) = 2 with w = exp(-d2 / (2 h^2)).

    g can have several roots when one neighbour sits much closer than the others (then a tiny
    bandwidth around that one neighbour also solves it, and tracker jitter would dominate the
    density); the largest root, the scale of the whole neighbourhood, is returned: a scan down
    from h^2 = max d2 (where g < 2) brackets the first sign change, bisection refines it.
    Returns (...) (a float for a 1-D input).
    """
    d2 = np.asarray(d2, dtype=np.float64)
    scalar = d2.ndim == 1
    d2 = np.atleast_2d(d2)  # (Q, k)
    ok = np.isfinite(d2)
    dz = np.where(ok, d2, 0.0)
    dmax = np.max(np.where(ok, d2, 0.0), axis=-1)  # (Q,)
    dmin = np.min(np.where(ok, d2, np.inf), axis=-1)
    dmax = np.where(dmax > 0, dmax, 1.0)
    dmin = np.where(np.isfinite(dmin) & (dmin > 0), dmin, dmax)

    def excess(log_h2: np.ndarray) -> np.ndarray:  # (Q, G) -> (Q, G)
        h2 = np.exp(log_h2)[..., None]
        e = np.where(ok[:, None, :], -dz[:, None, :] / (2 * h2), -np.inf)
        w = np.exp(e - np.max(e, axis=-1, keepdims=True))
        return np.sum(w * dz[:, None, :], axis=-1) / (h2[..., 0] * np.sum(w, axis=-1)) - 2.0

    G = 48
    frac = np.linspace(0.0, 1.0, G)[None, :]
    grid = np.log(dmax)[:, None] + frac * (np.log(dmin / 4.0) - np.log(dmax))[:, None]  # (Q, G), descending
    pos = excess(grid) > 0  # (Q, G); False at the first column, True at the last
    first = np.argmax(pos, axis=1)
    first = np.where(pos.any(axis=1), first, G - 1)
    rows = np.arange(grid.shape[0])
    lo = grid[rows, first]  # excess > 0 (small h)
    hi = grid[rows, np.maximum(first - 1, 0)]  # excess <= 0 (large h)
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        up = excess(mid[:, None])[:, 0] > 0
        lo = np.where(up, mid, lo)
        hi = np.where(up, hi, mid)
    out = np.exp(0.5 * (lo + hi))
    return float(out[0]) if scalar else out


def density_log_depth(
    scene: Scene,
    window: int = DEFAULTS.window,
    stride: int = DEFAULTS.stride,
    k: int = 16,
    bandwidth: float = 1.0,
    min_bandwidth_px: float = 1.0,
    max_log_ratio: float = float(np.log(2.0)),
) -> np.ndarray:
    """(T, N) log depth ratio of each query to its start frame by the hand-crafted Eq. 4 baseline.

    Per window w (frames a..e with a = max(window start, track start)): the k supporting tracks
    nearest to the query at frame a among those alive over the whole window are fixed; the
    bandwidth is `bandwidth` x the one at which a small uniform contraction of the
    neighbourhood changes the density like the area, 1/c^2 (`calibrated_bandwidth2`; a fixed
    bandwidth would bias the ratio towards 1). The per-window log ratios are
    chained as in Eq. 9 (each frame takes its value from the last window containing it). A
    window with fewer than 3 usable neighbours predicts no depth change. Safeguards against
    tracker noise and neighbours that leave the surface: supporting tracks closer than
    `min_bandwidth_px` to the query are not neighbours, the bandwidth is at least that, and
    a window's log ratio is clipped to +-`max_log_ratio` (a Gaussian log-density falls without
    bound as neighbours move away). NaN before start.
    """
    T, N = scene.query.vis.shape
    start = track_start(scene)
    q_uv = np.asarray(scene.query.uv, dtype=np.float64)  # (T, N, 2)
    s_uv = np.asarray(scene.support.uv, dtype=np.float64)  # (T, M, 2)
    s_alive = np.asarray(scene.support.alive, bool) & np.all(np.isfinite(s_uv), axis=-1)  # (T, M)
    out = np.full((T, N), np.nan)
    for ws in window_starts(T, window, stride):
        we = min(ws + window, T)  # exclusive end
        anchor = np.maximum(ws, start)  # (N,)
        for a in np.unique(anchor[anchor < we]):
            qs = np.flatnonzero(anchor == a)  # (Q,) queries anchored at frame a
            # chaining (Eq. 9): frame a carries the value of the previous window (0 at the start)
            base = np.where((start[qs] == a) | ~np.isfinite(out[a, qs]), 0.0, out[a, qs])  # (Q,)
            qu = np.stack([_fill_forward(q_uv[a:we, n]) for n in qs], axis=1)  # (L, Q, 2)
            lr = np.zeros((we - a, qs.size))
            cand = np.flatnonzero(np.all(s_alive[a:we], axis=0))  # (C,)
            if cand.size >= 3:
                d2 = np.sum(np.square(s_uv[a, cand][None] - qu[0][:, None]), axis=-1)  # (Q, C)
                # a supporting track (almost) at the query is the same point, not a neighbour
                d2 = np.where(d2 >= min_bandwidth_px**2, d2, np.inf)
                kk = min(k, cand.size)
                near = np.argpartition(d2, kk - 1, axis=1)[:, :kk] if kk < cand.size else np.tile(np.arange(cand.size), (qs.size, 1))
                nd2 = np.take_along_axis(d2, near, axis=1)  # (Q, k)
                nb_ok = np.isfinite(nd2)
                use = nb_ok.sum(axis=1) >= 3  # (Q,)
                if use.any():
                    h2 = bandwidth**2 * calibrated_bandwidth2(nd2[use])
                    h2 = np.maximum(h2, min_bandwidth_px**2)
                    nb = s_uv[a:we][:, cand[near[use]]]  # (L, Q', k, 2)
                    r = _density_log_ratio(qu[:, use], nb, nb_ok[use], h2)
                    lr[:, use] = np.clip(r, -max_log_ratio, max_log_ratio)
            out[a:we, qs] = base[None, :] + lr
    return out


def _fill_forward(x: np.ndarray) -> np.ndarray:
    """(L, 2) positions with NaN rows replaced by the previous finite row (or the next one first)."""
    ok = np.all(np.isfinite(x), axis=-1)
    if not ok.any():
        return np.zeros_like(x)
    idx = np.where(ok, np.arange(len(x)), -1)
    idx = np.maximum.accumulate(idx)
    idx = np.where(idx >= 0, idx, int(np.argmax(ok)))
    return x[idx]


def mono_at_start(scene: Scene) -> np.ndarray:
    """(N,) mono depth of each query at its start frame (the first valid sample held backwards)."""
    d, ok = sample_mono_tracks(scene)
    held = hold_last_valid(d, ok, track_start(scene))  # (T, N)
    start = track_start(scene)
    return held[start, np.arange(held.shape[1])]


# ----------------------------------------------------------------------------------------------
# methods


def constant_depth(scene: Scene) -> np.ndarray:
    """Ratio 1: the mono depth at the query frame held over the whole track."""
    T = scene.num_frames
    start = track_start(scene)
    return np.where(started_mask(T, start), mono_at_start(scene)[None, :], np.nan)


def per_frame_depth(scene: Scene) -> np.ndarray:
    """Per-frame lift: mono depth at the tracked uv each frame, held while occluded / outside."""
    d, ok = sample_mono_tracks(scene)
    return hold_last_valid(d, ok, track_start(scene))


def per_frame_causal_depth(scene: Scene) -> np.ndarray:
    """The per-frame lift as a causal reader has it: no depth before a track's first valid sample
    (`per_frame` holds that sample back to the track's start)."""
    d, ok = sample_mono_tracks(scene)
    return hold_last_valid(d, ok, track_start(scene), backward=False)


def per_frame_smooth_depth(scene: Scene, sigma: float = 2.0, iters: int = 1) -> np.ndarray:
    """Per-frame lift with Gaussian temporal smoothing (sigma in frames)."""
    return gaussian_smooth_tracks(per_frame_depth(scene), track_start(scene), sigma, iters)


def density_depth(scene: Scene, window: int = DEFAULTS.window, stride: int = DEFAULTS.stride, k: int = 16) -> np.ndarray:
    """Hand-crafted Eq. 4 depth ratios, metric scale from the mono depth at the query frame."""
    log_r = density_log_depth(scene, window=window, stride=stride, k=k)
    return mono_at_start(scene)[None, :] * np.exp(log_r)


def oracle_depth(scene: Scene) -> np.ndarray:
    """True depth of each query point (upper bound), NaN before the track starts."""
    T = scene.num_frames
    return np.where(started_mask(T, track_start(scene)), np.asarray(scene.query_depth, np.float64), np.nan)


def depth_to_ratio(depth: np.ndarray, start: np.ndarray) -> np.ndarray:
    """(T, N) ratio d(t) / d(start) (CONTRACT: 1 at the first frame); NaN before start."""
    n = np.arange(depth.shape[1])
    d0 = depth[np.asarray(start), n]  # (N,)
    with np.errstate(invalid="ignore", divide="ignore"):
        r = depth / np.where(d0 > 0, d0, np.nan)[None, :]
    return np.where(started_mask(depth.shape[0], start), r, np.nan)


register_method("constant", constant_depth)
register_method("per_frame", per_frame_depth)
register_method("per_frame_causal", per_frame_causal_depth)
register_method("per_frame_smooth", per_frame_smooth_depth)
register_method("density", density_depth)
register_method("oracle", oracle_depth)
