"""Analytic geometry of the synthetic world: poses, ray casting against boxes, ellipsoids
(spheres and deforming ellipsoids), capped cylinders and the enclosing room.

World frame: x right, y down, z forward (the optical frame of an un-rotated camera), metres.
A ray is `X(s) = c + s * D`; for rays built from pixels `D = R_wc K^-1 [u, v, 1]`, so `s` is the
camera depth z of the hit. For visibility rays `D = X_point - c`, so the point itself is at s = 1.

Every object is one convex solid with a pose per frame: rotation `R` (object-to-world), centre
`p` and per-axis size `size` (box: half extents; ellipsoid: semi-axes; cylinder: (r, h, r) with
the axis along local y). A surface point is stored as `q = p_local / size` (unit coordinates), so
the same `q` follows a deforming ellipsoid whose semi-axes change with time.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from seurat_ros.model.geometry import project_points

KIND_ELLIPSOID = 0   # spheres (constant axes) and non-rigid deforming ellipsoids
KIND_BOX = 1
KIND_CYLINDER = 2
KIND_NAMES = {KIND_ELLIPSOID: "ellipsoid", KIND_BOX: "box", KIND_CYLINDER: "cylinder"}

ROOM = -1            # object index of the background (the room's floor, walls, ceiling)
EPS_S = 1e-6         # rays ignore hits closer than this (in units of s)


@dataclass
class World:
    """Everything that moves, sampled at the T frames of a scene."""

    K: np.ndarray            # (3, 3) float64 intrinsics
    height: int
    width: int
    cam_R: np.ndarray        # (T, 3, 3) camera-to-world rotation (columns: camera x, y, z in world)
    cam_c: np.ndarray        # (T, 3) camera centre in world
    room_lo: np.ndarray      # (3,) room box minimum corner (x, y=ceiling, z=behind)
    room_hi: np.ndarray      # (3,) room box maximum corner (x, y=floor, z=far wall)
    obj_kind: np.ndarray     # (O,) int
    obj_R: np.ndarray        # (T, O, 3, 3) object-to-world rotation
    obj_p: np.ndarray        # (T, O, 3) object centre
    obj_size: np.ndarray     # (T, O, 3) half extents / semi-axes / (r, h, r)
    obj_radius: np.ndarray   # (O,) bounding-sphere radius over all frames
    obj_rigid: np.ndarray    # (O,) bool, False for the deforming ellipsoids

    def __post_init__(self) -> None:
        self.K_inv = np.linalg.inv(self.K)
        # world -> unit-local affine per (frame, object): x_unit = A x + b
        inv_size = 1.0 / self.obj_size                                   # (T, O, 3)
        self._A = np.swapaxes(self.obj_R, -1, -2) * inv_size[..., :, None]   # (T, O, 3, 3)
        self._b = -np.einsum("toij,toj->toi", self._A, self.obj_p)           # (T, O, 3)

    @property
    def num_frames(self) -> int:
        return int(self.cam_c.shape[0])

    @property
    def num_objects(self) -> int:
        return int(self.obj_kind.shape[0])


# ----------------------------------------------------------------------------------- rotations
def rotvec_to_matrix(rv: np.ndarray) -> np.ndarray:
    """Rodrigues: (..., 3) axis-angle -> (..., 3, 3) rotation matrices."""
    rv = np.asarray(rv, dtype=np.float64)
    theta = np.linalg.norm(rv, axis=-1, keepdims=True)                  # (..., 1)
    axis = np.where(theta > 1e-12, rv / np.maximum(theta, 1e-12), 0.0)  # (..., 3)
    x, y, z = axis[..., 0], axis[..., 1], axis[..., 2]
    zero = np.zeros_like(x)
    kx = np.stack([np.stack([zero, -z, y], -1), np.stack([z, zero, -x], -1),
                   np.stack([-y, x, zero], -1)], -2)                    # (..., 3, 3)
    th = theta[..., None]
    eye = np.broadcast_to(np.eye(3), kx.shape)
    return eye + np.sin(th) * kx + (1.0 - np.cos(th)) * (kx @ kx)


def look_at(c: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(..., 3) centres and targets -> (..., 3, 3) camera-to-world rotation, camera y near world +y."""
    z = target - c
    z = z / np.linalg.norm(z, axis=-1, keepdims=True)
    down = np.broadcast_to(np.array([0.0, 1.0, 0.0]), z.shape)
    x = np.cross(down, z)
    x = x / np.linalg.norm(x, axis=-1, keepdims=True)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=-1)


