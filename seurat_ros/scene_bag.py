"""`Scene` -> contract bag (`seurat synth`), and contract bags -> arrays (eval, plots, tests).

Contract bag (CONTRACT §2, docs/design.md): per frame, every message carries that frame's stamp
(also the log time) and the optical `frame_id`:

- `/camera_info`     intrinsics
- `/tracks`          query tracks alive at the frame and inside the image (tracker visibility)
- `/support_tracks`  dense supporting tracks, same rule and layout
- `/image`           rgb8 (when the scene has images)
- `/depth`           the depth source, registered to the image: by default 32FC1 metres of the
                     scene's `mono_depth` (a monocular network's estimate); `depth_kind="camera"`
                     a simulated depth camera (`seurat_ros.model.depth_sources`: small noise, no flicker,
                     holes); `depth_encoding="16UC1"` millimetres with 0 for holes (32FC1: NaN)
- `/gt/points`       every query track with t >= its first frame: true xyz and true visibility
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Iterable, Sequence

import numpy as np

import seurat_ros.msg_adapters as ma
from seurat_ros.model.geometry import frame_tracks
from seurat_ros.model.scene import Scene
from seurat_ros.errors import SeuratError

PC2 = "sensor_msgs/msg/PointCloud2"
IMG = "sensor_msgs/msg/Image"
CAMINFO = "sensor_msgs/msg/CameraInfo"
TOPIC_TYPES: dict[str, str] = {
    "/camera_info": CAMINFO, "/tracks": PC2, "/support_tracks": PC2, "/image": IMG, "/depth": IMG,
    "/gt/points": PC2,
}
CONTRACT_TOPICS = tuple(TOPIC_TYPES)
REQUIRED_TOPICS = ("/camera_info", "/tracks")
OUTPUT_TYPES: dict[str, str] = {"/depth_ratios": PC2, "/points": PC2}

#: largest cloud / image read from an untrusted bag
MAX_POINTS = 1_000_000
MAX_PIXELS = 4096 * 4096
#: largest dense (T, N) table built from a bag
MAX_DENSE = 200_000_000


# ------------------------------------------------------------------------------------- writing

def gt_frame(scene: Scene, t: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ids (n,), xyz (n, 3), vis (n,)) of every query track with t >= its first frame (truth)."""
    first = np.asarray(scene.query_first)
    keep = (first >= 0) & (first <= t)
    return scene.query.ids[keep], scene.query_xyz[t][keep], scene.query_gt.vis[t][keep]


def _check_scene(scene: Scene) -> None:
    T, N = scene.query.num_frames, scene.query.num_tracks
    checks = [
        ("query.uv", scene.query.uv.shape, (T, N, 2)), ("query.vis", scene.query.vis.shape, (T, N)),
        ("query.alive", scene.query.alive.shape, (T, N)), ("query_gt.vis", scene.query_gt.vis.shape, (T, N)),
        ("query_xyz", scene.query_xyz.shape, (T, N, 3)), ("query_first", np.shape(scene.query_first), (N,)),
        ("query.ids", scene.query.ids.shape, (N,)), ("K", np.shape(scene.K), (3, 3)),
    ]
    M = scene.support.num_tracks
    checks += [("support.uv", scene.support.uv.shape, (T, M, 2)), ("support.vis", scene.support.vis.shape, (T, M)),
               ("support.alive", scene.support.alive.shape, (T, M)), ("support.ids", scene.support.ids.shape, (M,))]
    hw = (T, scene.height, scene.width)
    if scene.images is not None:
        checks.append(("images", scene.images.shape, hw + (3,)))
    if scene.mono_depth is not None:
        checks.append(("mono_depth", scene.mono_depth.shape, hw))
    for name, got, want in checks:
        if tuple(got) != tuple(want):
            raise SeuratError(f"scene: {name} has shape {tuple(got)}, expected {tuple(want)}")
    stamps = scene.frame_stamps()
    if len(stamps) != T or (T > 1 and np.any(np.diff(stamps) <= 0)):
        raise SeuratError("scene: frame stamps must be T strictly increasing integers")


DEPTH_ENCODINGS = ("32FC1", "16UC1")


