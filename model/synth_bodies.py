"""Articulated bodies and street furniture of the synthetic world.

Everything here returns solids in the world's own format, one tuple per rigid part:
`(kind, R (T, 3, 3) object-to-world, centre p (T, 3), size (T, 3), bounding radius, rigid)`, so
a body is a set of rigid limbs whose poses come from forward kinematics (joint angles over time),
and `seurat_ros.model.synth_geometry` ray-casts them like any other solid.

World frame: x right, y down (the floor is at y = floor), z forward, metres. Time `tt` (T,) is in
units of 30 Hz frames (a scene at another frame rate samples it more or less densely), so speeds
below are metres (radians) per 1/30 s.

- `humanoid(...)`: torso, head, two-segment arms and legs; walks (gait), turns, waves, or idles.
- `quadruped(...)`: an animal: body, neck + head, four two-segment legs with a trotting gait.
- `vehicle(...)`, `pole(...)`, `facade(...)`: the parts of a street.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from seurat_ros.model.synth_geometry import KIND_BOX, KIND_CYLINDER, KIND_ELLIPSOID, rotvec_to_matrix

Solid = tuple  # (kind, R (T,3,3), p (T,3), size (T,3), bound, rigid)


def _rx(a: np.ndarray) -> np.ndarray:
    """(T,) angles -> (T, 3, 3) rotations about the local x axis (a limb hanging along +y swings to +z)."""
    return rotvec_to_matrix(np.stack([a, 0 * a, 0 * a], -1))


def _rz(a: np.ndarray) -> np.ndarray:
    """(T,) angles -> (T, 3, 3) rotations about the local z axis (sideways: abduction)."""
    return rotvec_to_matrix(np.stack([0 * a, 0 * a, a], -1))


def _bound(kind: int, size: np.ndarray) -> float:
    if kind == KIND_ELLIPSOID:
        return float(np.max(size))
    if kind == KIND_BOX:
        return float(np.linalg.norm(size))
    return float(np.hypot(size[0], size[1]))


def _solid(kind: int, R: np.ndarray, p: np.ndarray, size: np.ndarray) -> Solid:
    T = R.shape[0]
    size = np.asarray(size, dtype=np.float64)
    return (kind, R, p, np.repeat(size[None], T, 0), _bound(kind, size), True)


@dataclass
class Limb:
    """A two-segment limb (upper, lower) hanging along +y from a joint on the body."""

    joint: np.ndarray        # (3,) joint position in the body frame
    lengths: tuple[float, float]
    radii: tuple[float, float]
    swing: np.ndarray        # (T,) upper segment angle about x (forward swing)
    bend: np.ndarray         # (T,) lower segment angle about x, relative to the upper one
    spread: np.ndarray       # (T,) upper segment angle about z (sideways)


def _limb_solids(limb: Limb, R_body: np.ndarray, p_body: np.ndarray) -> list[Solid]:
    R1 = R_body @ _rz(limb.spread) @ _rx(limb.swing)                       # (T, 3, 3)
    j1 = p_body + R_body @ limb.joint                                      # (T, 3)
    L1, L2 = limb.lengths
    down = np.array([0.0, 1.0, 0.0])
    c1 = j1 + (R1 @ down) * (0.5 * L1)
    j2 = j1 + (R1 @ down) * L1
    R2 = R1 @ _rx(limb.bend)
    c2 = j2 + (R2 @ down) * (0.5 * L2)
    r1, r2 = limb.radii
    return [_solid(KIND_CYLINDER, R1, c1, (r1, 0.5 * L1, r1)), _solid(KIND_CYLINDER, R2, c2, (r2, 0.5 * L2, r2))]


def _root_path(rng: np.random.Generator, p0: np.ndarray, tt: np.ndarray, speed: float,
               turn_rate: float, yaw0: float) -> tuple[np.ndarray, np.ndarray]:
    """Body root on the floor: heading yaw(t) = yaw0 + turn_rate t, moving forward at `speed`."""
    yaw = yaw0 + turn_rate * tt
    dt = np.diff(tt, prepend=tt[0])
    step = speed * dt[:, None] * np.stack([np.sin(yaw), 0 * yaw, np.cos(yaw)], -1)
    p = p0[None] + np.cumsum(step, 0)
    R = rotvec_to_matrix(np.stack([0 * yaw, yaw, 0 * yaw], -1))
    return R, p


ACTIONS = ("walk", "turn", "wave", "idle")


def humanoid(rng: np.random.Generator, foot: np.ndarray, tt: np.ndarray, height: float,
             action: str, yaw0: float) -> tuple[list[Solid], dict]:
    """A person standing at `foot` (3,) on the floor, `height` metres tall, doing `action`."""
    h = float(height)
    T = tt.shape[0]
    speed = rng.uniform(0.02, 0.05) if action == "walk" else 0.0          # 0.6-1.5 m/s
    turn = rng.uniform(-0.03, 0.03) if action in ("walk", "turn") else 0.0
    if action == "turn":
        turn = rng.choice([-1, 1]) * rng.uniform(0.03, 0.08)
    pelvis = foot + np.array([0.0, -0.53 * h, 0.0])
    R, p = _root_path(rng, pelvis, tt, speed, turn, yaw0)
    freq = (0.6 + 8.0 * speed) / 30.0 * 2 * np.pi                           # gait, rad per frame unit
    ph = freq * tt + rng.uniform(0, 2 * np.pi)
    amp = 0.45 if action == "walk" else 0.05
    sway = 0.03 * np.sin(0.05 * tt + rng.uniform(0, 6.3))
    # torso bobs with the gait
    p = p + np.stack([0 * tt, -0.01 * h * np.abs(np.sin(ph)) * (action == "walk"), 0 * tt], -1)
    solids = [
        _solid(KIND_BOX, R, p + R @ np.array([0.0, -0.15 * h, 0.0]), (0.11 * h, 0.15 * h, 0.06 * h)),
        _solid(KIND_ELLIPSOID, R, p + R @ np.array([0.0, -0.385 * h, 0.01 * h]), (0.06 * h, 0.07 * h, 0.065 * h)),
    ]
    zero = np.zeros(T)
    for side in (-1.0, 1.0):
        leg_swing = amp * np.sin(ph + (0 if side > 0 else np.pi)) + sway
        knee = np.maximum(0.0, -0.9 * amp * np.sin(ph + (0 if side > 0 else np.pi) - 0.8)) * (-1.0)
        solids += _limb_solids(Limb(np.array([side * 0.06 * h, 0.0, 0.0]), (0.25 * h, 0.25 * h),
                                    (0.045 * h, 0.035 * h), leg_swing, knee, zero), R, p)
        arm_swing = -0.8 * amp * np.sin(ph + (0 if side > 0 else np.pi)) - sway
        elbow = np.full(T, 0.25) + 0.1 * np.sin(ph)
        spread = np.full(T, side * 0.08)
        if action == "wave" and side > 0:
            wf = rng.uniform(0.15, 0.4)
            spread = np.full(T, 2.3) + 0.15 * np.sin(wf * tt)                  # arm raised sideways
            arm_swing = 0.3 * np.sin(wf * tt + 1.0)
            elbow = 0.6 + 0.5 * np.sin(wf * tt)
        solids += _limb_solids(Limb(np.array([side * 0.14 * h, -0.28 * h, 0.0]), (0.17 * h, 0.16 * h),
                                    (0.03 * h, 0.025 * h), arm_swing, elbow, spread), R, p)
    return solids, {"kind": "person", "action": action, "height_m": h, "speed_m_per_frame": float(speed)}


def quadruped(rng: np.random.Generator, foot: np.ndarray, tt: np.ndarray, size: float, yaw0: float
              ) -> tuple[list[Solid], dict]:
    """An animal of shoulder height `size` metres at `foot`, trotting or standing."""
    s = float(size)
    T = tt.shape[0]
    moving = rng.random() < 0.7
    speed = rng.uniform(0.01, 0.06) * s / 0.6 if moving else 0.0
    turn = rng.uniform(-0.03, 0.03)
    body = foot + np.array([0.0, -0.9 * s, 0.0])
    R, p = _root_path(rng, body, tt, speed, turn, yaw0)
    ph = (0.8 + 10.0 * speed) / 30.0 * 2 * np.pi * tt + rng.uniform(0, 2 * np.pi)
    amp = 0.5 if moving else 0.04
    solids = [
        _solid(KIND_ELLIPSOID, R, p, (0.22 * s, 0.2 * s, 0.5 * s)),
        _solid(KIND_ELLIPSOID, R, p + R @ np.array([0.0, -0.3 * s, 0.55 * s]), (0.1 * s, 0.11 * s, 0.16 * s)),
    ]
    head_nod = 0.05 * np.sin(0.2 * tt + rng.uniform(0, 6.3))
    solids.append(_solid(KIND_ELLIPSOID, R @ _rx(head_nod), p + R @ np.array([0.0, -0.42 * s, 0.72 * s]),
                         (0.08 * s, 0.08 * s, 0.12 * s)))
    zero = np.zeros(T)
    for fx, fz, off in ((-1, 1, 0.0), (1, 1, np.pi), (-1, -1, np.pi), (1, -1, 0.0)):   # trot: diagonal pairs
        swing = amp * np.sin(ph + off)
        bend = -np.maximum(0.0, amp * np.sin(ph + off + 1.2)) if fz > 0 else np.maximum(0.0, amp * np.sin(ph + off + 1.2))
        solids += _limb_solids(Limb(np.array([fx * 0.14 * s, 0.1 * s, fz * 0.36 * s]), (0.42 * s, 0.42 * s),
                                    (0.05 * s, 0.035 * s), swing, bend, zero), R, p)
    return solids, {"kind": "animal", "size_m": s, "speed_m_per_frame": float(speed)}


def body_footprint(solids: list[Solid]) -> np.ndarray:
    """(T, 3) mean centre of a body's parts (for keep-clear and room checks)."""
    return np.mean([sd[2] for sd in solids], axis=0)


