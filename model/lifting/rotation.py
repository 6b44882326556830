"""The turning-camera background from the camera's intrinsics: one rotation per frame.

Under a camera that only turns, a static point's image moves by H = K R K^-1 and its depth
ratio is z_t / z_0 = (R K^-1 [u_0, 1])_3: geometry, no network. Without the intrinsics the
window's motion has to be read off as a general homography (8 parameters per frame,
`predictor.homography_background`), whose projective part - the very part that gives the depth
ratio - the tracker's jitter makes uncertain. With K (the node has it from camera_info) a
rotation is 3 parameters, fitted in closed form (`kabsch`) to the supports' bearing vectors.

What a rotation leaves out is the camera's translation t. Its depth change t_z / z is the error
left in the ratios, so a window is a turning camera's only when the translation the supports
show is small against the scene's depth: the parallax left after the rotation, read as that of
a plane facing the camera at the scene's depth (`plane_translation`: t / d, three parameters
fitted to every support), within `predictor.BACKGROUND_HOMOGRAPHY_TOL` (1 %, the same bound the
homography's eigenvalue test puts on |t| / d) in every frame, and when K's focal length explains
the turn as well as any other (`intrinsics_fit`: an assumed field of view may be far off, and the
ratios would be scaled by its error squared). Where any test fails, the caller falls back to the
homographies.

Shapes: M supporting tracks, W window length; positions in pixels.
"""
from __future__ import annotations

import numpy as np

#: RANSAC hypotheses per frame (two supports each): a BACKGROUND_FRACTION (0.4) inlier set is found
#: with 99.6 % confidence (1 - (1 - 0.4^2)^32)
ROTATION_RANSAC_ITERS = 32
#: refits on the inliers after RANSAC
ROTATION_REFITS = 2
#: `intrinsics_fit`: the focal lengths, as multiples of K's, tried against K's, and the RMS residual
#: (as a fraction of K's) below which another one says K is not the camera's
FOCAL_SCALES, FOCAL_FIT = (0.5, 0.63, 0.8, 1.25, 1.6, 2.0), 0.8


def check_intrinsics(k) -> np.ndarray:
    """K as a float64 (3, 3) array; ValueError unless it is a finite numeric (3, 3) matrix with
    non-zero fx, fy (a frame's camera_info, a caller's intrinsics)."""
    a = np.asarray(k)
    kk = a.astype(np.float64) if a.dtype.kind in "fiu" else None
    if kk is None or kk.shape != (3, 3) or not np.isfinite(kk).all() or kk[0, 0] == 0 or kk[1, 1] == 0:
        raise ValueError("K must be a finite (3, 3) intrinsics matrix with non-zero fx, fy")
    return kk