def write_scene_bag(scene: Scene, out: str | os.PathLike, *, frame_id: str = "camera_optical_frame",
                    with_images: bool = True, with_depth: bool = True, progress: bool = True,
                    depth_kind: str = "mono", depth_encoding: str = "32FC1") -> dict:
    """Write the contract bag of `scene` to `out` (a bag directory, or one file if it ends in .mcap).

    `/image` is written when `with_images` and the scene has images; `/depth` when `with_depth`
    and the scene has `mono_depth` (`depth_kind` "mono") or true depth maps ("camera": a
    simulated depth camera), in `depth_encoding` (32FC1 metres, NaN holes; 16UC1 millimetres,
    0 holes). Returns a summary dict (frames, topics, message counts).
    """
    from tqdm import tqdm

    from seurat_ros.bagio import BagWriter

    _check_scene(scene)
    if depth_encoding not in DEPTH_ENCODINGS:
        raise SeuratError(f"depth encoding {depth_encoding!r} is not one of {', '.join(DEPTH_ENCODINGS)}")
    depth_maps = None
    if with_depth:
        from seurat_ros.model.depth_sources import DEPTH_KINDS, scene_depth_source, to_16uc1

        if depth_kind not in DEPTH_KINDS:
            raise SeuratError(f"depth kind {depth_kind!r} is not one of {', '.join(DEPTH_KINDS)}")
        if (scene.mono_depth if depth_kind == "mono" else scene.depth) is not None:
            depth_maps = scene_depth_source(scene, depth_kind)
    f = ma.ROSBAGS
    T, H, W = scene.num_frames, int(scene.height), int(scene.width)
    stamps = scene.frame_stamps()
    topics = ["/camera_info", "/tracks", "/support_tracks"]
    if with_images and scene.images is not None:
        topics.append("/image")
    if depth_maps is not None:
        topics.append("/depth")
    topics.append("/gt/points")
    counts = {t: 0 for t in topics}
    n_tracks = n_support = 0
    with BagWriter(out) as w:
        for t in topics:
            w.add_topic(t, TOPIC_TYPES[t])
        for t in tqdm(range(T), desc="synth bag", unit="frame", disable=not progress, leave=False):
            stamp = int(stamps[t])
            h = f.header(stamp, frame_id)
            msgs = {"/camera_info": ma.make_camera_info(f, h, scene.K, W, H)}
            ids, uv, vis = frame_tracks(scene.query, t, H, W)
            n_tracks += ids.size
            msgs["/tracks"] = ma.make_tracks_cloud(f, h, ids, uv, vis)
            ids, uv, vis = frame_tracks(scene.support, t, H, W)
            n_support += ids.size
            msgs["/support_tracks"] = ma.make_tracks_cloud(f, h, ids, uv, vis)
            if "/image" in counts:
                msgs["/image"] = ma.make_image(f, h, scene.images[t], "rgb8")
            if "/depth" in counts:
                d = depth_maps[t]
                msgs["/depth"] = (ma.make_image(f, h, to_16uc1(d), "16UC1") if depth_encoding == "16UC1"
                                  else ma.make_image(f, h, d.astype(np.float32), "32FC1"))
            msgs["/gt/points"] = ma.make_points_cloud(f, h, *gt_frame(scene, t))
            for topic, msg in msgs.items():
                w.write(topic, msg, stamp)
                counts[topic] += 1
    return {"path": str(out), "frames": T, "height": H, "width": W, "queries": scene.query.num_tracks,
            "support": scene.support.num_tracks, "mean_tracks_per_frame": n_tracks / max(T, 1),
            "mean_support_per_frame": n_support / max(T, 1), "topics": counts,
            "depth": f"{depth_kind} {depth_encoding}" if depth_maps is not None else None,
            "stamps": (int(stamps[0]), int(stamps[-1])) if T else None}


# ------------------------------------------------------------------------------------- reading

@dataclass
class ContractFrame:
    """One frame of a contract bag; fields are None where the bag lacks the topic."""

    stamp_ns: int
    K: np.ndarray | None = None              # (3, 3) float64
    width: int | None = None
    height: int | None = None
    tracks: ma.TrackArrays | None = None     # ids (n,), uv (n, 2), vis (n,)
    support: ma.TrackArrays | None = None    # ids (m,), uv (m, 2), vis (m,)
    image: np.ndarray | None = None          # (H, W, 3) uint8 RGB
    depth: np.ndarray | None = None          # (H, W) float32 metres, NaN invalid
    gt_ids: np.ndarray | None = None         # (g,) uint32
    gt_xyz: np.ndarray | None = None         # (g, 3) float32 metres
    gt_vis: np.ndarray | None = None         # (g,) bool


