"""The synthetic world: a procedural, deterministic stand-in for Kubric MOVi-F.

`make_scene(seed, cfg)` builds one scene and returns a `seurat_ros.model.scene.Scene` with query tracks
(TAPVid-style), dense supporting tracks, their truth (2D, visibility from a depth test, depth,
3D) and, when `cfg.render`, RGB images, true depth maps and an imperfect per-frame "monocular"
depth. The families (`CAMERA_FAMILIES`, grouped in `FAMILY_GROUPS`) cover what robots see:

- a textured room (floor, walls, ceiling) with moving solids (boxes, spheres, cylinders,
  non-rigid deforming ellipsoids) and articulated people and animals (`seurat_ros.model.synth_bodies`),
  watched by a static camera ("static"; "studio": mostly people, animals and a deforming blob),
  a dolly, an orbit, handheld shake, a panning camera, or a handheld camera whose motion is
  mostly rotation ("handheld");
- a street ("driving"): depth 2-250 m, a ground plane, forward ego-motion at road speeds, cars
  and trucks parked, passing and overtaking, poles and building blocks at the sides, pedestrians.

Image size and aspect ratio (`SceneConfig.image_sizes`: 1:1, 4:3, 16:9, portrait), field of
view and frame rate (`frame_rates`; motion is defined per second) are drawn per scene, and so
are the tracker's noise strengths (`TrackerNoise.family()`, `seurat_ros.model.synth_noise`).

Everything is analytic ray casting (`seurat_ros.model.synth_geometry`). The tracks-only path
(`render=False`) casts rays only at track pixels; the render path computes exactly the same
tracks and then renders every pixel (`seurat_ros.model.synth_render`). Random streams are separate per
purpose (geometry, tracker noise, textures, monocular depth), so a seed gives the same tracks
with or without rendering.

`python -m seurat_ros.model.synth --bench` prints the speed of both paths.
"""
from __future__ import annotations

import argparse
import time
from dataclasses import dataclass, field

import numpy as np

from seurat_ros.model import synth_world as world_parts
from seurat_ros.model.geometry import inside_image, project_points
from seurat_ros.model.scene import Scene, Tracks
from seurat_ros.model.synth_geometry import (ROOM, World, first_hit, object_normals, object_points, occluded,
                                  occluded_frame_major, pixel_rays, project)
from seurat_ros.model.synth_noise import TrackerNoise, apply_tracker_noise, stick_to_neighbours, validate_noise

CAMERA_FAMILIES = ("static", "dolly", "orbit", "shake", "rotation", "handheld", "studio", "driving")
#: families by what the camera does (the bench reports each group; the leave-one-out study holds one out)
FAMILY_GROUPS = {"static camera": ("static", "studio"), "handheld": ("shake", "rotation", "handheld"),
                 "moving camera": ("dolly", "orbit"), "outdoor": ("driving",)}
#: how often a seed draws each family (static cameras: 28 % of the scenes)
FAMILY_WEIGHTS = {"static": 0.14, "dolly": 0.1, "orbit": 0.1, "shake": 0.1, "rotation": 0.1,
                  "handheld": 0.12, "studio": 0.14, "driving": 0.2}
#: (height, width) of the varied-camera world: 1:1, 4:3, 16:9, 3:4 and 9:16 portrait
IMAGE_SIZES = ((256, 256), (240, 320), (192, 256), (180, 320), (216, 384), (320, 240), (320, 180))
FRAME_RATES = (10.0, 15.0, 24.0, 30.0, 30.0, 60.0)
SPLITS = {"train": range(0, 1_000_000), "val": range(1_000_000, 1_010_000),
          "test": range(2_000_000, 2_010_000)}

