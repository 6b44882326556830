"""Rendering of the synthetic world: RGB images, true depth maps and a per-frame "monocular"
depth estimate that errs the way single-image estimators do.

Images use a solid procedural texture (a bank of 3D sinusoids from 0.25 to 64 cycles/m) fixed to
each surface in its own rest coordinates, so it moves (and stretches, for the deforming
ellipsoids) with the surface. Octaves finer than the pixel footprint are faded out, which keeps
the texture free of aliasing at every distance, so pyramidal Lucas-Kanade can track it.
"""
from __future__ import annotations

import numpy as np

from seurat_ros.model.synth_geometry import (KIND_BOX, KIND_ELLIPSOID, ROOM, World, first_hit, pixel_rays,
                                  room_exit)

_OCTAVES = 2.0 ** np.arange(-2, 7)     # cycles per metre
_PER_OCTAVE = 2
LIGHT = np.array([0.35, -0.8, -0.45]) / np.linalg.norm([0.35, -0.8, -0.45])   # towards the light (world, y down)


def _texture_bank(rng: np.random.Generator, n_surfaces: int) -> dict:
    """Random texture parameters: a shared sinusoid bank plus per-surface colour / phase / scale."""
    K = _OCTAVES.size * _PER_OCTAVE
    dirs = rng.normal(size=(K, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    freq = np.repeat(_OCTAVES, _PER_OCTAVE) * rng.uniform(0.8, 1.25, size=K)
    hsv_h = rng.uniform(0, 1, n_surfaces)
    base = 0.35 + 0.55 * np.stack([0.5 + 0.5 * np.cos(2 * np.pi * (hsv_h + k / 3.0)) for k in range(3)], -1)
    base *= rng.uniform(0.6, 1.0, size=(n_surfaces, 1))
    return {
        "dirs": dirs, "freq": freq,                                   # (K, 3), (K,)
        "amp": rng.uniform(0.6, 1.0, size=K),
        "phase": rng.uniform(0, 2 * np.pi, size=(n_surfaces, K)),     # per surface
        "scale": rng.uniform(0.7, 1.4, size=n_surfaces),              # per-surface texture scale
        "base": base,                                                 # (S, 3) albedo
        "tint": rng.uniform(-0.25, 0.25, size=(n_surfaces, 3)),       # second-pattern colour shift
        "contrast": rng.uniform(0.55, 0.9, size=n_surfaces),
    }


def _hit_normals(world: World, t: int, obj: np.ndarray, q: np.ndarray, room_axis: np.ndarray,
                 D: np.ndarray) -> np.ndarray:
    """Unit world normals of R hit points (obj, q as from first_hit): (R, 3)."""
    n = np.zeros_like(q)
    room = obj == ROOM
    r_idx = np.nonzero(room)[0]
    n[r_idx, room_axis[room]] = -np.sign(D[r_idx, room_axis[room]])   # the room is seen from inside
    o_idx = np.nonzero(~room)[0]
    if o_idx.size:
        oo = obj[o_idx]
        qs = q[o_idx]
        kind = world.obj_kind[oo]
        size = world.obj_size[t, oo]
        n_loc = qs / size                                             # ellipsoid gradient
        box = kind == KIND_BOX
        if box.any():
            ax = np.argmax(np.abs(qs[box]), axis=1)
            nb = np.zeros((int(box.sum()), 3))
            nb[np.arange(ax.size), ax] = np.sign(qs[box][np.arange(ax.size), ax])
            n_loc[box] = nb
        cyl = (kind != KIND_BOX) & (kind != KIND_ELLIPSOID)
        if cyl.any():
            qc = qs[cyl]
            cap = np.abs(qc[:, 1]) > 1.0 - 1e-6
            nc = np.where(cap[:, None], np.stack([0 * qc[:, 0], np.sign(qc[:, 1]), 0 * qc[:, 0]], -1),
                          qc * np.array([1.0, 0.0, 1.0]))
            n_loc[cyl] = nc / size[cyl]
        n[o_idx] = np.einsum("rij,rj->ri", world.obj_R[t, oo], n_loc)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def _shade(tex: dict, surf: np.ndarray, x: np.ndarray, footprint: np.ndarray, lambert: np.ndarray) -> np.ndarray:
    """Colour of R surface samples: surf (R,) surface id, x (R, 3) texture coordinates (metres),
    footprint (R,) metres per pixel, lambert (R,) in [0, 1]. Returns (R, 3) in [0, 1]."""
    scale = tex["scale"][surf]                                        # (R,)
    arg = (x * scale[:, None]) @ (tex["dirs"] * tex["freq"][:, None]).T  # (R, K) cycles
    cyc_per_px = (footprint * scale)[:, None] * tex["freq"][None]
    w = np.clip(2.0 - 4.0 * cyc_per_px, 0.0, 1.0) * tex["amp"][None]  # fade above 1/4 cycle per pixel
    waves = np.sin(2 * np.pi * arg + tex["phase"][surf])              # (R, K)
    # sums of sinusoids normalised to unit variance (each sinusoid has variance 1/2)
    lum = (waves * w).sum(1) / np.sqrt(0.5 * (w * w).sum(1) + 1e-3)
    half = w.shape[1] // 2
    chroma = (waves[:, :half] * w[:, :half]).sum(1) / np.sqrt(0.5 * (w[:, :half] ** 2).sum(1) + 1e-3)
    lum = 0.5 + 0.5 * np.tanh(0.8 * lum)                              # (R,) in (0, 1)
    c = tex["contrast"][surf][:, None]
    rgb = tex["base"][surf] * ((1 - c) + c * lum[:, None]) + 0.5 * tex["tint"][surf] * np.tanh(chroma)[:, None]
    return np.clip(rgb * (0.72 + 0.28 * lambert)[:, None], 0.0, 1.0)


def render_frame(world: World, t: int, tex: dict) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast every pixel of frame t. Returns image (H, W, 3) uint8 RGB and depth (H, W) float32."""
    H, W = world.height, world.width
    O = world.num_objects
    v, u = np.mgrid[0:H, 0:W]
    uv = np.stack([u.ravel(), v.ravel()], -1).astype(np.float64)     # (R, 2) pixel centres
    t_idx = np.full(uv.shape[0], t, dtype=np.int64)
    D = pixel_rays(world, uv, t_idx)                                  # (R, 3), unit camera z
    s, obj, q = first_hit(world, t_idx, D)
    _, axis = room_exit(world, world.cam_c[t][None], D)
    room = obj == ROOM
    side = (D[np.arange(D.shape[0]), axis] > 0).astype(np.int64)
    surf = np.where(room, O + 2 * axis + side, obj)                   # (R,) surface id
    x = q.copy()                                                      # texture coordinates, metres
    if O:
        oi = np.nonzero(~room)[0]
        x[oi] = q[oi] * world.obj_size[0, obj[oi]]                    # rest shape (stretches with deformation)
    n = _hit_normals(world, t, obj, q, axis, D)
    dn = D / np.linalg.norm(D, axis=1, keepdims=True)
    cos = np.abs(np.einsum("rk,rk->r", n, dn))
    f = 0.5 * (world.K[0, 0] + world.K[1, 1])
    ray_len = s * np.linalg.norm(D, axis=1)                           # distance to the hit
    footprint = ray_len / f / np.maximum(cos, 0.15)
    lambert = np.clip(n @ LIGHT, 0.0, 1.0)
    rgb = _shade(tex, surf, x, footprint, lambert)
    img = (rgb.reshape(H, W, 3) * 255.0 + 0.5).astype(np.uint8)
    return img, s.reshape(H, W).astype(np.float32)


def mono_depth(depth: np.ndarray, rng: np.random.Generator, strength: float) -> np.ndarray:
    """Per-frame "monocular" depth from true depth maps (T, H, W).

    Errors like a single-image estimator: a per-scene scale error, per-frame scale flicker and
    depth-range compression, a smooth spatially varying error that drifts over time, edges
    smeared across depth discontinuities, and a little pixel noise. strength 0 = exact.
    """
    import cv2

    T, H, W = depth.shape
    if strength <= 0.0:
        return depth.astype(np.float32).copy()
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    xx /= max(W, H)
    yy /= max(W, H)
    scene_bias = rng.normal(0.0, 0.15)
    flicker = rng.normal(0.0, 0.06, size=T)
    gamma = 1.0 + rng.normal(0.0, 0.06, size=T)
    waves = [(rng.normal(0, 1.5, 2), rng.uniform(0, 2 * np.pi), rng.uniform(-0.15, 0.15), rng.normal(0, 0.05))
             for _ in range(4)]
    sigma = 1.5 * strength
    out = np.empty_like(depth, dtype=np.float32)
    for t in range(T):
        logd = np.log(np.maximum(depth[t].astype(np.float64), 1e-3))
        blurred = cv2.GaussianBlur(logd, (0, 0), sigmaX=sigma, borderType=cv2.BORDER_REPLICATE)
        mean = float(np.median(blurred))
        field = sum(a * np.sin(2 * np.pi * (k[0] * xx + k[1] * yy) + ph + om * t) for k, ph, om, a in waves)
        noise = rng.normal(0.0, 0.01, size=(H, W))
        logm = mean + (1.0 + (gamma[t] - 1.0) * strength) * (blurred - mean) \
            + strength * (scene_bias + flicker[t] + field + noise)
        out[t] = np.exp(logm).astype(np.float32)
    return out


def render_scene(world: World, tex_rng: np.random.Generator, mono_rng: np.random.Generator,
                 mono_strength: float, progress: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Images (T, H, W, 3) uint8, true depth (T, H, W) float32 and mono depth (T, H, W) float32."""
    images, depth = render_images(world, tex_rng, progress)
    return images, depth, mono_depth(depth, mono_rng, mono_strength)


def render_images(world: World, tex_rng: np.random.Generator, progress: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Images (T, H, W, 3) uint8 and true depth (T, H, W) float32 (no mono depth)."""
    T, H, W = world.num_frames, world.height, world.width
    tex = _texture_bank(tex_rng, world.num_objects + 6)
    images = np.empty((T, H, W, 3), dtype=np.uint8)
    depth = np.empty((T, H, W), dtype=np.float32)
    frames = range(T)
    if progress:
        from tqdm import tqdm
        frames = tqdm(frames, desc="render", unit="frame", leave=False)
    for t in frames:
        images[t], depth[t] = render_frame(world, t, tex)
    return images, depth