@dataclass
class FrameSet:
    """Frames of a contract bag in stamp order."""

    path: str
    stamps: np.ndarray                       # (T,) int64
    frames: list[ContractFrame]
    topics: tuple[str, ...]                  # the topics read
    frame_id: str | None = None
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.frames)


def _stamped(path: str, bag, topic: str) -> Iterable[tuple[int, object]]:
    """(header stamp, msg) of a topic; stamps must be strictly increasing (no duplicates)."""
    prev: int | None = None
    for i, (_, _, msg) in enumerate(bag.messages([topic])):
        try:
            stamp = ma.stamp_to_ns(msg.header.stamp)
        except (ma.MessageError, AttributeError):
            raise SeuratError(f"{path} {topic} message {i}: no valid header.stamp") from None
        if prev is not None and stamp == prev:
            raise SeuratError(f"{path} {topic}: stamp {stamp} appears more than once (message {i})")
        if prev is not None and stamp < prev:
            raise SeuratError(f"{path} {topic}: stamp {stamp} of message {i} comes before {prev} (out of order)")
        prev = stamp
        yield stamp, msg


def _decode(path: str, topic: str, stamp: int, fn, msg):
    try:
        return fn(msg)
    except ma.MessageError as exc:
        raise SeuratError(f"{path} {topic} at stamp {stamp}: {exc}") from None
    except AttributeError as exc:
        raise SeuratError(f"{path} {topic} at stamp {stamp}: wrong message type ({exc})") from None


def _gt_cloud(msg) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    arr = ma.cloud_to_array(msg, ("x", "y", "z", "track_id", "visible"), max_points=MAX_POINTS)
    for name in ("x", "y", "z"):
        if arr.dtype[name].kind != "f" or arr.dtype[name].shape:
            raise ma.MessageError(f"PointCloud2: field '{name}' must be FLOAT32 or FLOAT64")
    for name in ("track_id", "visible"):
        if arr.dtype[name].kind not in "iub" or arr.dtype[name].shape:
            raise ma.MessageError(f"PointCloud2: field '{name}' must have an integer type")
    tid = arr["track_id"]
    if tid.size and tid.dtype.kind == "i" and int(tid.min()) < 0:
        raise ma.MessageError("PointCloud2: negative track_id")
    ids = tid.astype(np.uint32)
    if np.unique(ids).size != ids.size:
        raise ma.MessageError("PointCloud2: duplicate track_id")
    xyz = np.stack([arr["x"], arr["y"], arr["z"]], axis=1).astype(np.float32)
    return ids, xyz, arr["visible"] != 0


def read_contract_bag(path: str | os.PathLike, topics: Sequence[str] | None = None, *,
                      require: Sequence[str] = REQUIRED_TOPICS, strict: bool = True) -> FrameSet:
    """Read a contract bag into frames grouped by `header.stamp`.

    `topics`: the topics to read (default: every contract topic the bag has); `require`: topics
    that must exist. Each topic's stamps must be strictly increasing; with `strict`, every topic
    read must have exactly the same stamps (a frame missing on one topic is an error naming it).
    """
    from seurat_ros.bagio import open_bag

    path = str(path)
    with open_bag(path) as bag:
        bag.require(require)
        have = bag.topics
        sel = [t for t in (CONTRACT_TOPICS if topics is None else topics) if t in have or topics is not None]
        bag.require(sel)
        for t in sel:
            want = TOPIC_TYPES.get(t)
            if want and have[t].msgtype != want:
                raise SeuratError(f"{path}: {t} has type {have[t].msgtype}, expected {want}")
        per_topic: dict[str, dict[int, object]] = {}
        frame_ids: set[str] = set()
        for t in sel:
            decoded: dict[int, object] = {}
            for stamp, msg in _stamped(path, bag, t):
                frame_ids.add(str(getattr(msg.header, "frame_id", "")))
                decoded[stamp] = _decode(path, t, stamp, _DECODERS[t], msg)
            per_topic[t] = decoded
    all_stamps = sorted(set().union(*[set(d) for d in per_topic.values()])) if per_topic else []
    if strict:
        for t, d in per_topic.items():
            if len(d) != len(all_stamps):
                missing = next(s for s in all_stamps if s not in d)
                other = next(o for o, od in per_topic.items() if missing in od)
                raise SeuratError(f"{path}: stamps differ across topics: {missing} is on {other} but not on {t}")
    frames = []
    for s in all_stamps:
        fr = ContractFrame(stamp_ns=s)
        for t, d in per_topic.items():
            if s in d:
                _ASSIGN[t](fr, d[s])
        frames.append(fr)
    return FrameSet(path=path, stamps=np.asarray(all_stamps, dtype=np.int64), frames=frames, topics=tuple(sel),
                    frame_id=next(iter(frame_ids)) if len(frame_ids) == 1 else None)


