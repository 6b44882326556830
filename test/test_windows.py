"""model/windows.py: support grid, window preparation, Eq. 9 chaining, Eqs. 10-11 scaling, streaming."""
from __future__ import annotations

import numpy as np
import pytest

from model.windows import select_support_grid


# ----------------------------------------------------------------------------------------
# select_support_grid
# ----------------------------------------------------------------------------------------
def _brute_force_grid(uv, vis, alive, height, width, grid):
    out = np.full(grid * grid, -1, dtype=np.int64)
    best = np.full(grid * grid, np.inf)
    cw, ch = width / grid, height / grid
    for i in range(uv.shape[0]):
        x, y = uv[i, 0] + 0.5, uv[i, 1] + 0.5
        if not (vis[i] and alive[i] and np.isfinite(x) and np.isfinite(y)):
            continue
        if not (0 <= x <= width and 0 <= y <= height):
            continue
        c = min(int(x / cw), grid - 1)
        r = min(int(y / ch), grid - 1)
        d = (x - (c + 0.5) * cw) ** 2 + (y - (r + 0.5) * ch) ** 2
        k = r * grid + c
        if d < best[k]:
            best[k], out[k] = d, i
    return out


def test_grid_picks_nearest_visible_track_per_cell():
    # 2x2 grid over a 100x100 image: cell centres at (24.5, 24.5), (74.5, 24.5), ...
    uv = np.array(
        [
            [10.0, 10.0],  # cell 0, far from centre
            [24.0, 25.0],  # cell 0, nearest -> chosen
            [24.5, 24.5],  # cell 0, exactly at centre but NOT visible
            [70.0, 20.0],  # cell 1, alone but not alive
            [80.0, 80.0],  # cell 3
            [74.0, 74.0],  # cell 3, nearest
            [np.nan, 5.0],  # invalid
            [150.0, 10.0],  # outside the image
        ],
        dtype=np.float32,
    )
    vis = np.array([1, 1, 0, 1, 1, 1, 1, 1], bool)
    alive = np.array([1, 1, 1, 0, 1, 1, 1, 1], bool)
    sel = select_support_grid(uv, vis, alive, 100, 100, grid=2)
    assert sel.dtype == np.int64 and sel.shape == (4,)
    assert sel.tolist() == [1, -1, -1, 5]


def test_grid_matches_brute_force_random():
    rng = np.random.default_rng(0)
    for trial in range(5):
        m = int(rng.integers(0, 3000))
        h, w = int(rng.integers(20, 500)), int(rng.integers(20, 700))
        uv = np.stack([rng.uniform(-20, w + 20, m), rng.uniform(-20, h + 20, m)], -1).astype(np.float32)
        vis = rng.random(m) < 0.8
        alive = rng.random(m) < 0.9
        grid = int(rng.integers(1, 30))
        got = select_support_grid(uv, vis, alive, h, w, grid=grid)
        want = _brute_force_grid(uv.astype(np.float64), vis, alive, h, w, grid)
        np.testing.assert_array_equal(got, want)


def test_grid_empty_and_bad_shapes():
    sel = select_support_grid(np.zeros((0, 2)), np.zeros(0, bool), np.zeros(0, bool), 10, 10, grid=3)
    assert sel.tolist() == [-1] * 9
    with pytest.raises(ValueError):
        select_support_grid(np.zeros((5, 3)), np.zeros(5, bool), np.zeros(5, bool), 10, 10)
    with pytest.raises(ValueError):
        select_support_grid(np.zeros((5, 2)), np.zeros(4, bool), np.zeros(5, bool), 10, 10)
    with pytest.raises(ValueError):
        select_support_grid(np.zeros((5, 2)), np.zeros(5, bool), np.zeros(5, bool), 0, 10)
