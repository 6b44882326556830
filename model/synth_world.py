"""Camera paths and the things in the synthetic world (`seurat_ros.model.synth.build_world` assembles them).

Times `tt` (T,) are in units of 30 Hz frames, so a scene at another frame rate samples the same
motion more or less densely; speeds are metres (radians) per 1/30 s. Objects are tuples
`(kind, R (T,3,3), p (T,3), size (T,3), bounding radius, rigid)` (`seurat_ros.model.synth_bodies`).
"""
from __future__ import annotations

import numpy as np

from seurat_ros.model import synth_bodies as bodies
from seurat_ros.model.synth_geometry import KIND_BOX, KIND_CYLINDER, KIND_ELLIPSOID, look_at, rotvec_to_matrix

NEAR_Z = 0.1            # metres: a point closer to (or behind) the camera ends its track


# ----------------------------------------------------------------------------------- camera
def _smooth_noise(rng: np.random.Generator, tt: np.ndarray, dims: int, amplitude: float, slow: bool = False
                  ) -> np.ndarray:
    """(T, dims) smooth, zero-mean-ish wobble at times tt (30 Hz frame units): a few sinusoids per
    dimension (handheld feel; `slow`: looking around, 0.3-1.5 s periods)."""
    t = np.asarray(tt, dtype=np.float64)[:, None]
    out = np.zeros((t.shape[0], dims))
    lo, hi = (0.02, 0.1) if slow else (0.02, 0.25)
    for _ in range(3):
        freq = rng.uniform(lo, hi, size=dims)          # cycles per 1/30 s
        phase = rng.uniform(0, 2 * np.pi, size=dims)
        out += rng.normal(0, 1, size=dims) * np.sin(2 * np.pi * freq * t + phase)
    return amplitude * out / np.sqrt(3.0)


