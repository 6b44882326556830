"""The synthetic world: a procedural, deterministic stand-in for Kubric MOVi-F.

`make_scene(seed, cfg)` builds one scene: a pinhole camera moving in a textured room (floor,
walls, ceiling) with 3-10 moving solids (boxes, spheres, cylinders and non-rigid deforming
ellipsoids), and returns a `model.scene.Scene` with query tracks (TAPVid-style), dense
supporting tracks, their truth (2D, visibility from a depth test, depth, 3D) and, when
`cfg.render`, RGB images, true depth maps and an imperfect per-frame "monocular" depth.

Everything is analytic ray casting (`model.synth_geometry`). The tracks-only path
(`render=False`) casts rays only at track pixels; the render path computes exactly the same
tracks and then renders every pixel (`model.synth_render`). Random streams are separate per
purpose (geometry, tracker noise, textures, monocular depth), so a seed gives the same tracks
with or without rendering.

`python -m model.synth --bench` prints the speed of both paths.
"""
from __future__ import annotations

import argparse
import time
from dataclasses import dataclass, field, replace

import numpy as np

from model.scene import Scene, Tracks
from model.synth_geometry import (KIND_BOX, KIND_CYLINDER, KIND_ELLIPSOID, KIND_NAMES, ROOM, World,
                                  first_hit, look_at, object_normals, object_points, occluded,
                                  occluded_frame_major,
                                  pixel_rays, project, rotvec_to_matrix)

CAMERA_FAMILIES = ("static", "dolly", "orbit", "shake", "rotation")
SPLITS = {"train": range(0, 1_000_000), "val": range(1_000_000, 1_010_000),
          "test": range(2_000_000, 2_010_000)}

NEAR_Z = 0.1            # metres: a point closer to (or behind) the camera ends its track
MAX_FRAMES = 10_000
MAX_PIXELS = 4096 * 4096
MAX_QUERIES = 100_000


@dataclass
class TrackerNoise:
    """Turns true tracks into realistic tracker output. `TrackerNoise.oracle()` disables it.

    jitter_px: per-frame Gaussian position noise (x3 while occluded).
    drift_px_per_frame: std of the per-frame step of a random-walk drift (0 at the query frame).
    vis_flip_prob: per-frame probability that the reported visibility is wrong.
    lost_prob_per_frame: per-frame probability that the tracker loses a track for good
    (alive is false from there on).
    """

    jitter_px: float = 0.5
    drift_px_per_frame: float = 0.05
    vis_flip_prob: float = 0.02
    lost_prob_per_frame: float = 0.003
    enabled: bool = True

    @classmethod
    def oracle(cls) -> "TrackerNoise":
        return cls(enabled=False)


@dataclass
class SceneConfig:
    num_frames: int = 24
    height: int = 256
    width: int = 256
    num_queries: int = 256
    num_objects: tuple[int, int] = (3, 10)
    family: str | None = None            # None = drawn from the seed; else one of CAMERA_FAMILIES
    render: bool = True                  # images + depth maps + mono depth; False = tracks only
    mono_depth_strength: float = 1.0
    tracker_noise: TrackerNoise = field(default_factory=TrackerNoise)
    support_spacing_px: float = 8.0      # density of the dense supporting tracks
    object_query_fraction: float = 0.6   # share of queries on objects (the rest on the background)
    max_support_factor: int = 12         # at most this many times the initial grid of support tracks
    progress: bool = False               # tqdm bar while rendering


