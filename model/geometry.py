"""Image geometry shared by the package: the inside-image test, pinhole (un)projection, bilinear
sampling of depth maps and the per-frame framing of tracks. numpy only (no torch, no ROS), so
`seurat_ros.msg_adapters` and the command line may import it.

Pixel convention (OpenCV, CONTRACT §1): pixel (i, j) has its centre at u = i, v = j; the image of
W x H pixels is the pixel area [-0.5, W - 0.5] x [-0.5, H - 0.5]. `inside_image` tests that area,
with the far edges (u = W - 0.5, v = H - 0.5) included by default (`far_edge=True`, what the
samplers and the trackers use: a point on the border samples the border pixel) or excluded
(`far_edge=False`: [-0.5, W - 0.5) x [-0.5, H - 0.5), each point in exactly one pixel - the rule
of the contract bag's /tracks and of the synthetic world's visibility).

Shapes: uv (..., 2) pixels (u right, v down), depth z metres along the optical axis, K (3, 3).
"""
from __future__ import annotations

from typing import Any

import numpy as np

#: `sample_depth` hole rules (see there)
HOLE_RULES = ("surface", "skip", "strict")
#: the "surface" rule's depth step: neighbours whose log depth differs from the nearest one's by
#: more are another surface (a 16 % step; one surface seen obliquely - a road 50 m ahead from a
#: car's camera - steps ~10 % from pixel to pixel)
SURFACE_LOG_STEP = 0.15


def inside_image(uv: np.ndarray, height: int, width: int, *, far_edge: bool = True) -> np.ndarray:
    """(...,) bool: uv (..., 2) is finite and inside the pixel area of a `width` x `height` image.

    The area is [-0.5, width - 0.5] x [-0.5, height - 0.5] (pixel centres at integers); with
    `far_edge=False` the right and bottom edges are left out: [-0.5, width - 0.5) x [-0.5, height - 0.5).
    """
    uv = np.asarray(uv)
    u, v = uv[..., 0], uv[..., 1]
    ok = np.isfinite(u) & np.isfinite(v)
    with np.errstate(invalid="ignore"):
        if far_edge:
            ok &= (u >= -0.5) & (u <= width - 0.5) & (v >= -0.5) & (v <= height - 0.5)
        else:
            ok &= (u >= -0.5) & (u < width - 0.5) & (v >= -0.5) & (v < height - 0.5)
    return ok