def _intr(msg):
    return ma.camera_info_to_intrinsics(msg)


def _set_intr(fr: ContractFrame, intr: ma.Intrinsics) -> None:
    fr.K, fr.width, fr.height = intr.K, intr.width, intr.height


def _set_gt(fr: ContractFrame, v) -> None:
    fr.gt_ids, fr.gt_xyz, fr.gt_vis = v


_DECODERS = {
    "/camera_info": _intr,
    "/tracks": lambda m: ma.read_tracks(m, max_points=MAX_POINTS),
    "/support_tracks": lambda m: ma.read_tracks(m, max_points=MAX_POINTS),
    "/image": lambda m: ma.image_to_rgb(m, max_pixels=MAX_PIXELS),
    "/depth": lambda m: ma.depth_image_to_metres(m, max_pixels=MAX_PIXELS),
    "/gt/points": _gt_cloud,
}
_ASSIGN = {
    "/camera_info": _set_intr,
    "/tracks": lambda fr, v: setattr(fr, "tracks", v),
    "/support_tracks": lambda fr, v: setattr(fr, "support", v),
    "/image": lambda fr, v: setattr(fr, "image", v),
    "/depth": lambda fr, v: setattr(fr, "depth", v),
    "/gt/points": _set_gt,
}


# ------------------------------------------------------------------------- dense tables for eval

@dataclass
class GroundTruth:
    stamps: np.ndarray   # (T,) int64
    ids: np.ndarray      # (N,) uint32, sorted
    xyz: np.ndarray      # (T, N, 3) float32 metres, NaN where the track is absent from the frame
    vis: np.ndarray      # (T, N) bool
    K: np.ndarray        # (3, 3) float64


@dataclass
class Predictions:
    stamps: np.ndarray        # (T,) int64, the stamps of /depth_ratios
    ids: np.ndarray           # (N,) uint32, sorted
    uv: np.ndarray            # (T, N, 2) float32, NaN where absent
    ratio: np.ndarray         # (T, N) float32, NaN where absent
    visible: np.ndarray       # (T, N) bool
    xyz: np.ndarray | None    # (T, N, 3) float32 from /points (NaN where absent), None without /points


def _union_ids(per_frame: Sequence[np.ndarray]) -> np.ndarray:
    if not per_frame:
        return np.zeros(0, np.uint32)
    return np.unique(np.concatenate([np.asarray(i, np.uint32) for i in per_frame]))


def _dense(stamps: np.ndarray, ids: np.ndarray, rows: dict[int, tuple[np.ndarray, np.ndarray]], width: int,
           fill: float = np.nan) -> np.ndarray:
    """(T, N, width) table from {stamp: (ids (n,), values (n, width))}."""
    T, N = len(stamps), len(ids)
    if T * N * max(width, 1) > MAX_DENSE:
        raise SeuratError(f"{T} frames x {N} tracks is too large to tabulate")
    out = np.full((T, N, width), fill, dtype=np.float32)
    index = {int(s): i for i, s in enumerate(stamps)}
    for s, (fid, vals) in rows.items():
        out[index[s], np.searchsorted(ids, fid)] = vals.reshape(len(fid), width)
    return out


