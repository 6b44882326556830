"""Classical point tracker (OpenCV pyramidal Lucas-Kanade, forward-backward checked).

This is the built-in tracker of `seurat track`: it turns a video into query tracks and dense
supporting tracks in the layout of CONTRACT §1 (ids unique uint32, a track starts visible at
its first frame, occluded frames carry the tracker's estimated position, a track missing from a
frame is occluded there).

Building blocks (pure functions, also meant for the node's support tracker):
- `track_step(prev, nxt, pts, params) -> (new_pts, ok)`  (the forward-backward LK step of
  `seurat_ros.lk_support`, shared with the node's support tracker)
- `good_features(gray, max_count, exclude_uv, min_distance)`  Shi-Tomasi corners for new queries
- `grid_points(h, w, spacing)`, `empty_grid_cells(...)`        grid queries / dense support

`KLTTracker` runs the per-frame state machine: track, check, mark occluded, end lost tracks,
re-spawn where coverage runs out. Decisions about a frame (end a track whose last frames were
occluded, drop a track seen at a single frame) are known a few frames later, so `step` returns
frames once they are final (`delay` frames later) and `finish` returns the rest.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Literal

import cv2
import numpy as np

from seurat_ros.model.scene import Tracks
from seurat_ros.lk_support import lk_forward_backward, to_gray
from seurat_ros.model.geometry import inside_image

__all__ = ["to_gray", "track_step", "KLTTracker", "FrameTracks", "LKParams", "frames_to_tracks", "good_features",
           "grid_points", "SUPPORT_ID_BASE"]

#: Ids of supporting tracks start here so they never collide with query ids.
SUPPORT_ID_BASE = 0x8000_0000


@dataclass(frozen=True)
class LKParams:
    """Pyramidal Lucas-Kanade and forward-backward check settings."""

    win: int = 21                 # square window, pixels
    levels: int = 3               # pyramid levels above the base
    fb_thresh: float = 1.0        # forward-backward error (pixels) above which a point is occluded


def track_step(prev: np.ndarray, nxt: np.ndarray, pts: np.ndarray,
               params: LKParams = LKParams()) -> tuple[np.ndarray, np.ndarray]:
    """One frame of LK with the forward-backward check (the node's step, `lk_support`).

    prev, nxt: (H, W) uint8 gray; pts (N, 2) float pixels in prev.
    Returns (new_pts (N, 2) float32, ok (N,) bool); ok = converged both ways, round trip within
    `fb_thresh` and inside the image.
    """
    pts = np.ascontiguousarray(pts, dtype=np.float32).reshape(-1, 2)
    return lk_forward_backward(prev, nxt, pts, params.win, params.levels, params.fb_thresh)


def inside(uv: np.ndarray, height: int, width: int) -> np.ndarray:
    """(N, 2) pixels -> (N,) bool, finite and inside the image (pixel-centre convention)."""
    return inside_image(uv, height, width)


def occupancy_mask(height: int, width: int, uv: np.ndarray, radius: float) -> np.ndarray:
    """(H, W) uint8 mask, 255 where a new point may go (farther than `radius` from every uv)."""
    mask = np.full((height, width), 255, np.uint8)
    r = max(int(round(radius)), 1)
    for u, v in np.round(uv[np.isfinite(uv).all(axis=1)]).astype(int):
        cv2.circle(mask, (int(u), int(v)), r, 0, -1)
    return mask


def good_features(gray: np.ndarray, max_count: int, exclude_uv: np.ndarray | None = None,
                  min_distance: float = 8.0, quality: float = 0.01, border: int = 4) -> np.ndarray:
    """Shi-Tomasi corners: (K, 2) float32 pixels, K <= max_count, each farther than
    `min_distance` from the points in `exclude_uv` and from each other."""
    h, w = gray.shape
    if max_count <= 0:
        return np.zeros((0, 2), np.float32)
    mask = occupancy_mask(h, w, exclude_uv if exclude_uv is not None else np.zeros((0, 2)), min_distance)
    if border > 0:
        mask[:border], mask[-border:], mask[:, :border], mask[:, -border:] = 0, 0, 0, 0
    pts = cv2.goodFeaturesToTrack(gray, maxCorners=int(max_count), qualityLevel=quality,
                                  minDistance=float(min_distance), mask=mask, blockSize=7)
    if pts is None:
        return np.zeros((0, 2), np.float32)
    return pts.reshape(-1, 2).astype(np.float32)


def grid_points(height: int, width: int, spacing: float, shape: tuple[int, int] | None = None) -> np.ndarray:
    """(G, 2) float32 cell centres of a regular grid, centred in the image: cells of about
    `spacing` pixels, or exactly `shape` = (columns, rows) cells when given."""
    nx, ny = shape if shape is not None else (max(int(width // spacing), 1), max(int(height // spacing), 1))
    if nx <= 0 or ny <= 0:
        raise ValueError(f"bad grid shape {nx}x{ny}")
    xs = (np.arange(nx) + 0.5) * (width / nx) - 0.5
    ys = (np.arange(ny) + 0.5) * (height / ny) - 0.5
    gx, gy = np.meshgrid(xs, ys)
    return np.stack([gx.ravel(), gy.ravel()], axis=1).astype(np.float32)


def empty_grid_cells(grid: np.ndarray, uv: np.ndarray, radius: float) -> np.ndarray:
    """(G,) bool: grid points with no point of `uv` (M, 2) within `radius` (Chebyshev distance)."""
    if len(uv) == 0 or len(grid) == 0:
        return np.ones(len(grid), bool)
    taken = np.zeros(len(grid), bool)
    # bucket the tracked points by grid neighbourhood: exact and O((G + M) log M) via sorting by u
    order = np.argsort(uv[:, 0])
    us = uv[order, 0]
    for gi, (gu, gv) in enumerate(grid):
        lo, hi = np.searchsorted(us, [gu - radius, gu + radius], side="left")
        if hi > lo and np.any(np.abs(uv[order[lo:hi], 1] - gv) <= radius):
            taken[gi] = True
    return ~taken


def texture_ok(gray: np.ndarray, uv: np.ndarray, block: int = 7, rel: float = 0.01) -> np.ndarray:
    """(K,) bool: Shi-Tomasi score at `uv` above `rel` times the frame's strongest score
    (a point in a flat region cannot be tracked and would die at once)."""
    if len(uv) == 0:
        return np.zeros(0, bool)
    eig = cv2.cornerMinEigenVal(gray, block)
    h, w = gray.shape
    iu = np.clip(np.round(uv[:, 0]).astype(int), 0, w - 1)
    iv = np.clip(np.round(uv[:, 1]).astype(int), 0, h - 1)
    top = float(eig.max())
    return eig[iv, iu] > rel * top if top > 0 else np.zeros(len(uv), bool)


@dataclass
class FrameTracks:
    """The tracks of one frame: ids (N,) uint32, uv (N, 2) float32, vis (N,) bool."""

    index: int
    ids: np.ndarray
    uv: np.ndarray
    vis: np.ndarray


@dataclass
class _Pending:
    index: int
    ids: np.ndarray
    uv: np.ndarray
    vis: np.ndarray


@dataclass
class KLTTracker:
    """Online tracker of one point set (queries or support).

    mode "features": keep ~`count` Shi-Tomasi corners alive (at least `min_distance` apart).
    mode "grid":     keep every cell of a grid covered: cells of `spacing` pixels, or exactly
                     `grid_shape` = (columns, rows) cells (then `spacing` is set from it).
    A point whose forward-backward check fails is occluded at that frame (position: the LK
    estimate); after more than `max_occluded` consecutive occluded frames, or when it leaves the
    image, the track ends and its trailing occluded frames are dropped. Tracks seen at fewer than
    `min_visible` frames are dropped entirely.
    """

    height: int
    width: int
    mode: Literal["features", "grid"] = "features"
    count: int = 256
    spacing: float = 10.0
    min_distance: float = 8.0
    params: LKParams = field(default_factory=LKParams)
    max_occluded: int = 4
    min_visible: int = 2
    respawn_fraction: float = 0.05   # features mode: spawn when more than this fraction is missing
    id_base: int = 0
    grid_shape: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        if self.height <= 0 or self.width <= 0:
            raise ValueError(f"bad image size {self.width}x{self.height}")
        if self.mode not in ("features", "grid"):
            raise ValueError(f"unknown mode {self.mode!r}")
        if self.mode == "features" and self.count <= 0:
            raise ValueError("count must be positive")
        if self.mode == "grid" and self.grid_shape is not None:
            nx, ny = self.grid_shape
            if nx <= 0 or ny <= 0 or nx > self.width or ny > self.height:
                raise ValueError(f"grid {nx}x{ny} does not fit a {self.width}x{self.height} image")
            self.spacing = min(self.width / nx, self.height / ny)
        if self.mode == "grid" and self.spacing < 2:
            raise ValueError("grid spacing must be at least 2 pixels")
        self._grid = (grid_points(self.height, self.width, self.spacing, self.grid_shape)
                      if self.mode == "grid" else None)
        self._next_id = int(self.id_base)
        self._frame = -1
        self._grays: deque[np.ndarray] = deque(maxlen=self.max_occluded + 1)   # frames t-1, t-2, ...
        self._reset_alive()
        # per-track bookkeeping, for the final filter
        self._last_visible: dict[int, int] = {}
        self._visible_count: dict[int, int] = {}
        self._ended: dict[int, int] = {}    # track id -> frame at which it was ended
        self._pending: deque[_Pending] = deque()

    def _reset_alive(self) -> None:
        # alive tracks (K,)
        self._ids = np.zeros(0, np.uint32)
        self._uv = np.zeros((0, 2), np.float32)       # current position (estimate while occluded)
        self._anchor = np.zeros((0, 2), np.float32)   # position at the last visible frame
        self._streak = np.zeros(0, np.int64)          # consecutive occluded frames
        self._nvis = np.zeros(0, np.int64)            # visible frames so far

    def _track(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(K, 2) new positions and (K,) ok. A visible track is followed from the previous frame;
        an occluded one from its last visible frame and position (re-acquired when the
        forward-backward check passes there again)."""
        new_uv = self._uv.copy()
        ok = np.zeros(self.num_alive, bool)
        for k in np.unique(self._streak).tolist():
            sel = np.flatnonzero(self._streak == k)
            ref = self._grays[k]                       # the frame of the last visible position
            uv_k, ok_k = track_step(ref, gray, self._anchor[sel], self.params)
            # an estimate outside the image is no estimate: hold the last visible position (a track
            # really leaving the image ends after `max_occluded` frames, its held frames dropped)
            good = inside(uv_k, self.height, self.width)
            new_uv[sel] = np.where(good[:, None], uv_k, self._anchor[sel])
            ok[sel] = ok_k & good
        return new_uv, ok

    # the frames that decide about frame f are f .. f + delay
    @property
    def delay(self) -> int:
        return self.max_occluded + max(self.min_visible - 1, 0)

    @property
    def num_alive(self) -> int:
        return int(self._ids.size)

    @property
    def num_started(self) -> int:
        return self._next_id - int(self.id_base)

    def _new_ids(self, k: int) -> np.ndarray:
        if self._next_id + k > 0xFFFF_FFFF:
            raise OverflowError("track ids exhausted (uint32)")
        ids = np.arange(self._next_id, self._next_id + k, dtype=np.uint32)
        self._next_id += k
        return ids

    def _spawn_points(self, gray: np.ndarray) -> np.ndarray:
        if self.mode == "features":
            missing = self.count - self.num_alive
            if missing <= 0 or (self.num_alive > 0 and missing < max(1, int(self.respawn_fraction * self.count))):
                return np.zeros((0, 2), np.float32)
            return good_features(gray, missing, self._uv, self.min_distance)
        assert self._grid is not None
        free = self._grid[empty_grid_cells(self._grid, self._uv, 0.75 * self.spacing)]
        return free[texture_ok(gray, free)]

    def step(self, gray: np.ndarray) -> list[FrameTracks]:
        """Advance by one frame ((H, W) uint8). Returns the frames that became final."""
        if gray.shape != (self.height, self.width):
            raise ValueError(f"frame size {gray.shape[::-1]} differs from the tracker's {(self.width, self.height)}")
        self._frame += 1
        t = self._frame
        if self._grays and self.num_alive:
            new_uv, ok = self._track(gray)
            streak = np.where(ok, 0, self._streak + 1)
            anchor = np.where(ok[:, None], new_uv, self._anchor)
            alive = inside(new_uv, self.height, self.width) & (streak <= self.max_occluded)
            for tid in self._ids[~alive].tolist():
                self._ended[tid] = t
            self._ids, self._uv, self._anchor = self._ids[alive], new_uv[alive], anchor[alive]
            self._streak, self._nvis = streak[alive], self._nvis[alive] + ok[alive]
            vis = ok[alive]
        else:
            vis = np.ones(self.num_alive, bool)
        new = self._spawn_points(gray)
        if len(new):
            self._ids = np.concatenate([self._ids, self._new_ids(len(new))])
            self._uv = np.concatenate([self._uv, new.astype(np.float32)])
            self._anchor = np.concatenate([self._anchor, new.astype(np.float32)])
            self._streak = np.concatenate([self._streak, np.zeros(len(new), np.int64)])
            self._nvis = np.concatenate([self._nvis, np.ones(len(new), np.int64)])
            vis = np.concatenate([vis, np.ones(len(new), bool)])
        for tid, n in zip(self._ids[vis].tolist(), self._nvis[vis].tolist()):
            self._last_visible[tid] = t
            self._visible_count[tid] = n
        self._pending.append(_Pending(t, self._ids.copy(), self._uv.copy(), vis.copy()))
        self._grays.appendleft(gray)
        out = []
        while self._pending and self._pending[0].index <= t - self.delay:
            out.append(self._finalize(self._pending.popleft()))
        if t % 32 == 0:
            self._prune()
        return out

    def finish(self) -> list[FrameTracks]:
        """End of the stream: every remaining frame, with trailing occluded frames dropped."""
        for tid in self._ids.tolist():
            self._ended[tid] = self._frame + 1
        out = [self._finalize(p) for p in self._pending]
        self._pending.clear()
        self._reset_alive()
        self._ended.clear()
        self._last_visible.clear()
        self._visible_count.clear()
        return out

    def _finalize(self, p: _Pending) -> FrameTracks:
        keep = np.ones(p.ids.size, bool)
        for i, tid in enumerate(p.ids.tolist()):
            if tid not in self._ended:
                continue                     # still alive: its frames so far stand (undecided: kept)
            if p.index > self._last_visible.get(tid, -1):
                keep[i] = False              # trailing occlusion of an ended track
            elif self._visible_count.get(tid, 0) < self.min_visible:
                keep[i] = False              # seen too briefly to be a track
        return FrameTracks(p.index, p.ids[keep], p.uv[keep], p.vis[keep])

    def _prune(self) -> None:
        """Forget ended tracks that no pending frame holds any more (bounded memory on long videos)."""
        first = self._pending[0].index if self._pending else self._frame + 1
        gone = [tid for tid, t_end in self._ended.items() if t_end <= first]
        for tid in gone:
            del self._ended[tid]
            self._last_visible.pop(tid, None)
            self._visible_count.pop(tid, None)


def frames_to_tracks(frames: list[FrameTracks], num_frames: int | None = None) -> Tracks:
    """Dense `Tracks` (T, N) from per-frame records (small sequences only: tests, plots)."""
    t_count = num_frames if num_frames is not None else (max((f.index for f in frames), default=-1) + 1)
    all_ids = np.unique(np.concatenate([f.ids for f in frames])) if frames else np.zeros(0, np.uint32)
    n = all_ids.size
    uv = np.full((t_count, n, 2), np.nan, np.float32)
    vis = np.zeros((t_count, n), bool)
    alive = np.zeros((t_count, n), bool)
    for f in frames:
        col = np.searchsorted(all_ids, f.ids)
        uv[f.index, col] = f.uv
        vis[f.index, col] = f.vis
        alive[f.index, col] = True
    return Tracks(uv=uv, vis=vis, alive=alive, ids=all_ids.astype(np.uint32))
