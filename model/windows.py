"""Sliding-window inference (paper Sec. 3.4, Eq. 9), metric scale matching (Sec. 3.5,
Eqs. 10-11) and the streaming API shared by the node, replay and bench.

numpy in, numpy out; torch is used only inside `WindowPredictor`.

Shapes: N query tracks, M supporting tracks, W window length, S stride, T frames.
"""
from __future__ import annotations

import numpy as np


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