def unproject(uv: np.ndarray, depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(..., 3) float64 optical-frame points at pixels uv (..., 2) with depth z (...) (broadcast
    against uv[..., 0]); x = (u - cx) / fx * z, y = (v - cy) / fy * z. NaN propagates."""
    uv = np.asarray(uv, dtype=np.float64)
    z = np.asarray(depth, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    x = (uv[..., 0] - K[0, 2]) / K[0, 0] * z
    y = (uv[..., 1] - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], axis=-1)


def lift_points(uv: np.ndarray, depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """uv (N, 2) pixels, depth (N,) z metres, K (3, 3) -> (N, 3) float32 optical-frame points
    (`unproject` in float64, then rounded once)."""
    return unproject(uv, depth, K).astype(np.float32)


def project_points(xyz: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(..., 2) pixels of optical-frame points xyz (..., 3): (xyz @ K.T)[..., :2] / z. Points at
    z = 0 give inf / NaN (no warning); points behind the camera (z < 0) project mirrored - callers
    mask them by z."""
    with np.errstate(divide="ignore", invalid="ignore"):
        uvw = xyz @ np.asarray(K).T
        return uvw[..., :2] / xyz[..., 2:3]


def sample_depth(depth: np.ndarray, uv: np.ndarray, holes: str = "surface") -> tuple[np.ndarray, np.ndarray]:
    """Bilinear samples of a depth map (H, W) at uv (N, 2) pixels -> (values (N,) float64, valid (N,) bool).

    A position inside the pixel area [-0.5, W - 0.5] x [-0.5, H - 0.5] (far edges included) is
    clamped to the outermost pixel centres and interpolated between its 4 neighbouring pixels
    (the left / top one at most W - 2 / H - 2, so a point on the last centre weighs that pixel
    with weight 1 and its left / upper neighbour with 0). Outside, or non-finite uv: NaN, invalid.

    A hole is a depth pixel that is not finite or not > 0 (NaN, Inf, 0, negative). `holes` picks
    what a sample near a hole gives:

    - "skip": holes among the neighbours with a positive weight are
      left out and the weights of the others renormalised to sum 1; NaN (invalid) only when every
      neighbour with a positive weight is a hole. Zero-weight neighbours never matter.
    - "surface" (the lifter's depth samples): the sample is the point's own surface, that of the
      nearest neighbour (the largest weight; NaN, invalid, when it is a hole). Neighbours that
      are holes or lie on another surface (log depth more than `SURFACE_LOG_STEP` from the
      nearest one's) are left out and the weights of the others renormalised. A depth camera's
      pixels at a discontinuity ("flying pixels", a shadow next to the near side) would
      otherwise give a far point the near surface's depth, or a mix of both.
    - "strict" (the per-frame baselines and `seurat plot`'s per-frame lift): NaN (invalid) when
      any of the 4 neighbours is a hole, zero-weight neighbours included; otherwise the plain
      bilinear value (1-b)((1-a) d00 + a d01) + b((1-a) d10 + a d11).

    valid is exactly where the value is not NaN.
    """
    if holes not in HOLE_RULES:
        raise ValueError(f"holes must be one of {HOLE_RULES}, got {holes!r}")
    depth = np.asarray(depth)
    if depth.ndim != 2 or depth.shape[0] < 1 or depth.shape[1] < 1:
        raise ValueError(f"depth must be (H, W), got {depth.shape}")
    uv = np.asarray(uv, dtype=np.float64)
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise ValueError(f"uv must be (N, 2), got {uv.shape}")
    h, w = depth.shape
    inside = inside_image(uv, h, w)
    uc = np.clip(np.where(inside, uv[:, 0], 0.0), 0.0, w - 1.0)
    vc = np.clip(np.where(inside, uv[:, 1], 0.0), 0.0, h - 1.0)
    u0 = np.minimum(np.floor(uc).astype(np.int64), max(w - 2, 0))
    v0 = np.minimum(np.floor(vc).astype(np.int64), max(h - 2, 0))
    u1, v1 = np.minimum(u0 + 1, w - 1), np.minimum(v0 + 1, h - 1)
    a, b = uc - u0, vc - v0
    taps = ((v0, u0, (1 - a) * (1 - b)), (v0, u1, a * (1 - b)), (v1, u0, (1 - a) * b), (v1, u1, a * b))
    vals = np.stack([depth[vv, uu].astype(np.float64) for vv, uu, _ in taps], axis=1)   # (N, 4)
    wts = np.stack([wt for _, _, wt in taps], axis=1)                                    # (N, 4)
    ok = np.isfinite(vals) & (vals > 0)                                                  # (N, 4) not a hole
    valid = inside
    if holes == "strict":       # every tap, zero-weight ones included
        keep = ok
        valid = valid & ok.all(axis=1)
    elif holes == "surface":    # the nearest tap's surface
        logd = np.log(np.where(ok, vals, 1.0))
        rows = np.arange(uv.shape[0])
        near = np.argmax(wts, axis=1)
        keep = ok & (np.abs(logd - logd[rows, near][:, None]) <= SURFACE_LOG_STEP)
        valid = valid & ok[rows, near]
    else:                       # "skip": every tap that is not a hole
        keep = ok & (wts > 0)
    # the bilinear weights of the taps kept, renormalised (all four kept: the plain bilinear value)
    w_use = np.where(keep, wts, 0.0)
    den = w_use.sum(axis=1)
    num = (w_use * np.where(ok, vals, 0.0)).sum(axis=1)
    valid = valid & (den > 1e-12)
    return np.where(valid, num / np.where(valid, den, 1.0), np.nan), valid


def bilinear_sample(depth: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """The lifter's depth samples: `sample_depth(depth, uv, "surface")` values as (N,) float32 (NaN
    outside the image or where the nearest pixel is a hole)."""
    return sample_depth(depth, uv, "surface")[0].astype(np.float32)


def frame_tracks(tracks: Any, t: int, height: int, width: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ids (n,), uv (n, 2) float32, vis (n,) bool) of the tracks (a `seurat_ros.model.scene.Tracks`)
    alive at frame t with a finite position inside [-0.5, W-0.5) x [-0.5, H-0.5)
    (`inside_image(..., far_edge=False)`) - the rule of the contract bag's /tracks."""
    uv = tracks.uv[t]  # (N, 2)
    keep = np.asarray(tracks.alive[t], dtype=bool) & inside_image(uv, height, width, far_edge=False)
    return tracks.ids[keep], uv[keep].astype(np.float32), np.asarray(tracks.vis[t], dtype=bool)[keep]
