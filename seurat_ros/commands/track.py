"""`seurat track VIDEO_OR_BAG OUT`: query and supporting tracks from a video with the built-in
classical tracker (`seurat_ros.klt`), written as a contract bag (CONTRACT §1/§2).

OUT holds, per frame and all with the frame's stamp: `/image` (rgb8), `/camera_info`, `/tracks`,
`/support_tracks`, and `/depth` when the input bag has it. Video stamps come from the frame rate,
starting at `seurat_ros.video.VIDEO_EPOCH_NS`; bag stamps are the input images' stamps.
Then `seurat replay OUT RATIOS` gives depth ratios for the clip.
"""
from __future__ import annotations

import argparse
import math
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

import seurat_ros.msg_adapters as ma
from seurat_ros.errors import SeuratError
from seurat_ros.klt import SUPPORT_ID_BASE, FrameTracks, KLTTracker, to_gray
from seurat_ros.video import (
    DEFAULT_FOV_DEG, MAX_PIXELS, VideoReader, check_size, fov_intrinsics, load_camera_info_yaml, resize_rgb,
    resized_size, scale_intrinsics,
)

DEFAULT_FRAME_ID = "camera_optical_frame"
DEFAULT_QUERIES = 256
IMAGE_TYPE = "sensor_msgs/msg/Image"
INFO_TYPE = "sensor_msgs/msg/CameraInfo"
CLOUD_TYPE = "sensor_msgs/msg/PointCloud2"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("input", metavar="VIDEO_OR_BAG", help="a video file (anything OpenCV reads) or a bag with /image")
    p.add_argument("out", metavar="OUT", help="output bag (a .mcap file, or a rosbag2 directory)")
    q = p.add_mutually_exclusive_group()
    q.add_argument("--queries", type=int, default=None, metavar="N",
                   help=f"query tracks from N good features, kept ~N alive (default {DEFAULT_QUERIES})")
    q.add_argument("--grid", type=int, default=None, metavar="G", help="query tracks on a GxG grid instead")
    p.add_argument("--support-spacing", type=float, default=None, metavar="PX",
                   help="spacing of the dense supporting grid in pixels (default: long side / 80, within 8-12)")
    p.add_argument("--fov", type=float, default=None, metavar="DEGREES",
                   help=f"horizontal field of view when the input has no camera_info (default {DEFAULT_FOV_DEG:g})")
    p.add_argument("--camera-info", default=None, metavar="FILE.yaml",
                   help="intrinsics from a ROS camera_calibration YAML file")
    p.add_argument("--max-frames", type=int, default=None, metavar="N", help="stop after N frames")
    p.add_argument("--resize", type=int, default=None, metavar="W", help="resize frames so that the long side is W")
    p.add_argument("--frame-id", default=None, help=f"optical frame id (default: the bag's, else {DEFAULT_FRAME_ID})")
    p.add_argument("--image-topic", default="/image", help="image topic of an input bag (default /image)")
    p.add_argument("--camera-info-topic", default="/camera_info", help="camera info topic of an input bag")
    p.add_argument("--depth-topic", default="/depth", help="depth topic of an input bag, copied when present")
    p.add_argument("--fb-threshold", type=float, default=1.0, metavar="PX",
                   help="forward-backward error above which a point counts as occluded (default 1.0)")
    p.add_argument("--max-occluded", type=int, default=4, metavar="K",
                   help="frames a track may stay occluded before it ends (default 4)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


# ---- frame sources ----------------------------------------------------------------------------

@dataclass
class SourceFrame:
    """One input frame: stamp (ns), rgb (H, W, 3) uint8 at the output size, depth message or None."""

    stamp_ns: int
    rgb: np.ndarray
    depth: Any = None


@dataclass
class Source:
    """Frames plus what is known about the camera (K of the output size, None: unknown)."""

    frames: Iterator[SourceFrame]
    width: int
    height: int
    K: np.ndarray | None
    frame_id: str
    fps: float
    total: int | None
    kind: str
    native: tuple[int, int] = (0, 0)   # (width, height) before --resize


def is_bag(path: Path) -> bool:
    if path.is_dir():
        return (path / "metadata.yaml").is_file()
    if path.suffix == ".mcap":
        return True
    try:
        with open(path, "rb") as fh:
            return fh.read(8) == b"\x89MCAP0\r\n"
    except OSError:
        return False


def _resize_plan(width: int, height: int, long_side: int | None) -> tuple[tuple[int, int], float, float]:
    w2, h2 = resized_size(width, height, long_side)
    return (w2, h2), w2 / width, h2 / height


def video_source(path: Path, max_frames: int | None, long_side: int | None) -> Source:
    rd = VideoReader(path, max_frames)
    it = iter(rd)
    try:
        first = next(it)
    except StopIteration:  # pragma: no cover - VideoReader raises on zero frames
        raise SeuratError(f"{path}: no frames could be decoded") from None
    h, w = first.rgb.shape[:2]
    size, _, _ = _resize_plan(w, h, long_side)

    def frames() -> Iterator[SourceFrame]:
        yield SourceFrame(first.stamp_ns, resize_rgb(first.rgb, size))
        for f in it:
            yield SourceFrame(f.stamp_ns, resize_rgb(f.rgb, size))

    return Source(frames(), size[0], size[1], None, DEFAULT_FRAME_ID, rd.fps, rd.frame_count_hint, "video", (w, h))


def bag_source(path: Path, max_frames: int | None, long_side: int | None, image_topic: str,
               info_topic: str, depth_topic: str) -> Source:
    from seurat_ros.bagio import open_bag

    reader = open_bag(path)
    topics = reader.topics
    if image_topic not in topics:
        listed = ", ".join(sorted(topics)) or "none"
        reader.close()
        raise SeuratError(f"bag {path}: no image topic {image_topic} (has: {listed})")
    if topics[image_topic].msgtype != IMAGE_TYPE:
        reader.close()
        raise SeuratError(f"bag {path}: {image_topic} is {topics[image_topic].msgtype}, expected {IMAGE_TYPE}")
    if topics[image_topic].count == 0:
        reader.close()
        raise SeuratError(f"bag {path}: {image_topic} has no messages")
    infos: dict[int, Any] = {}
    if info_topic in topics:
        for _, _, msg in reader.messages([info_topic]):
            infos[ma.stamp_to_ns(msg.header.stamp)] = msg
    with_depth = depth_topic in topics and topics[depth_topic].msgtype == IMAGE_TYPE
    want = [image_topic] + ([depth_topic] if with_depth else [])
    it = reader.messages(want)

    def images() -> Iterator[tuple[int, np.ndarray, str, Any]]:
        """(stamp, rgb, frame_id, depth msg) in stamp order; depth paired by stamp."""
        pending_img: dict[int, tuple[np.ndarray, str]] = {}
        depth: dict[int, Any] = {}
        last = None
        n = 0
        for topic, _, msg in it:
            stamp = ma.stamp_to_ns(msg.header.stamp)
            if topic == depth_topic:
                depth[stamp] = msg
                continue
            try:
                rgb = ma.image_to_rgb(msg, max_pixels=MAX_PIXELS)
            except ma.MessageError as exc:
                raise SeuratError(f"bag {path}: {image_topic}: {exc}") from None
            if last is not None and stamp <= last:
                raise SeuratError(f"bag {path}: {image_topic} stamps are not increasing ({stamp} after {last})")
            last = stamp
            pending_img[stamp] = (rgb, str(msg.header.frame_id))
            # a frame is emitted once its depth arrived, or right away without depth
            for s in sorted(pending_img):
                if with_depth and s not in depth and len(pending_img) < 4:
                    break
                img, fid = pending_img.pop(s)
                yield s, img, fid, depth.pop(s, None)
                for old in [d for d in depth if d < s]:      # depth without an image: dropped
                    del depth[old]
                n += 1
                if max_frames is not None and n >= max_frames:
                    return
        for s in sorted(pending_img):
            img, fid = pending_img.pop(s)
            yield s, img, fid, depth.pop(s, None)
            n += 1
            if max_frames is not None and n >= max_frames:
                return

    gen = images()
    try:
        first = next(gen)
    except StopIteration:
        reader.close()
        raise SeuratError(f"bag {path}: {image_topic} has no messages") from None
    h, w = first[1].shape[:2]
    check_size(w, h, f"bag {path}")
    size, sx, sy = _resize_plan(w, h, long_side)
    K = None
    if infos:
        info = infos.get(first[0]) or infos[min(infos)]
        try:
            intr = ma.camera_info_to_intrinsics(info)
        except ma.MessageError as exc:
            reader.close()
            raise SeuratError(f"bag {path}: {info_topic}: {exc}") from None
        if (intr.width, intr.height) != (w, h):
            reader.close()
            raise SeuratError(f"bag {path}: {info_topic} describes {intr.width}x{intr.height} images, "
                              f"{image_topic} is {w}x{h}")
        K = scale_intrinsics(intr.K, sx, sy)

    def frames() -> Iterator[SourceFrame]:
        try:
            for stamp, rgb, _, dmsg in _chain(first, gen):
                if rgb.shape[:2] != (h, w):
                    raise SeuratError(f"bag {path}: image size changed from {w}x{h} to {rgb.shape[1]}x{rgb.shape[0]}")
                yield SourceFrame(stamp, resize_rgb(rgb, size), _resize_depth(dmsg, size, path, depth_topic))
        finally:
            reader.close()

    total = topics[image_topic].count
    total = min(total, max_frames) if max_frames else total
    fid = first[2] or DEFAULT_FRAME_ID
    return Source(frames(), size[0], size[1], K, fid, 30.0, total, "bag", (w, h))


def _chain(first, rest):
    yield first
    yield from rest


def _resize_depth(msg: Any, size: tuple[int, int], path: Path, topic: str) -> np.ndarray | None:
    """Depth message -> (h, w) float32 metres at the output size (nearest neighbour), or None."""
    if msg is None:
        return None
    try:
        d = ma.depth_image_to_metres(msg, max_pixels=MAX_PIXELS)
    except ma.MessageError as exc:
        raise SeuratError(f"bag {path}: {topic}: {exc}") from None
    if (d.shape[1], d.shape[0]) != size:
        d = cv2.resize(d, size, interpolation=cv2.INTER_NEAREST)
    return d


def resolve_intrinsics(src: Source, camera_info: str | None, fov: float | None) -> tuple[np.ndarray, str]:
    """K (3, 3) for the output size and where it came from."""
    if camera_info is not None:
        K, w, h = load_camera_info_yaml(camera_info)
        nw, nh = src.native
        if abs(w / h - nw / nh) > 0.01 * (nw / nh):
            raise SeuratError(f"{camera_info}: calibrated for {w}x{h}, the input is {nw}x{nh} (other aspect ratio)")
        return scale_intrinsics(K, src.width / w, src.height / h), f"{camera_info}"
    if src.K is not None:
        if fov is not None:
            print("seurat track: note: --fov ignored, the bag has camera_info")
        return src.K, "the bag's camera_info"
    deg = DEFAULT_FOV_DEG if fov is None else fov
    return fov_intrinsics(src.width, src.height, deg), f"a {deg:g} degree horizontal field of view"


# ---- tracking ---------------------------------------------------------------------------------

def default_support_spacing(width: int, height: int) -> float:
    return float(min(max(round(max(width, height) / 80), 8), 12))


def make_trackers(width: int, height: int, queries: int | None, grid: int | None, support_spacing: float | None,
                  fb_threshold: float, max_occluded: int) -> tuple[KLTTracker, KLTTracker]:
    from seurat_ros.klt import LKParams

    if queries is not None and not (1 <= queries <= 100_000):
        raise SeuratError(f"--queries {queries}: must be in 1..100000")
    if grid is not None and not (1 <= grid <= min(width, height) // 2):
        raise SeuratError(f"--grid {grid}: must be in 1..{min(width, height) // 2} for a {width}x{height} image")
    if not (fb_threshold > 0 and math.isfinite(fb_threshold)):
        raise SeuratError(f"--fb-threshold {fb_threshold}: must be positive")
    if not (0 <= max_occluded <= 1000):
        raise SeuratError(f"--max-occluded {max_occluded}: must be in 0..1000")
    spacing = default_support_spacing(width, height) if support_spacing is None else float(support_spacing)
    if not (2 <= spacing <= min(width, height)):
        raise SeuratError(f"--support-spacing {spacing:g}: must be in 2..{min(width, height)} pixels")
    params = LKParams(fb_thresh=float(fb_threshold))
    if grid is not None:
        q = KLTTracker(height, width, "grid", grid_shape=(grid, grid), params=params, max_occluded=max_occluded)
    else:
        n = DEFAULT_QUERIES if queries is None else queries
        min_dist = float(np.clip(0.5 * math.sqrt(width * height / n), 3.0, 24.0))
        q = KLTTracker(height, width, "features", count=n, min_distance=min_dist, params=params,
                       max_occluded=max_occluded)
    s = KLTTracker(height, width, "grid", spacing=spacing, params=params, max_occluded=max_occluded,
                   id_base=SUPPORT_ID_BASE)
    return q, s


def track_frames(frames: Iterator[SourceFrame], query: KLTTracker, support: KLTTracker
                 ) -> Iterator[tuple[SourceFrame, FrameTracks, FrameTracks]]:
    """Run both trackers over the frames; yields (frame, query tracks, support tracks) once final,
    in frame order (the trackers hold back `delay` frames)."""
    if query.delay != support.delay:
        raise ValueError("query and support trackers must have the same delay")
    held: deque[SourceFrame] = deque()
    for f in frames:
        held.append(f)
        gray = to_gray(f.rgb)
        for a, b in zip(query.step(gray), support.step(gray), strict=True):
            yield held.popleft(), a, b
    for a, b in zip(query.finish(), support.finish(), strict=True):
        yield held.popleft(), a, b


@dataclass
class TrackStats:
    frames: int = 0
    query_tracks: int = 0
    support_tracks: int = 0
    mean_queries: float = 0.0
    mean_support: float = 0.0
    visible_fraction: float = 0.0


def write_track_bag(out: Path, src: Source, K: np.ndarray, query: KLTTracker, support: KLTTracker,
                    frame_id: str, progress: bool = True) -> TrackStats:
    """Track every frame of `src` and write the contract bag OUT atomically."""
    from seurat_ros.bagio import BagWriter

    f = ma.ROSBAGS
    st = TrackStats()
    q_ids: set[int] = set()
    s_ids: set[int] = set()
    nq = ns = nvis = 0
    bar = tqdm(total=src.total, desc="track", unit="frame", disable=not progress)
    with BagWriter(out) as bag:
        bag.add_topic("/image", IMAGE_TYPE)
        bag.add_topic("/camera_info", INFO_TYPE)
        bag.add_topic("/tracks", CLOUD_TYPE)
        bag.add_topic("/support_tracks", CLOUD_TYPE)
        for frame, qt, spt in track_frames(src.frames, query, support):
            header = f.header(frame.stamp_ns, frame_id)
            t = frame.stamp_ns
            bag.write("/image", ma.make_image(f, header, frame.rgb, "rgb8"), t)
            bag.write("/camera_info", ma.make_camera_info(f, header, K, src.width, src.height), t)
            bag.write("/tracks", ma.make_tracks_cloud(f, header, qt.ids, qt.uv, qt.vis), t)
            bag.write("/support_tracks", ma.make_tracks_cloud(f, header, spt.ids, spt.uv, spt.vis), t)
            if frame.depth is not None:
                bag.write("/depth", ma.make_image(f, header, frame.depth, "32FC1"), t)
            st.frames += 1
            q_ids.update(qt.ids.tolist())
            s_ids.update(spt.ids.tolist())
            nq += len(qt.ids)
            ns += len(spt.ids)
            nvis += int(qt.vis.sum())
            bar.update(1)
            bar.set_postfix(queries=len(qt.ids), support=len(spt.ids))
        if st.frames == 0:
            raise SeuratError("the input has no frames")
    bar.close()
    st.query_tracks, st.support_tracks = len(q_ids), len(s_ids)
    st.mean_queries, st.mean_support = nq / st.frames, ns / st.frames
    st.visible_fraction = nvis / max(nq, 1)
    return st


def run(args: argparse.Namespace) -> int:
    path = Path(args.input)
    out = Path(args.out)
    if not path.exists():
        raise SeuratError(f"{path}: no such file or directory")
    if out.resolve() == path.resolve():
        raise SeuratError("OUT must differ from the input")
    if args.max_frames is not None and args.max_frames <= 0:
        raise SeuratError(f"--max-frames {args.max_frames}: must be positive")
    if is_bag(path):
        src = bag_source(path, args.max_frames, args.resize, args.image_topic, args.camera_info_topic,
                         args.depth_topic)
    else:
        src = video_source(path, args.max_frames, args.resize)
    K, k_from = resolve_intrinsics(src, args.camera_info, args.fov)
    query, support = make_trackers(src.width, src.height, args.queries, args.grid, args.support_spacing,
                                   args.fb_threshold, args.max_occluded)
    frame_id = args.frame_id or src.frame_id
    st = write_track_bag(out, src, K, query, support, frame_id, progress=not args.quiet)
    print(f"wrote {out}: {st.frames} frames {src.width}x{src.height}, {st.query_tracks} query tracks "
          f"(~{st.mean_queries:.0f} per frame, {100 * st.visible_fraction:.0f}% visible), "
          f"{st.support_tracks} supporting tracks (~{st.mean_support:.0f} per frame); "
          f"intrinsics from {k_from} (fx={K[0, 0]:.1f})")
    return 0
