"""Video input for `seurat track`: frames, stamps, resizing and intrinsics.

- `VideoReader(path, max_frames)`: RGB frames of anything OpenCV reads, with stamps from the
  frame rate starting at `VIDEO_EPOCH_NS`.
- `resized_size`, `resize_rgb`, `scale_intrinsics`: `--resize W` (long side) with the camera
  matrix kept consistent (pixel-centre convention: u' = (u + 0.5) * s - 0.5).
- `fov_intrinsics(width, height, fov_deg)`: pinhole K from a horizontal field of view.
- `load_camera_info_yaml(path)`: the ROS camera_calibration YAML format.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from seurat_ros.errors import SeuratError

#: First stamp of a video's frames (matches `Scene.frame_stamps`' default start).
VIDEO_EPOCH_NS = 1_700_000_000_000_000_000
#: Frame rate assumed when a video does not say.
DEFAULT_FPS = 30.0
#: Default horizontal field of view (degrees) when no intrinsics are given.
DEFAULT_FOV_DEG = 60.0
#: Largest frame accepted (pixels), checked before any work on it.
MAX_PIXELS = 8192 * 8192


@dataclass(frozen=True)
class Frame:
    """One video frame: index, stamp (ns), rgb (H, W, 3) uint8."""

    index: int
    stamp_ns: int
    rgb: np.ndarray


def check_size(width: int, height: int, what: str) -> None:
    if width <= 0 or height <= 0:
        raise SeuratError(f"{what}: bad frame size {width}x{height}")
    if width * height > MAX_PIXELS:
        raise SeuratError(f"{what}: frame {width}x{height} is larger than {MAX_PIXELS} pixels")


def resized_size(width: int, height: int, long_side: int | None) -> tuple[int, int]:
    """(width, height) scaled so that the long side is `long_side` (None or 0: unchanged)."""
    if not long_side:
        return width, height
    if long_side < 16:
        raise SeuratError(f"--resize {long_side}: the long side must be at least 16 pixels")
    s = long_side / max(width, height)
    return max(int(round(width * s)), 1), max(int(round(height * s)), 1)


def resize_rgb(rgb: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H, W, 3) -> (h, w, 3) for size (w, h); area filter when shrinking."""
    h, w = rgb.shape[:2]
    if (w, h) == tuple(size):
        return rgb
    interp = cv2.INTER_AREA if size[0] < w else cv2.INTER_LINEAR
    return cv2.resize(rgb, tuple(size), interpolation=interp)


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """(3, 3) K of an image resized by (sx, sy), pixel-centre convention."""
    K2 = np.array(K, dtype=np.float64, copy=True)
    K2[0, 0] *= sx
    K2[0, 1] *= sx
    K2[1, 1] *= sy
    K2[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    K2[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return K2


def fov_intrinsics(width: int, height: int, fov_deg: float = DEFAULT_FOV_DEG) -> np.ndarray:
    """(3, 3) pinhole K with square pixels, principal point at the image centre."""
    if not (0.0 < fov_deg < 180.0) or not math.isfinite(fov_deg):
        raise SeuratError(f"--fov {fov_deg}: the field of view must be in (0, 180) degrees")
    f = 0.5 * width / math.tan(math.radians(fov_deg) / 2.0)
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def load_camera_info_yaml(path: str | Path) -> tuple[np.ndarray, int, int]:
    """ROS camera_calibration YAML -> (K (3, 3), width, height)."""
    import yaml  # a dependency of rclpy

    p = Path(path)
    try:
        doc = yaml.safe_load(p.read_text())
    except OSError as exc:
        raise SeuratError(f"{p}: cannot read camera info ({exc.strerror or exc})") from exc
    except yaml.YAMLError as exc:
        raise SeuratError(f"{p}: not a YAML file ({str(exc).splitlines()[0]})") from exc
    if not isinstance(doc, dict):
        raise SeuratError(f"{p}: not a camera_calibration YAML (no mapping at the top)")
    try:
        width, height = int(doc["image_width"]), int(doc["image_height"])
        cm = doc["camera_matrix"]
        rows, cols, data = int(cm["rows"]), int(cm["cols"]), [float(x) for x in cm["data"]]
    except (KeyError, TypeError, ValueError) as exc:
        raise SeuratError(f"{p}: camera_calibration YAML needs image_width, image_height and "
                          f"camera_matrix {{rows, cols, data}} ({type(exc).__name__}: {exc})") from exc
    if (rows, cols) != (3, 3) or len(data) != 9:
        raise SeuratError(f"{p}: camera_matrix must be 3x3 with 9 values, got {rows}x{cols} with {len(data)}")
    K = np.array(data, dtype=np.float64).reshape(3, 3)
    if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise SeuratError(f"{p}: camera_matrix needs positive finite fx, fy")
    check_size(width, height, str(p))
    return K, width, height


class VideoReader:
    """RGB frames of a video file, at most `max_frames` (None: all)."""

    def __init__(self, path: str | Path, max_frames: int | None = None) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise SeuratError(f"{self.path}: no such file")
        cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            raise SeuratError(f"{self.path}: OpenCV cannot open this video")
        self._cap = cap
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        self.fps = fps if math.isfinite(fps) and 0.1 <= fps <= 10_000 else DEFAULT_FPS
        self.width = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH) or 0)
        self.height = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT) or 0)
        count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        self.max_frames = max_frames
        if max_frames is not None and max_frames <= 0:
            raise SeuratError(f"--max-frames {max_frames}: must be positive")
        self.frame_count_hint = min(count, max_frames) if (count > 0 and max_frames) else (count or max_frames or None)
        if self.width and self.height:
            check_size(self.width, self.height, str(self.path))

    def stamp_ns(self, index: int) -> int:
        return VIDEO_EPOCH_NS + int(round(index * 1e9 / self.fps))

    def __iter__(self) -> Iterator[Frame]:
        i = 0
        try:
            while self.max_frames is None or i < self.max_frames:
                ok, bgr = self._cap.read()
                if not ok or bgr is None:
                    break
                if bgr.ndim == 2:
                    rgb = cv2.cvtColor(bgr, cv2.COLOR_GRAY2RGB)
                else:
                    rgb = cv2.cvtColor(bgr[:, :, :3], cv2.COLOR_BGR2RGB)
                check_size(rgb.shape[1], rgb.shape[0], str(self.path))
                if i == 0:
                    self.height, self.width = rgb.shape[:2]
                elif rgb.shape[:2] != (self.height, self.width):
                    raise SeuratError(f"{self.path}: frame {i} is {rgb.shape[1]}x{rgb.shape[0]}, "
                                      f"frame 0 was {self.width}x{self.height}")
                yield Frame(i, self.stamp_ns(i), rgb)
                i += 1
        finally:
            self._cap.release()
        if i == 0:
            raise SeuratError(f"{self.path}: no frames could be decoded")