def validate_config(cfg: SceneConfig) -> None:
    """Raise ValueError with a one-line reason for a config that cannot make a scene."""
    if not (2 <= int(cfg.num_frames) <= MAX_FRAMES):
        raise ValueError(f"num_frames must be in [2, {MAX_FRAMES}], got {cfg.num_frames}")
    if not (16 <= cfg.height and 16 <= cfg.width and cfg.height * cfg.width <= MAX_PIXELS):
        raise ValueError(f"image size {cfg.height}x{cfg.width} out of range (>= 16, <= {MAX_PIXELS} pixels)")
    if not (1 <= int(cfg.num_queries) <= MAX_QUERIES):
        raise ValueError(f"num_queries must be in [1, {MAX_QUERIES}], got {cfg.num_queries}")
    lo, hi = cfg.num_objects
    if not (0 <= lo <= hi <= 32):
        raise ValueError(f"num_objects must be 0 <= lo <= hi <= 32, got {cfg.num_objects}")
    if cfg.family is not None and cfg.family not in CAMERA_FAMILIES:
        raise ValueError(f"unknown camera family {cfg.family!r}; expected one of {CAMERA_FAMILIES}")
    spacing_min = max(2.0, np.sqrt(cfg.height * cfg.width / 65536.0))
    if not (spacing_min <= cfg.support_spacing_px <= min(cfg.height, cfg.width)):
        raise ValueError(f"support_spacing_px must be in [{spacing_min:.1f}, {min(cfg.height, cfg.width)}],"
                         f" got {cfg.support_spacing_px}")
    if not (cfg.mono_depth_strength >= 0.0 and np.isfinite(cfg.mono_depth_strength)):
        raise ValueError(f"mono_depth_strength must be finite and >= 0, got {cfg.mono_depth_strength}")
    if not (0.0 <= cfg.object_query_fraction <= 1.0):
        raise ValueError(f"object_query_fraction must be in [0, 1], got {cfg.object_query_fraction}")
    n = cfg.tracker_noise
    for name in ("jitter_px", "drift_px_per_frame", "vis_flip_prob", "lost_prob_per_frame"):
        v = getattr(n, name)
        if not (np.isfinite(v) and v >= 0.0):
            raise ValueError(f"tracker_noise.{name} must be finite and >= 0, got {v}")
    if n.vis_flip_prob > 1.0 or n.lost_prob_per_frame > 1.0:
        raise ValueError("tracker_noise probabilities must be <= 1")


def scene_seeds(split: str, n: int) -> list[int]:
    """The first n seeds of a split ("train", "val", "test")."""
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; expected one of {tuple(SPLITS)}")
    r = SPLITS[split]
    if not (0 <= n <= len(r)):
        raise ValueError(f"split {split!r} has {len(r)} seeds, asked for {n}")
    return list(r[:n])


def split_of(seed: int) -> str:
    for name, r in SPLITS.items():
        if seed in r:
            return name
    return "other"


def _rngs(seed: int) -> dict[str, np.random.Generator]:
    """Independent streams so that rendering / noise never change the geometry."""
    return {name: np.random.default_rng([int(seed) & 0xFFFFFFFF, int(seed) >> 32, k])
            for k, name in enumerate(("geometry", "noise", "texture", "mono"))}


# ----------------------------------------------------------------------------------- camera
def _smooth_noise(rng: np.random.Generator, T: int, dims: int, amplitude: float) -> np.ndarray:
    """(T, dims) smooth, zero-mean-ish wobble: a few sinusoids per dimension (handheld feel)."""
    t = np.arange(T, dtype=np.float64)[:, None]
    out = np.zeros((T, dims))
    for _ in range(3):
        freq = rng.uniform(0.02, 0.25, size=dims)      # cycles per frame
        phase = rng.uniform(0, 2 * np.pi, size=dims)
        out += rng.normal(0, 1, size=dims) * np.sin(2 * np.pi * freq * t + phase)
    return amplitude * out / np.sqrt(3.0)


