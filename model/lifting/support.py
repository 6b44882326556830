"""The supporting grid of a window (paper Sec. 3.2) and the fill rules of window inputs.

Shapes: N query tracks, M supporting tracks, W window length, T frames.
"""
from __future__ import annotations

import numpy as np

from seurat_ros.config import PAPER_SUPPORT_GRID


def select_support_grid(
    uv: np.ndarray,
    vis: np.ndarray,
    alive: np.ndarray,
    height: int,
    width: int,
    grid: int = PAPER_SUPPORT_GRID,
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
    tracks cyclically (deterministic; training fills its windows with it too), so M = G as in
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
def sorted_unique(a: np.ndarray) -> np.ndarray:
    """np.unique(a) for 1-D integer arrays, by sorting (much faster than np.unique's hashing)."""
    a = np.sort(a)
    keep = np.ones(a.size, bool)
    keep[1:] = a[1:] != a[:-1]
    return a[keep]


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
    grid: int = PAPER_SUPPORT_GRID,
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


def queries_as_support(q_uv: np.ndarray, q_vis: np.ndarray, present0: np.ndarray, height: int, width: int,
                       grid: int) -> tuple[np.ndarray, np.ndarray]:
    """The one rule for a window without supporting tracks (none given, or none usable at its
    first frame): the query tracks serve as support - a grid x grid selection over the queries
    present at the window's first frame (all of them when the grid selects none).

    q_uv (N, W, 2), q_vis (N, W): the window's prepared queries (`prepare_window`); present0 (N,)
    bool: in the first frame's input. Returns s_uv (M, W, 2), s_vis (M, W).
    """
    sel = fill_empty_cells(select_support_grid(q_uv[:, 0], q_vis[:, 0], present0, height, width, grid))
    sel = sel[sel >= 0]
    if sel.size == 0:
        sel = np.arange(q_uv.shape[0])
    return q_uv[sel], q_vis[sel]