def bearings(uv: np.ndarray, k_inv: np.ndarray) -> np.ndarray:
    """Unit bearing vectors (..., 3) of pixel positions uv (..., 2) through K^-1."""
    x = np.concatenate([uv, np.ones(uv.shape[:-1] + (1,))], axis=-1) @ k_inv.T
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def project(b: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Pixel positions (..., 2) of directions b (..., 3) in front of the camera."""
    x = b @ k.T
    return x[..., :2] / x[..., 2:3]


def _chebyshev(x: np.ndarray, p1: np.ndarray) -> np.ndarray:
    """(..., K) px: max(|du|, |dv|) between the projections of x (..., K, 3) (already through K) and p1 (K, 2)."""
    return np.maximum(np.abs(x[..., 0] / x[..., 2] - p1[:, 0]), np.abs(x[..., 1] / x[..., 2] - p1[:, 1]))


def kabsch(b0: np.ndarray, b1: np.ndarray) -> np.ndarray:
    """The rotations R (..., 3, 3) that best take directions b0 (..., n, 3) to b1 (..., n, 3)
    (least squares, Kabsch): R b0 ~ b1."""
    u, _s, vt = np.linalg.svd(np.swapaxes(b1, -1, -2) @ b0)
    d = np.sign(np.linalg.det(u @ vt))
    u = u.copy()
    u[..., :, 2] *= d[..., None]
    return u @ vt


def fit_rotation(p0: np.ndarray, p1: np.ndarray, k: np.ndarray, limit: float,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The camera rotation R (3, 3) that takes points p0 (K, 2) to p1 (K, 2) px, robustly (RANSAC
    on pairs, then least squares on the points it maps within `limit` px, Chebyshev), and those
    inliers (K,) bool."""
    k_inv = np.linalg.inv(k)
    b0, b1 = bearings(p0, k_inv), bearings(p1, k_inv)
    n = p0.shape[0]
    pairs = rng.integers(0, n, size=(ROTATION_RANSAC_ITERS, 2))
    rs = kabsch(b0[pairs], b1[pairs])                                              # (I, 3, 3)
    err = _chebyshev(b0 @ np.swapaxes(k @ rs, -1, -2), p1)                          # (I, K) px
    best = int(np.argmax((err <= limit).sum(axis=1)))
    r, inl = rs[best], err[best] <= limit
    for _ in range(ROTATION_REFITS):
        if inl.sum() < 2:
            break
        r = kabsch(b0[inl], b1[inl])
        inl = _chebyshev(b0 @ (k @ r).T, p1) <= limit
    return r, inl


def plane_translation(mapped: np.ndarray, p1: np.ndarray, k: np.ndarray) -> np.ndarray:
    """t / d (3,): the camera translation relative to the scene's depth d that the parallax left
    after the rotation says, read as that of a plane facing the camera: p1 - mapped ~ A(mapped)
    t / d with A(u) = [[fx, 0, cx - u], [0, fy, cy - v]] (first order). mapped, p1 (K, 2) px: the
    supports where the rotation takes them and where they are."""
    c = k[:2, 2]
    a = np.zeros((mapped.shape[0], 2, 3))
    a[:, 0, 0], a[:, 1, 1] = k[0, 0], k[1, 1]
    a[:, :, 2] = c - mapped
    return np.linalg.lstsq(a.reshape(-1, 3), (p1 - mapped).reshape(-1), rcond=None)[0]


def intrinsics_fit(p0: np.ndarray, p1: np.ndarray, k: np.ndarray) -> bool:
    """Whether K's focal length explains a turn from p0 (K, 2) to p1 (K, 2) px (the supports a
    rotation maps) as well as any of `FOCAL_SCALES` times it: no other fits them with an RMS
    residual under `FOCAL_FIT` of K's. An assumed field of view (a video's) can be far off, and a
    rotation fitted through the wrong focal length f' scales the depth ratios' change by about
    (f / f')^2; the homographies need no K."""
    def rms(scale: float) -> float:
        ks = k.copy()
        ks[0, 0] *= scale
        ks[1, 1] *= scale
        k_inv = np.linalg.inv(ks)
        b0 = bearings(p0, k_inv)
        return float(np.sqrt(np.mean(np.square(project(b0 @ kabsch(b0, bearings(p1, k_inv)).T, ks) - p1))))

    own = rms(1.0)
    return all(rms(s) >= FOCAL_FIT * own for s in FOCAL_SCALES)


def rotation_background(s_uv: np.ndarray, s_vis: np.ndarray, k: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """`predictor.homography_background` with the intrinsics k (3, 3): under a turning camera
    (the module docstring), (indices (K,) of the supports the window's rotations map, at most
    `BACKGROUND_MAX` evenly spaced; their log depth ratios (K, W) to frame 0; the homographies
    K R_t K^-1 (W, 3, 3) from frame 0), else None. s_uv (M, W, 2) px, s_vis (M, W). The last
    frame is tried first: most windows of a travelling camera fail there. Deterministic."""
    from seurat_ros.model.lifting.predictor import (BACKGROUND_HOMOGRAPHY_TOL, evenly_spaced, map_through,
                                                    turning_supports)

    k = np.asarray(k, np.float64)
    sup = turning_supports(s_uv, s_vis)
    if sup is None:
        return None
    seen, need, uv, limit = sup                                                # uv (K0, W, 2)
    w = uv.shape[1]
    k_inv = np.linalg.inv(k)
    rng = np.random.default_rng(0)
    inl = np.ones(seen.size, bool)
    for t in (w - 1, *range(1, w - 1)):
        r, ok = fit_rotation(uv[:, 0], uv[:, t], k, limit, rng)
        inl &= ok
        if inl.sum() < need:
            return None
        if t == w - 1 and np.abs(plane_translation(project(bearings(uv[ok, 0], k_inv) @ r.T, k), uv[ok, t], k)
                                 ).max() > BACKGROUND_HOMOGRAPHY_TOL:
            return None                                                     # a travelling camera
    # every frame fitted again to the same supports, those mapped in every frame (as the homographies)
    b0 = bearings(uv[inl, 0], k_inv)
    hs = np.zeros((w, 3, 3))
    hs[0] = np.eye(3)
    for t in range(1, w):
        hs[t] = k @ kabsch(b0, bearings(uv[inl, t], k_inv)) @ k_inv
    mapped, _ = map_through(hs, uv[:, 0])
    inl = np.flatnonzero(np.abs(mapped - uv).max(axis=(1, 2)) <= limit)       # Chebyshev, px
    if inl.size < need:
        return None
    for t in range(1, w):
        if np.abs(plane_translation(mapped[inl, t], uv[inl, t], k)).max() > BACKGROUND_HOMOGRAPHY_TOL:
            return None
    if not intrinsics_fit(uv[inl, 0], uv[inl, -1], k):
        return None                                                         # K is not this camera's
    keep = evenly_spaced(inl)
    return seen[keep], map_through(hs, uv[keep, 0])[1].astype(np.float32), hs