def body_radius(solids: list[Solid]) -> float:
    c = body_footprint(solids)
    return float(max(np.max(np.linalg.norm(sd[2] - c, axis=1)) + sd[4] for sd in solids))


# ----------------------------------------------------------------------------------- street
def vehicle(rng: np.random.Generator, x: float, z0: float, v: float, floor: float, tt: np.ndarray) -> Solid:
    """A car or truck (a box) driving along +z at `v` m per frame unit (negative: oncoming)."""
    if rng.random() < 0.8:
        half = np.array([rng.uniform(0.8, 1.0), rng.uniform(0.65, 0.85), rng.uniform(1.9, 2.5)])
    else:
        half = np.array([rng.uniform(1.1, 1.3), rng.uniform(1.3, 1.8), rng.uniform(3.5, 6.0)])
    T = tt.shape[0]
    p = np.stack([np.full(T, x), np.full(T, floor - half[1]), z0 + v * tt], -1)
    R = np.repeat(np.eye(3)[None], T, 0)
    return _solid(KIND_BOX, R, p, half)


def pole(x: float, z: float, floor: float, radius: float, half_h: float, T: int) -> Solid:
    p = np.repeat(np.array([[x, floor - half_h, z]]), T, 0)
    return _solid(KIND_CYLINDER, np.repeat(np.eye(3)[None], T, 0), p, (radius, half_h, radius))


def facade(x_wall: float, depth: float, z: float, length: float, height: float, floor: float, T: int) -> Solid:
    """A building block standing out of a side wall at x_wall by `depth` metres."""
    sign = np.sign(x_wall)
    half = np.array([0.5 * depth, 0.5 * height, 0.5 * length])
    p = np.repeat(np.array([[x_wall - sign * 0.5 * depth, floor - 0.5 * height, z]]), T, 0)
    return _solid(KIND_BOX, np.repeat(np.eye(3)[None], T, 0), p, half)