def camera(rng: np.random.Generator, family: str, tt: np.ndarray, room_hi_z: float, cam_h: float
           ) -> tuple[np.ndarray, np.ndarray, dict]:
    """Camera poses at times tt (T,) (30 Hz frame units): (R_wc (T,3,3), centre (T,3), info)."""
    T = tt.shape[0]
    t = tt
    dt = float(tt[1] - tt[0]) if T > 1 else 1.0
    c0 = np.array([rng.uniform(-0.5, 0.5), 0.0, rng.uniform(-0.5, 0.5)])
    yaw0 = rng.uniform(-0.3, 0.3)
    pitch0 = rng.uniform(0.05, 0.3)                    # looking slightly down at the floor
    fwd0 = np.array([np.sin(yaw0) * np.cos(pitch0), np.sin(pitch0), np.cos(yaw0) * np.cos(pitch0)])
    info: dict = {"shake": False}
    if family in ("static", "studio"):
        c = np.repeat(c0[None], T, 0)
        R = np.repeat(look_at(c0, c0 + fwd0)[None], T, 0)
    elif family == "dolly":
        travel_max = max(1.0, room_hi_z - 6.0 - c0[2])
        speed = min(rng.uniform(0.15, 0.5), travel_max / max(t[-1], 1))
        yaw_rate = rng.uniform(-0.01, 0.01)
        yaw = yaw0 * 0.3 + yaw_rate * t
        heading = np.stack([np.sin(yaw), 0 * yaw, np.cos(yaw)], -1)     # (T, 3)
        c = c0 + np.cumsum(np.concatenate([np.zeros((1, 3)), heading[:-1] * speed * dt]), 0)
        look = heading + np.array([0.0, np.sin(pitch0) * 0.5, 0.0])
        R = look_at(c, c + look)
        info.update(speed_m_per_frame=float(speed))
    elif family == "orbit":
        radius = rng.uniform(3.0, 8.0)
        target = c0 + radius * np.array([np.sin(yaw0), 0.0, np.cos(yaw0)]) + np.array([0, cam_h * 0.5, 0])
        rate = rng.choice([-1, 1]) * rng.uniform(0.6, 2.5) * np.pi / 180.0
        ang = yaw0 + np.pi + rate * t                              # angle of camera around target
        c = np.stack([target[0] + radius * np.sin(ang), np.zeros(T), target[2] + radius * np.cos(ang)], -1)
        R = look_at(c, np.broadcast_to(target, c.shape))
        info.update(orbit_target=target.tolist(), orbit_radius=float(radius), orbit_rate_rad=float(rate))
    elif family == "shake":
        c = c0 + _smooth_noise(rng, tt, 3, rng.uniform(0.02, 0.06))
        rv = _smooth_noise(rng, tt, 3, rng.uniform(0.005, 0.02))
        R = look_at(c0, c0 + fwd0)[None] @ rotvec_to_matrix(rv)
        info["shake"] = True
    elif family == "handheld":
        # a hand-held camera looking around: rotation dominates, a few centimetres of translation
        c = c0 + _smooth_noise(rng, tt, 3, rng.uniform(0.01, 0.06), slow=True)
        rv = _smooth_noise(rng, tt, 3, rng.uniform(0.04, 0.2), slow=True) * np.array([0.6, 1.0, 0.3])
        rv = rv + _smooth_noise(rng, tt, 3, rng.uniform(0.002, 0.008))
        R = look_at(c0, c0 + fwd0)[None] @ rotvec_to_matrix(rv - rv[:1])
        c = c - c[:1] + c0
        info["shake"] = True
    elif family == "rotation":
        pan = rng.choice([-1, 1]) * rng.uniform(0.4, 2.0) * np.pi / 180.0
        tilt = rng.uniform(-0.3, 0.3) * np.pi / 180.0
        yaw = yaw0 + pan * t
        pitch = pitch0 + tilt * t
        fwd = np.stack([np.sin(yaw) * np.cos(pitch), np.sin(pitch), np.cos(yaw) * np.cos(pitch)], -1)
        c = np.repeat(c0[None], T, 0)
        R = look_at(c, c + fwd)
        info.update(pan_rad_per_frame=float(pan))
    else:
        raise ValueError(f"unknown camera family {family!r}")
    # scenes mix families: a main motion plus a little handheld shake
    if family in ("dolly", "orbit") and rng.random() < 0.5:
        c = c + _smooth_noise(rng, tt, 3, rng.uniform(0.005, 0.02))
        R = R @ rotvec_to_matrix(_smooth_noise(rng, tt, 3, rng.uniform(0.002, 0.006)))
        info["shake"] = True
    elif family == "rotation" and rng.random() < 0.5:
        R = R @ rotvec_to_matrix(_smooth_noise(rng, tt, 3, rng.uniform(0.002, 0.006)))
        info["shake"] = True
    return R, c, info