# ----------------------------------------------------------------------------------- points
def object_points(world: World, obj: np.ndarray, q: np.ndarray) -> np.ndarray:
    """World positions of surface points at every frame.

    obj (M,) int object index (ROOM for the background), q (M, 3) unit coordinates
    (for ROOM: world coordinates). Returns (T, M, 3).
    """
    T = world.num_frames
    out = np.empty((T, obj.shape[0], 3), dtype=np.float64)
    room = obj == ROOM
    out[:, room] = q[room][None]
    for o in np.unique(obj[~room]):
        sel = obj == o
        local = world.obj_size[:, o, None, :] * q[sel][None]             # (T, m, 3)
        out[:, sel] = local @ np.swapaxes(world.obj_R[:, o], -1, -2) + world.obj_p[:, o, None, :]
    return out


def object_normals(world: World, obj: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Outward world normals (unnormalised) of surface points at every frame: (T, M, 3).

    For ROOM points the normal is zero (the room is seen from inside: never back-facing).
    """
    T = world.num_frames
    out = np.zeros((T, obj.shape[0], 3), dtype=np.float64)
    for o in np.unique(obj[obj != ROOM]):
        sel = obj == o
        qs = q[sel]                                                      # (m, 3)
        kind = int(world.obj_kind[o])
        if kind == KIND_ELLIPSOID:
            n_local = qs[None] / world.obj_size[:, o, None, :]           # (T, m, 3)
        elif kind == KIND_BOX:
            ax = np.argmax(np.abs(qs), axis=1)
            n = np.zeros_like(qs)
            n[np.arange(qs.shape[0]), ax] = np.sign(qs[np.arange(qs.shape[0]), ax])
            n_local = np.broadcast_to(n, (T,) + n.shape)
        else:
            cap = np.abs(qs[:, 1]) > 1.0 - 1e-6
            n = np.where(cap[:, None], np.stack([0 * qs[:, 0], np.sign(qs[:, 1]), 0 * qs[:, 0]], -1),
                         qs * np.array([1.0, 0.0, 1.0]))
            n_local = np.broadcast_to(n, (T,) + n.shape)
        out[:, sel] = n_local @ np.swapaxes(world.obj_R[:, o], -1, -2)
    return out


def project(world: World, X: np.ndarray, t_idx: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """World points -> (uv, camera-frame xyz).

    X (T, M, 3) frame-major (t_idx None) or (R, 3) with per-point frames t_idx (R,).
    Returns uv (..., 2) pixels and xyz (..., 3) in the optical frame.
    """
    if t_idx is None:
        xyz = (X - world.cam_c[:, None, :]) @ world.cam_R                 # (T, M, 3)
    else:
        xyz = np.einsum("rj,rji->ri", X - world.cam_c[t_idx], world.cam_R[t_idx])
    return project_points(xyz, world.K), xyz


def pixel_rays(world: World, uv: np.ndarray, t_idx: np.ndarray | None = None, frame: int | None = None
               ) -> np.ndarray:
    """Pixels -> world ray directions with unit camera z, so that s = depth.

    uv (T, R, 2) frame-major, or (R, 2) with per-ray frames t_idx (R,), or (1, R, 2) all at
    `frame`. Returns (..., 3)."""
    Kinv = world.K_inv
    d_cam = uv @ Kinv[:, :2].T + Kinv[:, 2]                              # (..., 3), z = 1
    if frame is not None:
        return d_cam @ world.cam_R[frame].T
    if t_idx is None:
        return d_cam @ np.swapaxes(world.cam_R, -1, -2)                  # (T, R, 3)
    return np.einsum("rij,rj->ri", world.cam_R[t_idx], d_cam)


# ----------------------------------------------------------------------------------- ray casting
def cull(c: np.ndarray, D: np.ndarray, P: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """Conservative ray / bounding-sphere test.

    c (F, 3) ray origins per frame, D (F, R, 3) directions, P (F, O, 3) sphere centres,
    radius (O,). Returns (F, R, O) bool: the ray may hit the object at s > 0.
    """
    w = P - c[:, None, :]                                                # (F, O, 3)
    wd = D @ np.swapaxes(w, -1, -2)                                      # (F, R, O)
    dd = np.einsum("frk,frk->fr", D, D)[..., None]                       # (F, R, 1)
    ww = np.einsum("fok,fok->fo", w, w)[:, None, :]                      # (F, 1, O)
    r2 = (radius * radius)[None, None, :]
    inside = ww <= r2
    return inside | ((wd > 0) & (wd * wd >= (ww - r2) * dd))


def _ellipsoid_s(o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Unit-sphere entry parameter for local rays already divided by the semi-axes: (P,)."""
    a = np.einsum("pk,pk->p", d, d)
    b = np.einsum("pk,pk->p", o, d)
    cc = np.einsum("pk,pk->p", o, o) - 1.0
    disc = b * b - a * cc
    sq = np.sqrt(np.maximum(disc, 0.0))
    s0 = (-b - sq) / a
    s1 = (-b + sq) / a
    s = np.where(s0 > EPS_S, s0, np.where(s1 > EPS_S, s1, np.inf))
    return np.where(disc >= 0.0, s, np.inf)


def _box_s(o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Slab entry parameter of local rays into the unit cube [-1, 1]^3: (P,)."""
    inv = 1.0 / np.where(d == 0.0, 1e-300, d)
    t1 = (-1.0 - o) * inv
    t2 = (1.0 - o) * inv
    tmin = np.minimum(t1, t2).max(axis=1)
    tmax = np.maximum(t1, t2).min(axis=1)
    s = np.where(tmin > EPS_S, tmin, np.where(tmax > EPS_S, tmax, np.inf))
    return np.where(tmax >= tmin, s, np.inf)


def _cylinder_s(o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Entry parameter of local rays into the unit capped cylinder (axis y, radius 1, |y| <= 1)."""
    r = h = 1.0
    a = d[:, 0] ** 2 + d[:, 2] ** 2
    b = o[:, 0] * d[:, 0] + o[:, 2] * d[:, 2]
    cc = o[:, 0] ** 2 + o[:, 2] ** 2 - r * r
    disc = b * b - a * cc
    sq = np.sqrt(np.maximum(disc, 0.0))
    best = np.full(o.shape[0], np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for s in ((-b - sq) / a, (-b + sq) / a):
            y = o[:, 1] + s * d[:, 1]
            ok = (disc >= 0.0) & (a > 1e-18) & (s > EPS_S) & (np.abs(y) <= h)
            best = np.where(ok & (s < best), s, best)
        for sign in (-1.0, 1.0):
            s = (sign * h - o[:, 1]) / d[:, 1]
            x = o[:, 0] + s * d[:, 0]
            z = o[:, 2] + s * d[:, 2]
            ok = (s > EPS_S) & (x * x + z * z <= r * r)
            best = np.where(ok & (s < best), s, best)
    return best


def intersect_pairs(world: World, f: np.ndarray, o: np.ndarray, c: np.ndarray, D: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Exact entry parameter of P (ray, object) pairs.

    f (P,) frame, o (P,) object, c (P, 3) origins, D (P, 3) directions.
    Returns s (P,) (inf = miss) and the local hit point in unit coordinates q (P, 3).
    """
    A = world._A[f, o]                                                   # (P, 3, 3)
    ol = np.einsum("pij,pj->pi", A, c) + world._b[f, o]                  # (P, 3) unit coords
    dl = np.einsum("pij,pj->pi", A, D)
    kind = world.obj_kind[o]
    s = np.empty(f.shape[0])
    for k, fn in ((KIND_ELLIPSOID, _ellipsoid_s), (KIND_BOX, _box_s), (KIND_CYLINDER, _cylinder_s)):
        m = kind == k
        if m.all():
            s = fn(ol, dl)
            break
        if m.any():
            s[m] = fn(ol[m], dl[m])
    with np.errstate(invalid="ignore"):
        q = ol + np.where(np.isfinite(s), s, 0.0)[:, None] * dl
    return s, q


def room_exit(world: World, c: np.ndarray, D: np.ndarray, with_axis: bool = True
              ) -> tuple[np.ndarray, np.ndarray | None]:
    """Where rays from inside leave the room box. c (..., 3), D (..., 3) -> s (...), axis (...) int."""
    inv = 1.0 / np.where(D == 0.0, 1e-300, D)
    t = np.maximum((world.room_lo - c) * inv, (world.room_hi - c) * inv)  # (..., 3)
    if not with_axis:
        return t.min(-1), None
    axis = np.argmin(t, axis=-1)
    return np.take_along_axis(t, axis[..., None], -1)[..., 0], axis


def first_hit(world: World, t_idx: np.ndarray, D: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest surface along R pixel rays (s = depth).

    t_idx (R,) frames, D (R, 3) ray directions from the camera centres. Returns s (R,),
    obj (R,) object index or ROOM, q (R, 3): unit coordinates (objects) or world point (ROOM).
    """
    c = world.cam_c[t_idx]                                               # (R, 3)
    cand = cull(c, D[:, None, :], world.obj_p[t_idx], world.obj_radius)[:, 0, :]  # (R, O)
    s_room, _ = room_exit(world, c, D, with_axis=False)
    best_s = s_room.copy()
    best_o = np.full(t_idx.shape[0], ROOM, dtype=np.int64)
    best_q = c + s_room[:, None] * D
    ri, oi = np.nonzero(cand)
    if ri.size:
        s, q = intersect_pairs(world, t_idx[ri], oi, c[ri], D[ri])
        order = np.lexsort((s, ri))
        ri_s, s_s = ri[order], s[order]
        first = np.ones(ri_s.shape[0], dtype=bool)
        first[1:] = ri_s[1:] != ri_s[:-1]
        sel = order[first]
        closer = s[sel] < best_s[ri[sel]]
        sel = sel[closer]
        best_s[ri[sel]] = s[sel]
        best_o[ri[sel]] = oi[sel]
        best_q[ri[sel]] = q[sel]
    return best_s, best_o, best_q


def occluded(world: World, X: np.ndarray, check: np.ndarray, tol: float = 1e-4,
             own: np.ndarray | None = None, q: np.ndarray | None = None) -> np.ndarray:
    """Depth test of surface points against every solid and the room.

    X (T, M, 3) world points, check (T, M) bool which entries to test. Returns (T, M) bool:
    something (another object, the point's own object's front side, or a wall) lies on the
    segment camera -> point before it. Entries not checked are False. With own (M,) object
    index and q (M, 3) unit coordinates, self-occlusion of the (convex) own object is decided
    by its normal instead of a ray test (same answer, cheaper).
    """
    return occluded_frame_major(world, np.arange(X.shape[0]), X, check, tol, own, q)


def occluded_frame_major(world: World, frames: np.ndarray, X: np.ndarray, check: np.ndarray,
                         tol: float = 1e-4, own: np.ndarray | None = None, q: np.ndarray | None = None
                         ) -> np.ndarray:
    """occluded() for frames `frames` (F,) (consecutive) with X (F, M, 3), check (F, M)."""
    c = world.cam_c[frames]                                              # (F, 3)
    D = X - c[:, None, :]
    s_room, _ = room_exit(world, c[:, None, :], D, with_axis=False)
    out = s_room < 1.0 - tol
    if world.num_objects and check.any():
        cand = cull(c, D, world.obj_p[frames], world.obj_radius) & check[..., None]
        if own is not None:
            on_obj = own != ROOM
            if on_obj.any():
                m_idx = np.nonzero(on_obj)[0]
                cand[:, m_idx, own[m_idx]] = False
                n = object_normals(world, own[m_idx], q[m_idx])[frames]      # (F, m, 3)
                out[:, m_idx] |= np.einsum("fmk,fmk->fm", n, D[:, m_idx]) >= 0.0
        fi, mi, oi = np.nonzero(cand)
        if fi.size:
            s, _ = intersect_pairs(world, frames[fi], oi, c[fi], D[fi, mi])
            hit = s < 1.0 - tol
            out[fi[hit], mi[hit]] = True
    return out & check
