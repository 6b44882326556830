"""A small projective scene for model tests (independent of the synthetic world module).

Random 3D points in front of a camera that translates and yaws; true pinhole projection gives
tracks, depth and visibility (inside the image, and a random occluder interval per track).
"""
from __future__ import annotations

import numpy as np

from seurat_ros.model.scene import Scene, Tracks


def _project(xyz: np.ndarray, K: np.ndarray) -> np.ndarray:
    z = xyz[..., 2:3]
    return (xyz[..., :2] / z) * np.array([K[0, 0], K[1, 1]]) + np.array([K[0, 2], K[1, 2]])


def toy_scene(seed: int, num_frames: int = 16, num_queries: int = 64, num_support: int = 900,
              height: int = 96, width: int = 128) -> Scene:
    rng = np.random.default_rng(seed)
    f = 0.9 * width
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
    n = num_queries + num_support
    pts = np.stack([rng.uniform(-3, 3, n), rng.uniform(-2, 2, n), rng.uniform(3, 9, n)], -1)  # (n, 3)
    vel = rng.uniform(-0.12, 0.12, 3) + np.array([0, 0, -0.05])
    yaw = rng.uniform(-0.01, 0.01)
    xyz = np.empty((num_frames, n, 3))
    for t in range(num_frames):
        c, s = np.cos(yaw * t), np.sin(yaw * t)
        R = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
        xyz[t] = (pts + vel * t) @ R.T
    uv = _project(xyz, K).astype(np.float32)
    inside = (uv[..., 0] > -0.5) & (uv[..., 0] < width - 0.5) & (uv[..., 1] > -0.5) & (uv[..., 1] < height - 0.5)
    inside &= xyz[..., 2] > 0.2
    occ = np.zeros((num_frames, n), bool)
    a = rng.integers(0, num_frames, n)
    b = a + rng.integers(0, 4, n)
    tt = np.arange(num_frames)[:, None]
    occ |= (tt >= a) & (tt < b) & (rng.random(n) < 0.3)
    vis = inside & ~occ
    alive = inside.copy()
    uv_alive = np.where(alive[..., None], uv, np.nan).astype(np.float32)
    first = np.where(vis.any(0), vis.argmax(0), num_frames)
    # queries: start at random frames
    qs = rng.integers(0, num_frames // 2, num_queries)
    qi = slice(0, num_queries)
    si = slice(num_queries, n)
    qvis = vis[:, qi] & (tt >= qs[None])
    qfirst = np.where(qvis.any(0), qvis.argmax(0), num_frames - 1)

    def tr(sl, v):
        return Tracks(uv=uv_alive[:, sl].copy(), vis=v.copy(), alive=alive[:, sl].copy(),
                      ids=np.arange(n, dtype=np.uint32)[sl])

    noisy_uv = uv_alive + rng.normal(0, 0.3, uv_alive.shape).astype(np.float32)
    qn = Tracks(uv=noisy_uv[:, qi], vis=qvis.copy(), alive=alive[:, qi].copy(), ids=np.arange(num_queries, dtype=np.uint32))
    sn = Tracks(uv=noisy_uv[:, si], vis=vis[:, si].copy(), alive=alive[:, si].copy(), ids=np.arange(num_support, dtype=np.uint32))
    del first
    return Scene(seed=seed, family="toy", K=K, height=height, width=width,
                 query=qn, query_gt=tr(qi, qvis), query_first=qfirst,
                 query_depth=xyz[:, qi, 2].astype(np.float32), query_xyz=xyz[:, qi].astype(np.float32),
                 support=sn, support_gt=tr(si, vis[:, si]), support_depth=xyz[:, si, 2].astype(np.float32))