NEAR_Z = world_parts.NEAR_Z
MAX_FRAMES = 10_000
MAX_PIXELS = 4096 * 4096
MAX_QUERIES = 100_000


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
    image_sizes: tuple = ()              # ((H, W), ...): drawn per scene (overrides height, width)
    frame_rates: tuple = ()              # (fps, ...): drawn per scene; () = 30 Hz
    families: tuple = ()                 # families a seed may draw (FAMILY_WEIGHTS); () = all
    bodies: bool = True                  # articulated people / animals in the room families

    @classmethod
    def varied(cls, **kw) -> "SceneConfig":
        """The world the model is trained and benchmarked on: every image shape, frame rate and
        tracker-noise strength."""
        kw.setdefault("tracker_noise", TrackerNoise.family())
        return cls(image_sizes=IMAGE_SIZES, frame_rates=FRAME_RATES, **kw)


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
    validate_noise(cfg.tracker_noise)
    for h, w in cfg.image_sizes:
        if not (16 <= h and 16 <= w and h * w <= MAX_PIXELS):
            raise ValueError(f"image size {h}x{w} out of range (>= 16, <= {MAX_PIXELS} pixels)")
    if any(not (1.0 <= float(f) <= 240.0) for f in cfg.frame_rates):
        raise ValueError(f"frame_rates must be in [1, 240] Hz, got {cfg.frame_rates}")
    bad = [f for f in cfg.families if f not in CAMERA_FAMILIES]
    if bad:
        raise ValueError(f"unknown camera family {bad[0]!r}; expected one of {CAMERA_FAMILIES}")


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


# ----------------------------------------------------------------------------------- world
def draw_family(rng: np.random.Generator, allowed: tuple = ()) -> str:
    """A camera family drawn with FAMILY_WEIGHTS (among `allowed`, when given)."""
    names = [f for f in CAMERA_FAMILIES if not allowed or f in allowed]
    w = np.array([FAMILY_WEIGHTS[f] for f in names])
    return names[int(rng.choice(len(names), p=w / w.sum()))]


