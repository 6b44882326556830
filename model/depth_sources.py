"""Depth sources as users have them, simulated from true depth maps (for bags and the bench).

Two kinds (`DEPTH_KINDS`):
- "mono": a monocular depth network - the synthetic world's `Scene.mono_depth` (per-scene scale
  error, per-frame scale flicker and range compression, a smooth spatial error drifting over
  time, smeared edges; `seurat_ros.model.synth_render.mono_depth`);
- "camera": a depth camera (`depth_camera`): no flicker, small per-pixel noise growing with the
  square of the depth (stereo / structured light), millimetre quantisation, holes (0 in 16UC1,
  NaN in 32FC1) at depth discontinuities (shadowed edges), beyond the maximum range, and in
  small random speckles.

`scene_with_depth(scene, kind)` returns the scene with its `mono_depth` (the field every
baseline and the model read as "the depth source") replaced by that kind's maps.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

DEPTH_KINDS = ("mono", "camera")
#: seed offset of the depth camera's noise (independent of the scene's other random streams)
_CAMERA_SEED = 0x0DE97C


@dataclass(frozen=True)
class DepthCameraModel:
    """Noise of a depth camera: sigma_z = a z + b z^2 metres, holes, quantisation."""

    noise_a: float = 0.001          # relative (0.1 %)
    noise_b: float = 0.001          # 1/m  (5 m: 3 cm, 0.6 %; 10 m: 11 cm, 1.1 %; 20 m: 42 cm)
    max_range: float = 20.0         # m; farther pixels are holes
    edge_log_step: float = 0.15     # a log-depth jump to a neighbour above this makes a hole (shadow)
    speckle: float = 0.01           # fraction of pixels in random holes (3x3 speckles)
    quantum: float = 0.001          # m (16UC1 millimetres)


def depth_camera(depth: np.ndarray, rng: np.random.Generator, model: DepthCameraModel | None = None) -> np.ndarray:
    """Depth-camera maps (T, H, W) float32 metres from true depth (T, H, W); NaN = hole."""
    m = model if model is not None else DepthCameraModel()
    d = np.asarray(depth, dtype=np.float64)
    if d.ndim != 3:
        raise ValueError(f"depth must be (T, H, W), got {d.shape}")
    t, h, w = d.shape
    out = d + rng.normal(0.0, 1.0, d.shape) * (m.noise_a * d + m.noise_b * d * d)
    if m.quantum > 0:
        out = np.round(out / m.quantum) * m.quantum
    with np.errstate(invalid="ignore", divide="ignore"):
        ld = np.log(np.maximum(d, 1e-6))
    hole = ~np.isfinite(d) | (d <= 0) | (d > m.max_range) | (out <= 0)
    if m.edge_log_step > 0:
        # the far side of a discontinuity is shadowed (no return) - right and below neighbours
        jump_x = np.zeros_like(hole)
        jump_x[:, :, 1:] = (ld[:, :, 1:] - ld[:, :, :-1]) > m.edge_log_step
        jump_y = np.zeros_like(hole)
        jump_y[:, 1:, :] = (ld[:, 1:, :] - ld[:, :-1, :]) > m.edge_log_step
        jx2 = np.zeros_like(hole)
        jx2[:, :, :-1] = (ld[:, :, :-1] - ld[:, :, 1:]) > m.edge_log_step
        hole |= jump_x | jump_y | jx2
    if m.speckle > 0:
        seeds = rng.random((t, h, w)) < m.speckle / 9.0
        sp = seeds.copy()
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                sp |= np.roll(np.roll(seeds, dy, axis=1), dx, axis=2)
        hole |= sp
    return np.where(hole, np.nan, out).astype(np.float32)


def to_16uc1(depth_m: np.ndarray) -> np.ndarray:
    """Metres (NaN / Inf / <= 0 invalid) -> uint16 millimetres, 0 = invalid (REP-118); depths
    beyond 65.535 m are invalid."""
    d = np.asarray(depth_m, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(d) & (d > 0) & (d * 1000.0 < 65535.5)
    mm = np.where(ok, np.round(np.where(ok, d, 0.0) * 1000.0), 0.0)
    return mm.astype(np.uint16)


def scene_depth_source(scene, kind: str = "mono", seed: int | None = None,
                       model: DepthCameraModel | None = None) -> np.ndarray:
    """(T, H, W) float32 metres of the scene's depth source of `kind` (NaN = hole)."""
    if kind not in DEPTH_KINDS:
        raise ValueError(f"depth kind {kind!r} is not one of {', '.join(DEPTH_KINDS)}")
    if kind == "mono":
        if scene.mono_depth is None:
            raise ValueError("the scene has no monocular depth (render it)")
        return np.asarray(scene.mono_depth, dtype=np.float32)
    if scene.depth is None:
        raise ValueError("the scene has no true depth maps (render it) to simulate a depth camera")
    s = int(scene.seed if seed is None else seed)
    rng = np.random.default_rng([s & 0xFFFFFFFF, (s >> 32) & 0xFFFFFFFF, _CAMERA_SEED])
    return depth_camera(scene.depth, rng, model)


def scene_with_depth(scene, kind: str = "mono"):
    """The scene with `mono_depth` (the depth source the methods read) of `kind`; the scene
    itself for "mono". `meta["depth_kind"]` names the kind."""
    if kind == "mono":
        return scene
    out = replace(scene, mono_depth=scene_depth_source(scene, kind), meta=dict(scene.meta))
    out.meta["depth_kind"] = kind
    return out
