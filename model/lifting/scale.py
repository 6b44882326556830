"""Eqs. 10-11: piecewise median scale matching of ratios against a metric depth map, offline and causal.

Shapes: T frames, N tracks.
"""
from __future__ import annotations

import numpy as np

from seurat_ros.model.lifting.support import _last_index, _next_index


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
