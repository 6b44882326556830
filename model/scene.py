"""Plain data containers shared by the synthetic world, the bag tools, the baselines and the model.

Conventions (CONTRACT §1): pixels with (0, 0) at the centre of the top-left pixel (OpenCV),
camera optical frame x right / y down / z forward, metres. Arrays are time-major: (T, N, ...).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Tracks:
    """2D tracks of N points over T frames.

    uv:    (T, N, 2) float32 pixels. Positions are defined (finite) wherever `alive` is true,
           including occluded frames (a tracker's estimate there). NaN where not alive.
    vis:   (T, N) bool, visible (implies alive).
    alive: (T, N) bool, the track exists at this frame (it has started and not been ended / lost).
    ids:   (N,) uint32 track ids.
    """

    uv: np.ndarray
    vis: np.ndarray
    alive: np.ndarray
    ids: np.ndarray

    @property
    def num_frames(self) -> int:
        return int(self.uv.shape[0])

    @property
    def num_tracks(self) -> int:
        return int(self.uv.shape[1])


@dataclass
class Scene:
    """One synthetic (or recorded) sequence with everything the node, the model and the metrics need."""

    seed: int
    family: str                      # camera motion family, e.g. "static", "dolly", "orbit", "shake", "rotation"
    K: np.ndarray                    # (3, 3) float64 intrinsics
    height: int
    width: int
    query: Tracks                    # query tracks as a tracker reports them (noisy, or oracle = truth)
    query_gt: Tracks                 # true 2D positions and true visibility of the same tracks
    query_first: np.ndarray          # (N,) int, TAPVid query frame: first frame the query is visible
    query_depth: np.ndarray          # (T, N) float32 true depth z (defined also when occluded)
    query_xyz: np.ndarray            # (T, N, 3) float32 true 3D points, optical frame
    support: Tracks                  # dense supporting tracks as a tracker reports them
    support_gt: Tracks               # their truth
    support_depth: np.ndarray        # (T, M) float32 true depth z of the supporting tracks
    images: np.ndarray | None = None      # (T, H, W, 3) uint8 RGB
    depth: np.ndarray | None = None       # (T, H, W) float32 true depth maps (metres)
    mono_depth: np.ndarray | None = None  # (T, H, W) float32 per-frame "monocular" estimate (metres)
    stamps_ns: np.ndarray | None = None   # (T,) int64 frame stamps; default 30 Hz from 0
    meta: dict = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return self.query.num_frames

    def frame_stamps(self, rate_hz: float = 30.0, start_ns: int = 1_700_000_000_000_000_000) -> np.ndarray:
        if self.stamps_ns is not None:
            return self.stamps_ns
        return start_ns + (np.arange(self.num_frames, dtype=np.int64) * int(round(1e9 / rate_hz)))
