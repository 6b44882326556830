"""Image geometry shared by the lifting core: bilinear sampling of a depth map, pinhole lifting.
"""
from __future__ import annotations

import numpy as np


def bilinear_sample(depth: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """NaN-aware bilinear samples of a depth map (H, W) at uv (N, 2) pixels -> (N,) float32.

    Pixel centres at integers (OpenCV); points within the image span [-0.5, W-0.5] are clamped
    to the border pixels, points outside (or non-finite) give NaN. Invalid depth pixels
    (NaN, Inf, <= 0) are left out and the weights of the valid neighbours renormalised; NaN
    when no neighbour with a positive weight is valid.
    """
    depth = np.asarray(depth)
    if depth.ndim != 2 or depth.shape[0] < 1 or depth.shape[1] < 1:
        raise ValueError(f"depth must be (H, W), got {depth.shape}")
    uv = np.asarray(uv, dtype=np.float64)
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise ValueError(f"uv must be (N, 2), got {uv.shape}")
    h, w = depth.shape
    u, v = uv[:, 0], uv[:, 1]
    with np.errstate(invalid="ignore"):
        inside = np.isfinite(u) & np.isfinite(v) & (u >= -0.5) & (u <= w - 0.5) & (v >= -0.5) & (v <= h - 0.5)
    uc = np.clip(np.where(inside, u, 0.0), 0.0, w - 1.0)
    vc = np.clip(np.where(inside, v, 0.0), 0.0, h - 1.0)
    u0 = np.floor(uc).astype(np.int64)
    v0 = np.floor(vc).astype(np.int64)
    u1, v1 = np.minimum(u0 + 1, w - 1), np.minimum(v0 + 1, h - 1)
    a, b = uc - u0, vc - v0
    num = np.zeros(uv.shape[0])
    den = np.zeros(uv.shape[0])
    for vv, uu, wt in ((v0, u0, (1 - a) * (1 - b)), (v0, u1, a * (1 - b)), (v1, u0, (1 - a) * b), (v1, u1, a * b)):
        d = depth[vv, uu].astype(np.float64)
        with np.errstate(invalid="ignore"):
            ok = np.isfinite(d) & (d > 0) & (wt > 0)
        num += np.where(ok, wt * np.where(ok, d, 0.0), 0.0)
        den += np.where(ok, wt, 0.0)
    good = inside & (den > 1e-12)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(good, num / np.where(good, den, 1.0), np.nan).astype(np.float32)


def lift_points(uv: np.ndarray, depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """uv (N, 2) pixels, depth (N,) z metres, K (3, 3) -> (N, 3) float32 optical-frame points."""
    uv = np.asarray(uv, dtype=np.float64)
    z = np.asarray(depth, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    x = (uv[:, 0] - K[0, 2]) / K[0, 0] * z
    y = (uv[:, 1] - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], axis=-1).astype(np.float32)