def _camera(rng: np.random.Generator, family: str, T: int, room_hi_z: float, cam_h: float
            ) -> tuple[np.ndarray, np.ndarray, dict]:
    """Camera poses over T frames: (R_wc (T,3,3), centre (T,3), info)."""
    t = np.arange(T, dtype=np.float64)
    c0 = np.array([rng.uniform(-0.5, 0.5), 0.0, rng.uniform(-0.5, 0.5)])
    yaw0 = rng.uniform(-0.3, 0.3)
    pitch0 = rng.uniform(0.05, 0.3)                    # looking slightly down at the floor
    fwd0 = np.array([np.sin(yaw0) * np.cos(pitch0), np.sin(pitch0), np.cos(yaw0) * np.cos(pitch0)])
    info: dict = {"shake": False}
    if family == "static":
        c = np.repeat(c0[None], T, 0)
        R = np.repeat(look_at(c0, c0 + fwd0)[None], T, 0)
    elif family == "dolly":
        travel_max = max(1.0, room_hi_z - 6.0 - c0[2])
        speed = min(rng.uniform(0.15, 0.5), travel_max / max(T - 1, 1))
        yaw_rate = rng.uniform(-0.01, 0.01)
        yaw = yaw0 * 0.3 + yaw_rate * t
        heading = np.stack([np.sin(yaw), 0 * yaw, np.cos(yaw)], -1)     # (T, 3)
        c = c0 + np.cumsum(np.concatenate([np.zeros((1, 3)), heading[:-1] * speed]), 0)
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
        c = c0 + _smooth_noise(rng, T, 3, rng.uniform(0.02, 0.06))
        rv = _smooth_noise(rng, T, 3, rng.uniform(0.005, 0.02))
        R = look_at(c0, c0 + fwd0)[None] @ rotvec_to_matrix(rv)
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
        c = c + _smooth_noise(rng, T, 3, rng.uniform(0.005, 0.02))
        R = R @ rotvec_to_matrix(_smooth_noise(rng, T, 3, rng.uniform(0.002, 0.006)))
        info["shake"] = True
    elif family == "rotation" and rng.random() < 0.5:
        R = R @ rotvec_to_matrix(_smooth_noise(rng, T, 3, rng.uniform(0.002, 0.006)))
        info["shake"] = True
    return R, c, info