def build_world(seed: int, cfg: SceneConfig, rng: np.random.Generator) -> tuple[World, dict]:
    """Sample image shape, frame rate, camera, room (or street) and objects for a seed
    (geometry stream only)."""
    T = int(cfg.num_frames)
    H, W = (int(cfg.height), int(cfg.width)) if not cfg.image_sizes else \
        tuple(int(x) for x in cfg.image_sizes[int(rng.integers(len(cfg.image_sizes)))])
    fps = float(cfg.frame_rates[int(rng.integers(len(cfg.frame_rates)))]) if cfg.frame_rates else 30.0
    tt = np.arange(T, dtype=np.float64) * (30.0 / fps)              # time in 30 Hz frame units
    family = cfg.family if cfg.family is not None else draw_family(rng, tuple(cfg.families))
    fov = rng.uniform(30.0, 90.0) * np.pi / 180.0       # field of view across the longer side
    f = 0.5 * max(H, W) / np.tan(0.5 * fov)
    K = np.array([[f, 0.0, (W - 1) / 2.0], [0.0, f, (H - 1) / 2.0], [0.0, 0.0, 1.0]])
    if family == "driving":
        st = world_parts.street(rng, tt, K, (H, W))
        cam_R, cam_c, room_lo, room_hi = st["cam_R"], st["cam_c"], st["room_lo"], st["room_hi"]
        objs, obj_info, cam_info = st["objects"], st["object_info"], st["camera"]
    else:
        cam_h = rng.uniform(1.0, 2.2)
        far = rng.uniform(30.0, 80.0) if family == "dolly" else rng.uniform(10.0, 30.0)
        half_w = rng.uniform(4.0, 15.0) if family != "dolly" else rng.uniform(5.0, 10.0)
        room_lo = np.array([-half_w, -rng.uniform(2.5, 8.0), -rng.uniform(8.0, 15.0)])
        room_hi = np.array([half_w, cam_h, far])
        cam_R, cam_c, cam_info = world_parts.camera(rng, family, tt, far, cam_h)
        lo, hi = cfg.num_objects
        n_obj = int(rng.integers(lo, hi + 1))
        n_people = n_animals = 0
        if family == "studio":
            n_obj = min(n_obj, int(rng.integers(1, 4)))             # a deforming blob and a few solids
            n_people, n_animals = int(rng.integers(1, 4)), int(rng.random() < 0.4)
        elif cfg.bodies and hi > 0 and rng.random() < 0.4:
            n_people, n_animals = int(rng.integers(1, 3)), int(rng.random() < 0.25)
        objs, obj_info = world_parts.solids(rng, (cam_R, cam_c), K, (H, W), room_lo, room_hi, n_obj, tt)
        if n_people + n_animals:
            b_objs, b_info = world_parts.room_bodies(rng, (cam_R, cam_c), K, (H, W), room_lo, room_hi,
                                                     n_people, n_animals, tt)
            objs, obj_info = objs + b_objs, obj_info + b_info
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
    info = {"family": family, "fov_deg": float(fov * 180 / np.pi), "fps": fps, "camera": cam_info,
            "objects": obj_info}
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
    check &= inside_image(np.where(check[..., None], uv, -1e9), world.height, world.width, far_edge=False)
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
        check = alive & inside_image(np.where(alive[..., None], uv, -1e9), H, W, far_edge=False)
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
    return project_points(xyz, world.K), xyz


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
    noise = cfg.tracker_noise.draw(noise_rng)                       # this scene's tracker
    hw = (world.height, world.width)
    q_rep_uv, q_rep_vis, q_swap = stick_to_neighbours(q_uv, q_vis, q_alive, q_first, s_uv, s_vis,
                                                      noise.swap_prob if noise.enabled else 0.0, noise_rng)
    qn = apply_tracker_noise(q_rep_uv, q_rep_vis, q_alive, q_first, noise, noise_rng, hw)
    sn = apply_tracker_noise(s_uv, s_vis, s_alive, s_start, noise, noise_rng, hw)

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
        "fps": info["fps"],
        "tracker_noise": noise.strengths() if noise.enabled else {},
        "query_swap_frame": q_swap,                  # (N,) frame a query's track sticks to another surface, -1 never
        "query_tracked_own": (q_swap < 0)[None] | (np.arange(T)[:, None] < q_swap[None]),   # (T, N)
    }
    scene = Scene(
        seed=int(seed), family=info["family"], K=world.K.copy(), height=world.height, width=world.width,
        query=_to_tracks(*qn), query_gt=_to_tracks(q_uv, q_vis, q_alive), query_first=q_first,
        query_depth=q_xyz[..., 2].astype(np.float32), query_xyz=q_xyz.astype(np.float32),
        support=_to_tracks(*sn), support_gt=_to_tracks(s_uv, s_vis, s_alive),
        support_depth=s_xyz[..., 2].astype(np.float32), meta=meta,
    )
    if cfg.frame_rates:
        scene.stamps_ns = scene.frame_stamps(rate_hz=info["fps"])
    if cfg.render:
        from seurat_ros.model.synth_render import render_scene
        scene.images, scene.depth, scene.mono_depth = render_scene(
            world, rngs["texture"], rngs["mono"], cfg.mono_depth_strength, progress=cfg.progress)
    return scene


def scene_world(seed: int, cfg: SceneConfig) -> World:
    """The world (geometry and motion) of `make_scene(seed, cfg)`: it is drawn first, from its
    own stream, so it is the same whatever is rendered."""
    validate_config(cfg)
    return build_world(seed, cfg, _rngs(seed)["geometry"])[0]


def scene_images(seed: int, cfg: SceneConfig, progress: bool = False) -> np.ndarray:
    """(T, H, W, 3) uint8: the images `make_scene(seed, cfg)` renders, without its depth maps."""
    from seurat_ros.model.synth_render import render_images

    return render_images(scene_world(seed, cfg), _rngs(seed)["texture"], progress)[0]


def surface_tracks(world: World, frame: int, uv: np.ndarray, both_ways: bool = False) -> TrueTracks:
    """Ground truth of the surface points seen at pixels uv (M, 2) at `frame` (the nearest
    surface along each pixel's ray), over all frames; each track starts at `frame` (with
    `both_ways`, at its first visible frame, which may come before)."""
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    seed_frame = np.full(uv.shape[0], int(frame), np.int64)
    _, obj, q = first_hit(world, seed_frame, pixel_rays(world, uv[None], frame=int(frame))[0])
    return _true_tracks(world, obj, q, seed_frame, first_visible=both_ways)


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
    ap = argparse.ArgumentParser(prog="python -m seurat_ros.model.synth", description="synthetic world tools")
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
