"""Supporting tracks from the camera image when no `support_tracks` topic is published.

A `grid` x `grid` set of points (the cell centres of `seurat_ros.model.lifting.support.select_support_grid`) is seeded
at every window start (every `stride` frames) and tracked frame to frame with OpenCV pyramidal
Lucas-Kanade. A point stays visible while the forward-backward check passes (track t-1 -> t, then
back t -> t-1, the round trip must land within `fb_max_px` of where it started) and it stays inside
the image; once lost it is reported occluded at its last good position until its generation ends.

Each generation lives `window + stride - 1` frames, so whatever phase the lifter's windows have
relative to the seeding, some generation spans every window from its first frame to its last.
Ids: generation g, cell i -> g * grid**2 + i (uint32, wrapping), unique among live generations.

Shapes: M = live generations * grid**2 supporting tracks, (H, W) image.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from seurat_ros.config import DEFAULTS, PAPER_SUPPORT_GRID
from seurat_ros.model.geometry import inside_image


@dataclass(frozen=True)
class SupportFrame:
    """Supporting tracks at one frame: ids (M,) uint32, uv (M, 2) float32 pixels, vis (M,) bool."""

    ids: np.ndarray
    uv: np.ndarray
    vis: np.ndarray


def grid_seeds(height: int, width: int, grid: int) -> np.ndarray:
    """(grid*grid, 2) float32 cell centres, row-major, OpenCV pixel convention."""
    if height <= 0 or width <= 0 or grid <= 0:
        raise ValueError(f"height, width and grid must be positive, got {height}, {width}, {grid}")
    cols = (np.arange(grid, dtype=np.float64) + 0.5) * width / grid - 0.5  # (G,)
    rows = (np.arange(grid, dtype=np.float64) + 0.5) * height / grid - 0.5  # (G,)
    xx, yy = np.meshgrid(cols, rows)  # (G, G) each
    return np.stack([xx.reshape(-1), yy.reshape(-1)], axis=1).astype(np.float32)


def to_gray(image: np.ndarray) -> np.ndarray:
    """(H, W) uint8 grey of an (H, W, 3) RGB or (H, W) / (H, W, 1) mono uint8 image."""
    img = np.asarray(image)
    if img.dtype != np.uint8:
        raise ValueError(f"image must be uint8, got {img.dtype}")
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim == 2:
        return np.ascontiguousarray(img)
    if img.ndim == 3 and img.shape[2] == 3:
        return cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY)
    raise ValueError(f"image must be (H, W), (H, W, 1) or (H, W, 3), got {img.shape}")


def lk_forward_backward(
    prev: np.ndarray,
    cur: np.ndarray,
    pts: np.ndarray,
    win_size: int,
    max_level: int,
    fb_max_px: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Track pts (K, 2) float32 from grey `prev` to grey `cur`.

    Returns (new (K, 2) float32, ok (K,) bool): ok where both LK passes converged, the round
    trip error is below `fb_max_px` and the new position is inside the image.
    """
    k = pts.shape[0]
    if k == 0:
        return pts.reshape(0, 2).astype(np.float32), np.zeros(0, dtype=bool)
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
    p0 = np.ascontiguousarray(pts, dtype=np.float32).reshape(-1, 1, 2)  # (K, 1, 2)
    p1, st1, _ = cv2.calcOpticalFlowPyrLK(prev, cur, p0, None, winSize=(win_size, win_size), maxLevel=max_level,
                                          criteria=crit)
    p0b, st2, _ = cv2.calcOpticalFlowPyrLK(cur, prev, p1, None, winSize=(win_size, win_size), maxLevel=max_level,
                                           criteria=crit)
    new = p1.reshape(k, 2)
    fb = np.linalg.norm(p0b.reshape(k, 2) - pts, axis=1)  # (K,)
    ok = (st1.reshape(k) == 1) & (st2.reshape(k) == 1) & np.isfinite(fb) & (fb < fb_max_px)
    ok &= inside_image(new, cur.shape[0], cur.shape[1])
    return new.astype(np.float32), ok