# ----------------------------------------------------------------------------------- objects
def _reflect(x: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Bounce positions into [lo, hi] (a triangle wave), elementwise."""
    span = np.maximum(hi - lo, 1e-9)
    y = np.mod(x - lo, 2 * span)
    return lo + np.where(y > span, 2 * span - y, y)


def _objects(rng: np.random.Generator, world_cam: tuple[np.ndarray, np.ndarray], K: np.ndarray,
             hw: tuple[int, int], room_lo: np.ndarray, room_hi: np.ndarray, n_obj: int, T: int
             ) -> tuple[list, list]:
    """Sample n_obj solids and their motion. Returns per-object arrays and a description list."""
    cam_R, cam_c = world_cam
    H, W = hw
    t = np.arange(T, dtype=np.float64)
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


def build_world(seed: int, cfg: SceneConfig, rng: np.random.Generator) -> tuple[World, dict]:
    """Sample camera, room and objects for a seed (geometry stream only)."""
    T, H, W = int(cfg.num_frames), int(cfg.height), int(cfg.width)
    family = cfg.family if cfg.family is not None else CAMERA_FAMILIES[int(rng.integers(len(CAMERA_FAMILIES)))]
    fov = rng.uniform(30.0, 90.0) * np.pi / 180.0       # horizontal field of view
    f = 0.5 * W / np.tan(0.5 * fov)
    K = np.array([[f, 0.0, (W - 1) / 2.0], [0.0, f, (H - 1) / 2.0], [0.0, 0.0, 1.0]])
    cam_h = rng.uniform(1.0, 2.2)
    far = rng.uniform(30.0, 80.0) if family == "dolly" else rng.uniform(10.0, 30.0)
    half_w = rng.uniform(4.0, 15.0) if family != "dolly" else rng.uniform(5.0, 10.0)
    room_lo = np.array([-half_w, -rng.uniform(2.5, 8.0), -rng.uniform(8.0, 15.0)])
    room_hi = np.array([half_w, cam_h, far])
    cam_R, cam_c, cam_info = _camera(rng, family, T, far, cam_h)
    lo, hi = cfg.num_objects
    n_obj = int(rng.integers(lo, hi + 1))
    objs, obj_info = _objects(rng, (cam_R, cam_c), K, (H, W), room_lo, room_hi, n_obj, T)
    O = len(objs)
    world = World(
        K=K, height=H, width=W, cam_R=cam_R, cam_c=cam_c, room_lo=room_lo, room_hi=room_hi,
        obj_kind=np.array([o[0] for o in objs], dtype=np.int64),
        obj_R=np.stack([o[1] for o in objs], 1) if O else np.zeros((T, 0, 3, 3)),
        obj_p=np.stack([o[2] for o in objs], 1) if O else np.zeros((T, 0, 3)),
        obj_size=np.stack([o[3] for o in objs], 1) if O else np.zeros((T, 0, 3)),
        obj_radius=np.array([o[4] for o in objs], dtype=np.float64),
        obj_rigid=np.array([o[5] for o in objs], dtype=bool),
    )
    info = {"family": family, "fov_deg": float(fov * 180 / np.pi), "camera": cam_info, "objects": obj_info}
    return world, info


# ----------------------------------------------------------------------------------- tracks
@dataclass
class TrueTracks:
    """Ground truth of a set of surface points over all frames."""

    obj: np.ndarray      # (M,) object index or ROOM
    q: np.ndarray        # (M, 3) unit coordinates on the object (world point for ROOM)
    start: np.ndarray    # (M,) first frame the track exists
    uv: np.ndarray       # (T, M, 2) true projection (finite where z > 0)
    xyz: np.ndarray      # (T, M, 3) camera-frame points
    alive: np.ndarray    # (T, M) bool
    vis: np.ndarray      # (T, M) bool


def _in_image(uv: np.ndarray, H: int, W: int) -> np.ndarray:
    return ((uv[..., 0] >= -0.5) & (uv[..., 0] < W - 0.5) & (uv[..., 1] >= -0.5) & (uv[..., 1] < H - 0.5))


def _true_tracks(world: World, obj: np.ndarray, q: np.ndarray, seed_frame: np.ndarray,
                 first_visible: bool) -> TrueTracks:
    """Project and depth-test points attached to surfaces, and decide where each track exists.

    seed_frame (M,): the frame each point was picked at (it is visible there by construction).
    first_visible: the track starts at its first visible frame (queries, TAPVid style; frames
    before the seed frame are depth-tested too), else at its seed frame (supporting tracks).
    A track ends for good once its point comes nearer than NEAR_Z to the camera plane.
    """
    T = world.num_frames
    M = obj.shape[0]
    X = object_points(world, obj, q)                                    # (T, M, 3)
    uv, xyz = project(world, X)
    t = np.arange(T)[:, None]
    from_frame = np.zeros(M, dtype=np.int64) if first_visible else seed_frame
    check = (xyz[..., 2] > NEAR_Z) & (t >= from_frame[None])
    check &= _in_image(np.where(check[..., None], uv, -1e9), world.height, world.width)
    vis = check & ~occluded(world, X, check, own=obj, q=q)
    idx = np.arange(M)
    vis[seed_frame, idx] = xyz[seed_frame, idx, 2] > NEAR_Z             # the seed pixel itself
    start = np.argmax(vis, axis=0).astype(np.int64) if first_visible else seed_frame.astype(np.int64)
    dead = np.cumsum((xyz[..., 2] <= NEAR_Z) & (t >= start[None]), axis=0) > 0
    alive = (t >= start[None]) & ~dead
    vis &= alive
    uv = np.where(alive[..., None], uv, np.nan)
    return TrueTracks(obj=obj, q=q, start=start, uv=uv, xyz=xyz, alive=alive, vis=vis)


def _frontfacing(world: World, X: np.ndarray, obj: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(T, M) bool: the surface faces the camera (ROOM always does)."""
    n = object_normals(world, obj, q)
    return (np.einsum("tmk,tmk->tm", n, X - world.cam_c[:, None, :]) < 0.0) | (obj == ROOM)[None]


def _support_tracks(world: World, cfg: SceneConfig, rng: np.random.Generator) -> tuple[TrueTracks, dict]:
    """Dense supporting tracks: a jittered grid at frame 0; at every later frame a new track is
    spawned at each grid cell that no visible track covers (disocclusions, image borders,
    objects entering, surfaces turning into view). Visibility is the exact depth test, done
    frame by frame (it decides the spawns)."""
    T, H, W = world.num_frames, world.height, world.width
    sp = float(cfg.support_spacing_px)
    nx, ny = int(np.ceil(W / sp)), int(np.ceil(H / sp))
    C = nx * ny
    gx, gy = np.meshgrid((np.arange(nx) + 0.5) * sp - 0.5, (np.arange(ny) + 0.5) * sp - 0.5)
    centres = np.stack([gx.ravel(), gy.ravel()], -1)                    # (C, 2)
    jitter = rng.uniform(-0.3 * sp, 0.3 * sp, size=(C, 2))              # one jittered grid for all frames
    cand_uv = np.clip(centres + jitter, 0.0, [W - 1.0, H - 1.0])        # (C, 2)
    tt = np.arange(T)[:, None]
    covered = np.zeros((T, C), dtype=bool)          # a visible track lies within sp/4 of the cell
    batches: list[dict] = []
    total, cap = 0, int(cfg.max_support_factor) * C
    capped = False
    for t in range(T):
        empty = np.nonzero(~covered[t])[0]
        if total + empty.size > cap:
            capped = True
            empty = empty[: max(cap - total, 0)]
        if empty.size == 0:
            continue
        t_idx = np.full(empty.size, t, dtype=np.int64)
        D = pixel_rays(world, cand_uv[empty][None], frame=t)[0]
        _, b_obj, b_q = first_hit(world, t_idx, D)
        X_all = object_points(world, b_obj, b_q)                        # (T, B, 3)
        uv_all, xyz_all = project(world, X_all)
        X, uv, xyz = X_all[t:], uv_all[t:], xyz_all[t:]                 # from the spawn on
        dead = np.cumsum(xyz[..., 2] <= NEAR_Z, axis=0) > 0
        alive = ~dead
        check = alive & _in_image(np.where(alive[..., None], uv, -1e9), H, W)
        check[0] = False
        vis = check & ~occluded_frame_major(world, np.arange(t, T), X, check, own=b_obj, q=b_q)
        vis[0] = alive[0]                                               # the seed pixel itself
        fi, mi = np.nonzero(vis)
        uv_v = uv[fi, mi]
        for du in (-0.25 * sp, 0.25 * sp):
            for dv in (-0.25 * sp, 0.25 * sp):
                cx = np.clip(np.floor((uv_v[:, 0] + 0.5 + du) / sp), 0, nx - 1).astype(np.int64)
                cy = np.clip(np.floor((uv_v[:, 1] + 0.5 + dv) / sp), 0, ny - 1).astype(np.int64)
                covered[t + fi, cy * nx + cx] = True
        batches.append({"obj": b_obj, "q": b_q, "t": t, "uv": uv_all, "xyz": xyz_all, "alive": alive, "vis": vis})
        total += empty.size
    M = total
    obj_a = np.concatenate([b["obj"] for b in batches])
    q_a = np.concatenate([b["q"] for b in batches])
    start = np.concatenate([np.full(b["obj"].shape[0], b["t"], dtype=np.int64) for b in batches])
    uv_a = np.concatenate([b["uv"] for b in batches], axis=1)
    xyz_a = np.concatenate([b["xyz"] for b in batches], axis=1)
    alive_a = np.zeros((T, M), dtype=bool)
    vis_a = np.zeros((T, M), dtype=bool)
    k = 0
    for b in batches:                                   # alive / vis were kept from the spawn on
        nb = b["obj"].shape[0]
        alive_a[b["t"]:, k:k + nb] = b["alive"]
        vis_a[b["t"]:, k:k + nb] = b["vis"]
        k += nb
    uv_a[~alive_a] = np.nan
    tr = TrueTracks(obj=obj_a, q=q_a, start=start, uv=uv_a, xyz=xyz_a, alive=alive_a, vis=vis_a & alive_a)
    return tr, {"grid_cells": C, "spacing_px": sp, "capped": capped}


def _project_from(world: World, X: np.ndarray, t0: int) -> tuple[np.ndarray, np.ndarray]:
    """project() for frames t0..t0+F-1 of X (F, M, 3)."""
    F = X.shape[0]
    xyz = (X - world.cam_c[t0:t0 + F, None, :]) @ world.cam_R[t0:t0 + F]
    with np.errstate(divide="ignore", invalid="ignore"):
        uvw = xyz @ world.K.T
        uv = uvw[..., :2] / xyz[..., 2:3]
    return uv, xyz


def _frontfacing_from(world: World, X: np.ndarray, obj: np.ndarray, q: np.ndarray, t0: int) -> np.ndarray:
    n = object_normals(world, obj, q)[t0:]
    return (np.einsum("tmk,tmk->tm", n, X - world.cam_c[t0:, None, :]) < 0.0) | (obj == ROOM)[None]


def _query_seeds(world: World, cfg: SceneConfig, rng: np.random.Generator
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """TAPVid-style query points: half picked at frame 0, half at random frames; a share
    `object_query_fraction` on objects (balanced over objects), the rest on the background."""
    T, H, W, N = world.num_frames, world.height, world.width, int(cfg.num_queries)
    n_cand = max(4 * N, 64)
    t_idx = np.where(rng.random(n_cand) < 0.5, 0, rng.integers(0, T, size=n_cand))
    uv = np.stack([rng.uniform(0, W - 1, n_cand), rng.uniform(0, H - 1, n_cand)], -1)
    D = pixel_rays(world, uv, t_idx)
    _, obj, q = first_hit(world, t_idx, D)
    on_obj = obj != ROOM
    n_obj_q = min(int(round(cfg.object_query_fraction * N)), int(on_obj.sum()))
    if N - n_obj_q > int((~on_obj).sum()):
        n_obj_q = N - int((~on_obj).sum())
    chosen = []
    if n_obj_q > 0:
        idx = np.nonzero(on_obj)[0]
        counts = np.bincount(obj[idx], minlength=world.num_objects)
        w = 1.0 / counts[obj[idx]]
        chosen.append(rng.choice(idx, size=n_obj_q, replace=False, p=w / w.sum()))
    idx = np.nonzero(~on_obj)[0]
    chosen.append(rng.choice(idx, size=N - n_obj_q, replace=False))
    sel = np.concatenate(chosen)
    sel = sel[rng.permutation(sel.shape[0])]
    return obj[sel], q[sel], t_idx[sel]


# ----------------------------------------------------------------------------------- noise
def apply_tracker_noise(uv: np.ndarray, vis: np.ndarray, alive: np.ndarray, first: np.ndarray,
                        noise: TrackerNoise, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """True tracks -> what a point tracker would report.

    uv (T, M, 2), vis/alive (T, M), first (M,) the query / spawn frame (kept exact and visible).
    Jitter (x3 when occluded), random-walk drift from the first frame, visibility flips, and
    lost tracks (alive false from the loss on). Returns noisy (uv, vis, alive).
    """
    if not noise.enabled:
        return uv.copy(), vis.copy(), alive.copy()
    T, M = vis.shape
    t = np.arange(T)[:, None]
    after = t > first[None]                                             # (T, M)
    steps = rng.standard_normal(size=(T, M, 2), dtype=np.float32) * (noise.drift_px_per_frame * after[..., None])
    drift = np.cumsum(steps, axis=0)
    jit = rng.standard_normal(size=(T, M, 2), dtype=np.float32) * (noise.jitter_px * np.where(vis, 1.0, 3.0)[..., None])
    uv_n = uv + (drift + jit) * after[..., None]
    lost_ev = (rng.random((T, M), dtype=np.float32) < noise.lost_prob_per_frame) & after & alive
    lost = np.cumsum(lost_ev, axis=0) > 0
    alive_n = alive & ~lost
    flip = (rng.random((T, M), dtype=np.float32) < noise.vis_flip_prob) & after
    vis_n = (vis ^ flip) & alive_n
    uv_n = np.where(alive_n[..., None], uv_n, np.nan).astype(np.float32)
    return uv_n, vis_n, alive_n


# ----------------------------------------------------------------------------------- scene
def _to_tracks(uv: np.ndarray, vis: np.ndarray, alive: np.ndarray) -> Tracks:
    M = vis.shape[1]
    return Tracks(uv=uv.astype(np.float32), vis=vis.astype(bool), alive=alive.astype(bool),
                  ids=np.arange(M, dtype=np.uint32))


def make_scene(seed: int, cfg: SceneConfig | None = None) -> Scene:
    """One synthetic scene, deterministic per (seed, cfg). See the module docstring."""
    cfg = SceneConfig() if cfg is None else cfg
    validate_config(cfg)
    rngs = _rngs(seed)
    world, info = build_world(seed, cfg, rngs["geometry"])
    g = rngs["geometry"]
    st, s_info = _support_tracks(world, cfg, g)
    q_obj, q_q, q_t = _query_seeds(world, cfg, g)
    T = world.num_frames
    qt = _true_tracks(world, q_obj, q_q, q_t, first_visible=True)
    s_obj, s_start = st.obj, st.start
    q_first = qt.start
    q_uv, q_vis, q_alive, q_xyz = qt.uv, qt.vis, qt.alive, qt.xyz
    s_uv, s_vis, s_alive, s_xyz = st.uv, st.vis, st.alive, st.xyz

    noise_rng = rngs["noise"]
    qn = apply_tracker_noise(q_uv, q_vis, q_alive, q_first, cfg.tracker_noise, noise_rng)
    sn = apply_tracker_noise(s_uv, s_vis, s_alive, s_start, cfg.tracker_noise, noise_rng)

    T_wc = np.zeros((T, 4, 4))
    T_wc[:, :3, :3] = world.cam_R
    T_wc[:, :3, 3] = world.cam_c
    T_wc[:, 3, 3] = 1.0
    meta = {
        "family": info["family"], "split": split_of(seed), "fov_deg": info["fov_deg"],
        "camera": info["camera"], "objects": info["objects"], "support": s_info,
        "T_world_cam": T_wc,                         # (T, 4, 4) camera-to-world, world y down
        "query_obj": q_obj.astype(np.int64),         # (N,) object index, -1 = background
        "query_sample_frame": q_t.astype(np.int64),
        "support_obj": s_obj.astype(np.int64),
        "support_start": s_start.astype(np.int64),   # (M,) spawn frame of each supporting track
        "object_rigid": world.obj_rigid.copy(),
        "num_objects": world.num_objects,
    }
    scene = Scene(
        seed=int(seed), family=info["family"], K=world.K.copy(), height=world.height, width=world.width,
        query=_to_tracks(*qn), query_gt=_to_tracks(q_uv, q_vis, q_alive), query_first=q_first,
        query_depth=q_xyz[..., 2].astype(np.float32), query_xyz=q_xyz.astype(np.float32),
        support=_to_tracks(*sn), support_gt=_to_tracks(s_uv, s_vis, s_alive),
        support_depth=s_xyz[..., 2].astype(np.float32), meta=meta,
    )
    if cfg.render:
        from model.synth_render import render_scene
        scene.images, scene.depth, scene.mono_depth = render_scene(
            world, rngs["texture"], rngs["mono"], cfg.mono_depth_strength, progress=cfg.progress)
    return scene


# ----------------------------------------------------------------------------------- bench
def bench(n: int = 20, render_n: int = 2) -> dict:
    """Median CPU (process) time and wall time of the tracks-only and render paths."""
    make_scene(0, SceneConfig(render=False))                 # warm-up (imports, caches)
    fast_cpu, fast_wall, sizes = [], [], []
    for i in range(n):
        c0, w0 = time.process_time(), time.perf_counter()
        sc = make_scene(i, SceneConfig(render=False))
        fast_cpu.append(time.process_time() - c0)
        fast_wall.append(time.perf_counter() - w0)
        sizes.append(sc.support.num_tracks)
    rend_cpu, rend_wall = [], []
    for i in range(render_n):
        c0, w0 = time.process_time(), time.perf_counter()
        make_scene(i, SceneConfig(render=True))
        rend_cpu.append(time.process_time() - c0)
        rend_wall.append(time.perf_counter() - w0)
    med = lambda xs: float(np.median(xs)) if xs else float("nan")  # noqa: E731
    return {"fast_cpu_ms_median": 1e3 * med(fast_cpu), "fast_cpu_ms_max": 1e3 * float(np.max(fast_cpu)),
            "fast_wall_ms_median": 1e3 * med(fast_wall), "support_tracks_median": med(sizes),
            "render_cpu_s_median": med(rend_cpu), "render_wall_s_median": med(rend_wall)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m model.synth", description="synthetic world tools")
    ap.add_argument("--bench", action="store_true", help="time make_scene (tracks only and rendered)")
    ap.add_argument("-n", type=int, default=20, help="scenes for the tracks-only timing")
    ap.add_argument("--render-n", type=int, default=2, help="scenes for the render timing")
    args = ap.parse_args(argv)
    if args.bench:
        r = bench(args.n, args.render_n)
        print(f"make_scene(render=False): CPU median {r['fast_cpu_ms_median']:.1f} ms, max "
              f"{r['fast_cpu_ms_max']:.1f} ms, wall median {r['fast_wall_ms_median']:.1f} ms "
              f"({r['support_tracks_median']:.0f} supporting tracks median, 256 queries, 24 frames 256x256)")
        print(f"make_scene(render=True):  CPU median {r['render_cpu_s_median']:.2f} s, "
              f"wall median {r['render_wall_s_median']:.2f} s")
        return 0
    ap.print_help()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
