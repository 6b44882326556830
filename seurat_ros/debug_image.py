"""The node's `debug_image`: each output frame's tracks drawn on its input image, coloured by ratio.

Pure logic, no ROS: `ImageCache` keeps the last input images by stamp (the output of a frame comes
up to `window - 1` frames after its image), `render` draws one output frame. Dots are visible
tracks, rings occluded ones; blue is a ratio below 1 (approaching), red above 1 (receding),
saturating at 1/2 and 2 (`seurat_ros.plotting.ratio_colors`, the same colours as `seurat plot`).
"""
from __future__ import annotations

from collections import OrderedDict
from threading import Lock

import numpy as np

#: grey of the canvas where the frame's image was not received (support_tracks only, or too late)
CANVAS_GREY = 64


class ImageCache:
    """Thread-safe stamp -> (H, W, 3) uint8 RGB, the newest `capacity` images."""

    def __init__(self, capacity: int) -> None:
        self.capacity = max(1, int(capacity))
        self._images: OrderedDict[int, np.ndarray] = OrderedDict()
        self._lock = Lock()

    def put(self, stamp: int, rgb: np.ndarray) -> None:
        with self._lock:
            self._images[int(stamp)] = rgb
            self._images.move_to_end(int(stamp))
            while len(self._images) > self.capacity:
                self._images.popitem(last=False)

    def pop(self, stamp: int) -> np.ndarray | None:
        """The image of `stamp` (None if absent); it and every older image are forgotten."""
        with self._lock:
            img = self._images.pop(int(stamp), None)
            for s in [s for s in self._images if s < stamp]:
                del self._images[s]
            return img

    def clear(self) -> None:
        with self._lock:
            self._images.clear()

    def __len__(self) -> int:
        with self._lock:
            return len(self._images)


def render(rgb: np.ndarray | None, size: tuple[int, int], uv: np.ndarray, ratio: np.ndarray,
           visible: np.ndarray, max_ratio: float = 2.0) -> np.ndarray:
    """(H, W, 3) uint8 RGB of the tracks (N,) at uv (N, 2) drawn on `rgb` (a grey canvas of
    size (height, width) where None or of another size)."""
    from seurat_ros.plotting import draw_tracks

    h, w = size
    if rgb is None or rgb.shape[:2] != (h, w):
        rgb = np.full((h, w, 3), CANVAS_GREY, np.uint8)
    radius = max(2, round(min(h, w) / 160))
    uv = np.asarray(uv, np.float32)
    ok = np.isfinite(uv).all(axis=1)  # (N,) a track with no position at this frame is not drawn
    bgr = draw_tracks(rgb, uv[ok], np.asarray(ratio, np.float32)[ok], np.asarray(visible, bool)[ok],
                      max_ratio=max_ratio, radius=radius)
    return np.ascontiguousarray(bgr[:, :, ::-1])