class LKSupportTracker:
    """Grid tracks seeded every `stride` frames on the image stream, tracked with pyramidal LK."""

    #: LK patch side: 11 px costs ~half of 15 px per point (LK is per-point work) and scored APD
    #: 41.0 against 41.5 over 10 synthetic test bags with the node's own grid (docs/perf.md)
    WIN_SIZE = 11

    def __init__(self, grid: int = PAPER_SUPPORT_GRID, window: int = DEFAULTS.window, stride: int = DEFAULTS.stride, win_size: int = WIN_SIZE, max_level: int = 3,
                 fb_max_px: float = 1.0) -> None:
        if grid < 1 or window < 1 or stride < 1:
            raise ValueError(f"grid, window and stride must be >= 1, got {grid}, {window}, {stride}")
        self.grid = int(grid)
        self.stride = int(stride)
        self.lifetime = int(window) + int(stride) - 1  # frames a generation is reported
        self.win_size = int(win_size)
        self.max_level = int(max_level)
        self.fb_max_px = float(fb_max_px)
        self._id_period = max(1, (2**32) // (self.grid * self.grid))
        self.reset()

    def reset(self) -> None:
        """Forget everything: the next frame seeds generation 0's successor anew (window start)."""
        self._prev: np.ndarray | None = None  # (H, W) uint8
        self._frame = 0  # frames since reset
        self._next_gen = getattr(self, "_next_gen", 0)
        # each generation: [gen, born_frame, uv (G2, 2) float32, vis (G2,) bool]
        self._gens: list[list] = []

    def step(self, gray: np.ndarray) -> SupportFrame:
        """Advance to the next frame (H, W) uint8; returns every live generation's tracks at it."""
        if gray.ndim != 2 or gray.dtype != np.uint8:
            raise ValueError(f"gray must be (H, W) uint8, got {gray.shape} {gray.dtype}")
        if self._prev is not None and self._prev.shape != gray.shape:
            self.reset()
        if self._prev is not None and self._gens:
            self._track(self._prev, gray)
        self._gens = [g for g in self._gens if self._frame - g[1] < self.lifetime]
        if self._frame % self.stride == 0:
            seeds = grid_seeds(gray.shape[0], gray.shape[1], self.grid)
            self._gens.append([self._next_gen % self._id_period, self._frame, seeds, np.ones(len(seeds), dtype=bool)])
            self._next_gen += 1
        self._prev = gray
        self._frame += 1
        return self._current()

    def _track(self, prev: np.ndarray, cur: np.ndarray) -> None:
        live = [(g, np.flatnonzero(g[3])) for g in self._gens]
        pts = [g[2][idx] for g, idx in live]
        if not pts or sum(len(p) for p in pts) == 0:
            return
        allp = np.concatenate(pts, axis=0)  # (K, 2)
        new, ok = lk_forward_backward(prev, cur, allp, self.win_size, self.max_level, self.fb_max_px)
        start = 0
        for g, idx in live:
            n = len(idx)
            o, q = ok[start:start + n], new[start:start + n]
            g[2][idx[o]] = q[o]
            g[3][idx[~o]] = False
            start += n

    def _current(self) -> SupportFrame:
        g2 = self.grid * self.grid
        if not self._gens:
            return SupportFrame(np.zeros(0, np.uint32), np.zeros((0, 2), np.float32), np.zeros(0, bool))
        ids = np.concatenate([(np.uint64(g[0]) * np.uint64(g2) + np.arange(g2, dtype=np.uint64)) for g in self._gens])
        uv = np.concatenate([g[2] for g in self._gens], axis=0).astype(np.float32)
        vis = np.concatenate([g[3] for g in self._gens]).copy()
        return SupportFrame((ids % np.uint64(2**32)).astype(np.uint32), uv, vis)