# ----------------------------------------------------------------------------------- objects
def _reflect(x: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Bounce positions into [lo, hi] (a triangle wave), elementwise."""
    span = np.maximum(hi - lo, 1e-9)
    y = np.mod(x - lo, 2 * span)
    return lo + np.where(y > span, 2 * span - y, y)


def solids(rng: np.random.Generator, world_cam: tuple[np.ndarray, np.ndarray], K: np.ndarray,
           hw: tuple[int, int], room_lo: np.ndarray, room_hi: np.ndarray, n_obj: int, tt: np.ndarray
           ) -> tuple[list, list]:
    """Sample n_obj solids and their motion at times tt. Returns per-object arrays and descriptions."""
    cam_R, cam_c = world_cam
    H, W = hw
    T = tt.shape[0]
    t = tt
    floor = room_hi[1]
    objs = []
    info = []
    for i in range(n_obj):
        kind_name = "deform" if i == 0 else rng.choice(["box", "sphere", "cylinder", "deform"],
                                                      p=[0.32, 0.26, 0.24, 0.18])
        for _attempt in range(20):
            # size
            if kind_name == "box":
                kind, size0 = KIND_BOX, rng.uniform(0.15, 0.8, size=3)
            elif kind_name == "sphere":
                kind, size0 = KIND_ELLIPSOID, np.full(3, rng.uniform(0.2, 0.8))
            elif kind_name == "cylinder":
                r = rng.uniform(0.15, 0.6)
                kind, size0 = KIND_CYLINDER, np.array([r, rng.uniform(0.2, 0.9), r])
            else:
                kind, size0 = KIND_ELLIPSOID, rng.uniform(0.2, 0.7, size=3)
            if kind_name == "deform":
                amp = rng.uniform(0.1, 0.35, size=3)
                period = rng.uniform(8.0, 30.0, size=3)
                phase = rng.uniform(0, 2 * np.pi, size=3)
                size = size0[None] * (1.0 + amp[None] * np.sin(2 * np.pi * t[:, None] / period + phase))
            else:
                size = np.repeat(size0[None], T, 0)
            on_floor = rng.random() < 0.6
            # initial position: inside the first view
            u = rng.uniform(0.1, 0.9) * W
            v = rng.uniform(0.15, 0.9) * H
            depth = rng.uniform(2.0, min(14.0, room_hi[2] - cam_c[0, 2] - 2.0))
            ray = cam_R[0] @ (np.linalg.inv(K) @ np.array([u, v, 1.0]))
            p0 = cam_c[0] + depth * ray
            # motion: still, slow or fast; toward / away from the camera and lateral
            speed = rng.choice([0.0, rng.uniform(0.005, 0.03), rng.uniform(0.03, 0.12)], p=[0.25, 0.4, 0.35])
            dirn = rng.normal(size=3)
            if on_floor:
                dirn[1] = 0.0
            dirn /= max(np.linalg.norm(dirn), 1e-9)
            vel = speed * dirn
            bound = float(np.max(size)) if kind == KIND_ELLIPSOID else float(np.linalg.norm(size0) if kind == KIND_BOX
                                                                           else np.hypot(size0[0], size0[1]))
            lo = room_lo + bound + 0.05
            hi = room_hi - bound - 0.05
            if np.any(lo >= hi):
                continue
            p = _reflect(p0[None] + vel[None] * t[:, None], lo, hi)                   # (T, 3)
            # rotation: axis + speed (floor objects spin about the vertical)
            w_speed = rng.choice([0.0, rng.uniform(0.5, 2.0), rng.uniform(2.0, 8.0)], p=[0.3, 0.4, 0.3]) * np.pi / 180
            axis = np.array([0.0, 1.0, 0.0]) if (on_floor and kind != KIND_ELLIPSOID) else rng.normal(size=3)
            axis /= np.linalg.norm(axis)
            R0 = rotvec_to_matrix(np.array([0.0, rng.uniform(-np.pi, np.pi), 0.0]) if on_floor
                                  else rng.normal(size=3))
            Rt = R0[None] @ rotvec_to_matrix(axis[None] * w_speed * t[:, None])       # (T, 3, 3)
            if on_floor:
                # rest on the floor: lowest point of the (possibly rotating / deforming) solid
                if kind == KIND_ELLIPSOID:
                    ext = np.sqrt(np.einsum("tk,tk->t", Rt[:, 1, :] ** 2, size ** 2))
                elif kind == KIND_BOX:
                    ext = np.einsum("tk,tk->t", np.abs(Rt[:, 1, :]), size)
                else:
                    ext = size[:, 1] * np.abs(Rt[:, 1, 1]) + size[:, 0] * np.hypot(Rt[:, 1, 0], Rt[:, 1, 2])
                p[:, 1] = floor - ext
            # keep clear of the camera at every frame
            dist = np.linalg.norm(p - cam_c, axis=1) - bound
            zc = np.einsum("tk,tk->t", p - cam_c, cam_R[:, :, 2])
            if np.all(dist > 0.5) and zc[0] > bound + NEAR_Z:
                objs.append((kind, Rt, p, size, bound, kind_name != "deform"))
                info.append({"kind": kind_name, "on_floor": bool(on_floor), "speed_m_per_frame": float(speed),
                             "spin_rad_per_frame": float(w_speed)})
                break
    return objs, info



# ----------------------------------------------------------------------------------- bodies
def _keeps_clear(parts: list, cam_R: np.ndarray, cam_c: np.ndarray, margin: float = 0.3) -> bool:
    """Every part stays `margin` metres clear of the camera centre at every frame."""
    for sd in parts:
        if np.any(np.linalg.norm(sd[2] - cam_c, axis=1) - sd[4] < margin):
            return False
    return True


def _floor_point(rng: np.random.Generator, cam_R: np.ndarray, cam_c: np.ndarray, K: np.ndarray,
                 hw: tuple[int, int], floor: float, depth_range: tuple[float, float]) -> np.ndarray | None:
    """A floor point seen in the first frame's lower image half at a depth in depth_range, or None."""
    H, W = hw
    u, v = rng.uniform(0.1, 0.9) * W, rng.uniform(0.55, 0.98) * H
    ray = cam_R[0] @ (np.linalg.inv(K) @ np.array([u, v, 1.0]))
    if ray[1] <= 1e-3:
        return None
    s = (floor - cam_c[0, 1]) / ray[1]
    if not depth_range[0] <= s <= depth_range[1]:
        return None
    return cam_c[0] + s * ray


def room_bodies(rng: np.random.Generator, world_cam: tuple[np.ndarray, np.ndarray], K: np.ndarray,
                hw: tuple[int, int], room_lo: np.ndarray, room_hi: np.ndarray, n_people: int, n_animals: int,
                tt: np.ndarray) -> tuple[list, list]:
    """People and animals on the room's floor, in view at the first frame, inside the room."""
    cam_R, cam_c = world_cam
    out, info = [], []
    for i in range(n_people + n_animals):
        for _attempt in range(20):
            foot = _floor_point(rng, cam_R, cam_c, K, hw, room_hi[1], (1.5, min(14.0, room_hi[2] - cam_c[0, 2] - 1.0)))
            if foot is None:
                continue
            yaw0 = rng.uniform(-np.pi, np.pi)
            if i < n_people:
                h = rng.uniform(1.5, 1.95) if rng.random() < 0.85 else rng.uniform(1.0, 1.4)
                act = bodies.ACTIONS[int(rng.choice(4, p=[0.45, 0.15, 0.2, 0.2]))]
                parts, desc = bodies.humanoid(rng, foot, tt, h, act, yaw0)
            else:
                parts, desc = bodies.quadruped(rng, foot, tt, rng.uniform(0.3, 1.2), yaw0)
            ctr = bodies.body_footprint(parts)
            rad = bodies.body_radius(parts)
            inside = np.all(ctr[:, [0, 2]] - rad > room_lo[[0, 2]]) and np.all(ctr[:, [0, 2]] + rad < room_hi[[0, 2]])
            if inside and _keeps_clear(parts, cam_R, cam_c):
                out += parts
                info += [desc] * len(parts)
                break
    return out, info


# ----------------------------------------------------------------------------------- street
def street(rng: np.random.Generator, tt: np.ndarray, K: np.ndarray, hw: tuple[int, int]) -> dict:
    """A street scene: the room box is the street (floor = road, side walls = facades, far wall
    at 120-250 m, a high ceiling for the sky), the camera drives forward, vehicles drive, park,
    pass and overtake, poles and building blocks stand at the sides, pedestrians walk."""
    T = tt.shape[0]
    cam_h = rng.uniform(1.2, 2.0)
    far = rng.uniform(120.0, 250.0)
    half_w = rng.uniform(6.0, 14.0)
    room_lo = np.array([-half_w, -rng.uniform(15.0, 40.0), -30.0])
    room_hi = np.array([half_w, cam_h, far])
    floor = cam_h
    lane = 1.75
    x_cam = rng.choice([-1.0, 1.0]) * lane * rng.uniform(0.3, 1.0) if half_w > 7 else 0.0
    v_cam = rng.uniform(0.1, 0.8) if rng.random() < 0.85 else 0.0          # 3-24 m/s, or stopped
    v_cam = min(v_cam, 0.25 * far / max(tt[-1], 1.0))
    yaw = rng.uniform(-0.05, 0.05) + rng.uniform(-0.004, 0.004) * tt        # a gentle curve
    pitch = rng.uniform(-0.02, 0.08)
    dt = float(tt[1] - tt[0]) if T > 1 else 1.0
    heading = np.stack([np.sin(yaw), 0 * yaw, np.cos(yaw)], -1)
    c = np.array([x_cam, 0.0, 0.0]) + np.cumsum(np.concatenate([np.zeros((1, 3)), heading[:-1] * v_cam * dt]), 0)
    look = heading + np.array([0.0, np.sin(pitch), 0.0])
    R = look_at(c, c + look)
    if rng.random() < 0.6:                                                 # road vibration
        c = c + _smooth_noise(rng, tt, 3, rng.uniform(0.003, 0.015))
        R = R @ rotvec_to_matrix(_smooth_noise(rng, tt, 3, rng.uniform(0.001, 0.004)))
    parts, info = [], []
    for _ in range(int(rng.integers(1, 7))):                               # traffic
        kind = rng.choice(["ahead", "overtake", "oncoming", "parked"], p=[0.3, 0.25, 0.25, 0.2])
        if kind == "parked":
            x = rng.choice([-1, 1]) * (half_w - rng.uniform(1.2, 2.5))
            z0, v = rng.uniform(5.0, 80.0), 0.0
        elif kind == "oncoming":
            x = x_cam - rng.uniform(3.0, 4.0) if x_cam >= 0 else x_cam + rng.uniform(3.0, 4.0)
            z0, v = rng.uniform(20.0, 150.0), -rng.uniform(0.2, 0.8)
        elif kind == "overtake":
            x = x_cam + rng.choice([-1, 1]) * rng.uniform(3.0, 3.8)
            z0, v = rng.uniform(-8.0, 10.0), v_cam + rng.uniform(0.05, 0.3)
        else:
            x = x_cam + rng.uniform(-0.3, 0.3)
            z0, v = rng.uniform(10.0, 60.0), max(0.0, v_cam - rng.uniform(0.0, 0.2))
        if abs(x) > half_w - 1.0:
            continue
        sd = bodies.vehicle(rng, x, z0, v, floor, tt)
        if _keeps_clear([sd], R, c, margin=0.8):
            parts.append(sd)
            info.append({"kind": "vehicle", "traffic": str(kind), "speed_m_per_frame": float(v)})
    z = rng.uniform(2.0, 12.0)
    while z < min(far - 10.0, 150.0) and len(parts) < 40:                 # poles and building blocks
        side = rng.choice([-1.0, 1.0])
        if rng.random() < 0.5:
            parts.append(bodies.pole(side * (half_w - rng.uniform(0.5, 2.0)), z, floor, rng.uniform(0.06, 0.2),
                                     rng.uniform(1.5, 4.0), T))
            info.append({"kind": "pole", "speed_m_per_frame": 0.0})
        else:
            parts.append(bodies.facade(side * half_w, rng.uniform(0.5, 3.0), z, rng.uniform(4.0, 20.0),
                                       rng.uniform(4.0, 25.0), floor, T))
            info.append({"kind": "building", "speed_m_per_frame": 0.0})
        z += rng.uniform(6.0, 25.0)
    n_ped = int(rng.integers(0, 3))
    for _ in range(n_ped):
        x = rng.choice([-1, 1]) * (half_w - rng.uniform(0.5, 1.5))
        foot = np.array([x, floor, rng.uniform(6.0, 40.0)])
        p, d = bodies.humanoid(rng, foot, tt, rng.uniform(1.5, 1.9), "walk", rng.choice([0.0, np.pi]))
        if _keeps_clear(p, R, c):
            parts += p
            info += [d] * len(p)
    cam_info = {"shake": False, "speed_m_per_frame": float(v_cam), "lane_x": float(x_cam)}
    return {"cam_R": R, "cam_c": c, "room_lo": room_lo, "room_hi": room_hi, "objects": parts,
            "object_info": info, "camera": cam_info}
