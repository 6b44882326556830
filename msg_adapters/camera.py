"""sensor_msgs/CameraInfo <-> pinhole intrinsics."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from msg_adapters._buffer import as_int
from msg_adapters.errors import MessageError

WHAT = "CameraInfo"


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels (OpenCV convention) of a width x height image."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64)


def _floats(msg: Any, name: str, n: int) -> np.ndarray:
    try:
        v = np.asarray(getattr(msg, name), dtype=np.float64).reshape(-1)
    except (AttributeError, TypeError, ValueError):
        raise MessageError(f"{WHAT}: {name} is missing or not numeric") from None
    if v.size != n:
        raise MessageError(f"{WHAT}: {name} has {v.size} values, expected {n}")
    return v


def camera_info_to_intrinsics(msg: Any) -> Intrinsics:
    """fx, fy, cx, cy from `k`, or from `p` where `k` is all zero (CONTRACT §1); width / height must be > 0."""
    width = as_int(getattr(msg, "width", None), "width", WHAT)
    height = as_int(getattr(msg, "height", None), "height", WHAT)
    if width == 0 or height == 0:
        raise MessageError(f"{WHAT}: image size {width}x{height} is empty")
    k = _floats(msg, "k", 9)
    if np.all(k == 0):
        p = _floats(msg, "p", 12)
        if np.all(p == 0):
            raise MessageError(f"{WHAT}: k and p are all zero (uncalibrated camera)")
        fx, cx, fy, cy, src = p[0], p[2], p[5], p[6], "p"
    else:
        fx, cx, fy, cy, src = k[0], k[2], k[4], k[5], "k"
    vals = np.array([fx, fy, cx, cy])
    if not np.all(np.isfinite(vals)):
        raise MessageError(f"{WHAT}: {src} has non-finite intrinsics")
    if fx <= 0 or fy <= 0:
        raise MessageError(f"{WHAT}: focal lengths fx={fx:g}, fy={fy:g} in {src} must be positive")
    return Intrinsics(float(fx), float(fy), float(cx), float(cy), width, height)


def make_camera_info(factory: Any, header: Any, K: np.ndarray, width: int, height: int) -> Any:
    """An undistorted (plumb_bob, d = 0) CameraInfo with k = K, r = I, p = [K | 0]."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise MessageError(f"{WHAT}: K must be a finite (3, 3) matrix, got shape {K.shape}")
    p = np.zeros((3, 4), dtype=np.float64)
    p[:, :3] = K
    return factory.camera_info(header=header, height=int(height), width=int(width), distortion_model="plumb_bob",
                               d=np.zeros(5), k=K.reshape(9), r=np.eye(3).reshape(9), p=p.reshape(12))
