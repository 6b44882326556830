"""Offline reference: the same windows on dense (T, N) arrays (tests and bench compare the
streaming lifter against it).
"""
from __future__ import annotations

import numpy as np

from seurat_ros.config import DEFAULTS, PAPER_SUPPORT_GRID
from seurat_ros.model.lifting.chaining import check_window_stride, num_windows
from seurat_ros.model.lifting.predictor import Predictor
from seurat_ros.model.lifting.support import _last_index, prepare_support, prepare_window, queries_as_support


def window_log_ratios(
    predictor: Predictor,
    uv: np.ndarray,
    vis: np.ndarray,
    present: np.ndarray,
    height: int,
    width: int,
    window: int = DEFAULTS.window,
    stride: int = DEFAULTS.stride,
    support: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    grid: int = PAPER_SUPPORT_GRID,
    K: np.ndarray | None = None,
) -> list[np.ndarray]:
    """Run every window of a whole sequence on dense arrays (what `StreamingLifter` runs).

    uv (T, N, 2), vis (T, N), present (T, N): the query tracks as the frames' inputs hold
    them. support: (uv (T, M, 2), vis (T, M), present (T, M)) dense tracks, or None (the query
    tracks serve). K (3, 3): the camera's intrinsics, passed to the predictor (None: unknown).
    Returns [(N, W) float32] for the `num_windows(T, W, S)` windows (feed to `chain_windows`).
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
            s_uv, s_vis = queries_as_support(q_uv, q_vis, present[lo], height, width, grid)
        if n == 0:
            out.append(np.zeros((0, window), np.float32))
            continue
        out.append(np.asarray(predictor.predict(q_uv, q_vis, s_uv, s_vis, height, width, K=K), dtype=np.float32))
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