def read_gt(path: str | os.PathLike, gt_topic: str = "/gt/points",
            camera_info_topic: str = "/camera_info") -> GroundTruth:
    """Dense ground truth of a contract bag, aligned on track ids (sorted)."""
    from seurat_ros.bagio import open_bag

    path = str(path)
    with open_bag(path) as bag:
        bag.require([gt_topic, camera_info_topic])
        K = None
        for stamp, msg in _stamped(path, bag, camera_info_topic):
            K = _decode(path, camera_info_topic, stamp, _intr, msg).K
            break
        if K is None:
            raise SeuratError(f"{path}: {camera_info_topic} holds no messages")
        rows = {s: _decode(path, gt_topic, s, _gt_cloud, m) for s, m in _stamped(path, bag, gt_topic)}
    stamps = np.asarray(sorted(rows), dtype=np.int64)
    ids = _union_ids([r[0] for r in rows.values()])
    xyz = _dense(stamps, ids, {s: (r[0], r[1]) for s, r in rows.items()}, 3)
    vis = _dense(stamps, ids, {s: (r[0], r[2].astype(np.float32)) for s, r in rows.items()}, 1, 0.0)[..., 0] > 0
    return GroundTruth(stamps=stamps, ids=ids, xyz=xyz, vis=vis, K=K)


def _ratio_cloud(msg) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    arr = ma.cloud_to_array(msg, ("track_id", "u", "v", "ratio", "visible"), max_points=MAX_POINTS)
    if arr.dtype["ratio"].kind != "f" or arr.dtype["ratio"].shape:
        raise ma.MessageError("PointCloud2: field 'ratio' must be FLOAT32 or FLOAT64")
    tr = ma.read_tracks(msg, max_points=MAX_POINTS)
    return tr.ids, tr.uv, arr["ratio"].astype(np.float32), tr.vis


def read_predictions(path: str | os.PathLike, ratios_topic: str = "/depth_ratios",
                     points_topic: str = "/points") -> Predictions:
    """Dense predictions of a replay bag (`/depth_ratios`, and `/points` when present), aligned on ids."""
    from seurat_ros.bagio import open_bag

    path = str(path)
    with open_bag(path) as bag:
        bag.require([ratios_topic])
        rat = {s: _decode(path, ratios_topic, s, _ratio_cloud, m) for s, m in _stamped(path, bag, ratios_topic)}
        pts = None
        if points_topic in bag.topics:
            pts = {s: _decode(path, points_topic, s, _gt_cloud, m) for s, m in _stamped(path, bag, points_topic)}
    stamps = np.asarray(sorted(rat), dtype=np.int64)
    if pts is not None:
        extra = sorted(set(pts) - set(rat))
        if extra:
            raise SeuratError(f"{path}: {points_topic} has stamp {extra[0]} that {ratios_topic} lacks")
    ids = _union_ids([r[0] for r in rat.values()] + ([r[0] for r in pts.values()] if pts else []))
    uv = _dense(stamps, ids, {s: (r[0], r[1]) for s, r in rat.items()}, 2)
    ratio = _dense(stamps, ids, {s: (r[0], r[2]) for s, r in rat.items()}, 1)[..., 0]
    visible = _dense(stamps, ids, {s: (r[0], r[3].astype(np.float32)) for s, r in rat.items()}, 1, 0.0)[..., 0] > 0
    xyz = None if pts is None else _dense(stamps, ids, {s: (r[0], r[1]) for s, r in pts.items()}, 3)
    return Predictions(stamps=stamps, ids=ids, uv=uv, ratio=ratio, visible=visible, xyz=xyz)


def scene_summary(summary: dict) -> str:
    """One line describing a written bag."""
    topics = ", ".join(summary["topics"])
    return (f"{summary['frames']} frames {summary['width']}x{summary['height']}, {summary['queries']} query tracks "
            f"(~{summary['mean_tracks_per_frame']:.0f}/frame), {summary['support']} supporting tracks "
            f"(~{summary['mean_support_per_frame']:.0f}/frame); topics {topics}")


__all__ = ["write_scene_bag", "read_contract_bag", "read_gt", "read_predictions", "FrameSet", "ContractFrame",
           "GroundTruth", "Predictions", "frame_tracks", "gt_frame", "CONTRACT_TOPICS", "TOPIC_TYPES",
           "OUTPUT_TYPES", "REQUIRED_TOPICS", "scene_summary"]
