"""sensor_msgs/CameraInfo <-> pinhole intrinsics."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from seurat_ros.msg_adapters._buffer import as_int
from seurat_ros.msg_adapters.errors import MessageError

WHAT = "CameraInfo"


#: where fx, fy, cx, cy come from: `p` (the rectified projection, the ROS convention; `k` where `p`
#: is all zero) or `k` (the raw camera matrix; `p` where `k` is all zero)
INTRINSICS_SOURCES = ("p", "k")


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels (OpenCV convention) of a width x height image.

    `source` is the matrix they were read from ("p" or "k"); `distortion` the non-zero
    coefficients of `d` (empty: none), `roi` (x_offset, y_offset, width, height) where the message
    has a region of interest other than the full image, `binning` (x, y) where either is above 1.
    The lifter models none of the last three: they are reported so that a caller can warn.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    source: str = "p"
    distortion_model: str = ""
    distortion: tuple[float, ...] = ()
    roi: tuple[int, int, int, int] | None = None
    binning: tuple[int, int] | None = None

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64)


def _floats(msg: Any, name: str, n: int | None) -> np.ndarray:
    try:
        v = np.asarray(getattr(msg, name), dtype=np.float64).reshape(-1)
    except (AttributeError, TypeError, ValueError):
        raise MessageError(f"{WHAT}: {name} is missing or not numeric") from None
    if n is not None and v.size != n:
        raise MessageError(f"{WHAT}: {name} has {v.size} values, expected {n}")
    return v


def _from_p(p: np.ndarray) -> tuple[float, float, float, float]:
    return p[0], p[5], p[2], p[6]


def _from_k(k: np.ndarray) -> tuple[float, float, float, float]:
    return k[0], k[4], k[2], k[5]


def _distortion(msg: Any) -> tuple[str, tuple[float, ...]]:
    model = str(getattr(msg, "distortion_model", "") or "")
    try:
        d = _floats(msg, "d", None)
    except MessageError:
        return model, ()
    return model, (tuple(float(x) for x in d) if np.any(d != 0) else ())  # NaN counts as non-zero


def _roi(msg: Any, width: int, height: int) -> tuple[int, int, int, int] | None:
    r = getattr(msg, "roi", None)
    if r is None:
        return None
    try:
        x, y = int(r.x_offset), int(r.y_offset)
        w, h = int(r.width), int(r.height)
    except (AttributeError, TypeError, ValueError):
        return None
    if (w, h) in ((0, 0), (width, height)) and (x, y) == (0, 0):  # all zero or the full image: no ROI
        return None
    return x, y, w, h


def _binning(msg: Any) -> tuple[int, int] | None:
    try:
        bx, by = int(getattr(msg, "binning_x", 0) or 0), int(getattr(msg, "binning_y", 0) or 0)
    except (TypeError, ValueError):
        return None
    return (bx, by) if max(bx, by) > 1 else None


def camera_info_to_intrinsics(msg: Any, source: str = "p") -> Intrinsics:
    """fx, fy, cx, cy from `p` (rectified images, the ROS convention), or from `k` where `p` is all
    zero or `source` is "k" (and from `p` again where `k` is all zero) -- CONTRACT §1.
    width / height must be > 0, the focal lengths positive and finite.
    """
    if source not in INTRINSICS_SOURCES:
        raise ValueError(f"intrinsics source '{source}' must be one of: {', '.join(INTRINSICS_SOURCES)}")
    width = as_int(getattr(msg, "width", None), "width", WHAT)
    height = as_int(getattr(msg, "height", None), "height", WHAT)
    if width == 0 or height == 0:
        raise MessageError(f"{WHAT}: image size {width}x{height} is empty")
    k = _floats(msg, "k", 9)
    p = _floats(msg, "p", 12)
    k_zero, p_zero = bool(np.all(k == 0)), bool(np.all(p == 0))
    if k_zero and p_zero:
        raise MessageError(f"{WHAT}: k and p are all zero (uncalibrated camera)")
    use = "k" if (source == "k" and not k_zero) or p_zero else "p"
    fx, fy, cx, cy = _from_k(k) if use == "k" else _from_p(p)
    vals = np.array([fx, fy, cx, cy])
    if not np.all(np.isfinite(vals)):
        raise MessageError(f"{WHAT}: {use} has non-finite intrinsics")
    if fx <= 0 or fy <= 0:
        raise MessageError(f"{WHAT}: focal lengths fx={fx:g}, fy={fy:g} in {use} must be positive")
    model, dist = _distortion(msg)
    return Intrinsics(float(fx), float(fy), float(cx), float(cy), width, height, source=use,
                      distortion_model=model, distortion=dist, roi=_roi(msg, width, height), binning=_binning(msg))


def make_camera_info(factory: Any, header: Any, K: np.ndarray, width: int, height: int) -> Any:
    """An undistorted (plumb_bob, d = 0) CameraInfo with k = K, r = I, p = [K | 0]."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise MessageError(f"{WHAT}: K must be a finite (3, 3) matrix, got shape {K.shape}")
    p = np.zeros((3, 4), dtype=np.float64)
    p[:, :3] = K
    return factory.camera_info(header=header, height=int(height), width=int(width), distortion_model="plumb_bob",
                               d=np.zeros(5), k=K.reshape(9), r=np.eye(3).reshape(9), p=p.reshape(12))
