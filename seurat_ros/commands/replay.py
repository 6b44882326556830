"""`seurat replay IN OUT` (CONTRACT §3): the lifter's pipeline over a bag, exactly as the live node.

The bag's messages go, in recorded order, through the same `LifterPipeline` the node uses, in
blocking mode (no frame is dropped, so the result equals the node's whenever the node keeps up)
and inline (each frame is processed as it is read: reading the bag and the model's threads do
not compete for the CPU's cores).
OUT gets `/depth_ratios` and `/points` with the input stamps (as header stamps and log times).
"""
from __future__ import annotations

import argparse
import sys
import threading
import time
from pathlib import Path
from typing import Any

from seurat_ros.errors import SeuratError
from seurat_ros.node import DEFAULT_ITERATIONS, DEFAULT_SUPPORT_GRID, PRECISION_CHOICES

#: pipeline input -> (option, default bag topic, required)
INPUTS: dict[str, tuple[str, str, bool]] = {
    "tracks": ("--tracks-topic", "/tracks", True),
    "camera_info": ("--camera-info-topic", "/camera_info", True),
    "support_tracks": ("--support-tracks-topic", "/support_tracks", False),
    "image": ("--image-topic", "/image", False),
    "depth": ("--depth-topic", "/depth", False),
}
OUT_RATIOS, OUT_POINTS = "/depth_ratios", "/points"
CLOUD = "sensor_msgs/msg/PointCloud2"
#: pipeline input -> the message type its bag topic must have
INPUT_TYPES: dict[str, str] = {"tracks": CLOUD, "camera_info": "sensor_msgs/msg/CameraInfo",
                               "support_tracks": CLOUD, "image": "sensor_msgs/msg/Image",
                               "depth": "sensor_msgs/msg/Image"}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("input", metavar="IN", help="input bag (rosbag2 directory or .mcap file)")
    p.add_argument("output", metavar="OUT", help="output bag (OUT.mcap: single file; otherwise a rosbag2 directory)")
    p.add_argument("--window", type=int, default=8, help="frames per sliding window (default 8)")
    p.add_argument("--stride", type=int, default=4, help="frames between window starts (default 4)")
    p.add_argument("--checkpoint", default=None, help="model checkpoint (default: the shipped weights)")
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda"), help="torch device (default cpu)")
    p.add_argument("--precision", default="auto", choices=PRECISION_CHOICES,
                   help="model arithmetic, as the node's `precision` parameter: auto (bfloat16 weights on a CPU "
                        "with AMX/AVX512-BF16, else float32), fp32, bf16 (autocast), bf16_weights (default auto)")
    p.add_argument("--iterations", type=int, default=DEFAULT_ITERATIONS,
                   help="refinement iterations at inference, as the node's `iterations` parameter; 0: the "
                        f"checkpoint's own (default {DEFAULT_ITERATIONS})")
    p.add_argument("--symmetric", action="store_true",
                   help="as the node's `symmetric` parameter: also run every window time-reversed and average "
                        "(more accurate on near-static cameras, twice the model time)")
    p.add_argument("--support-grid", type=int, default=DEFAULT_SUPPORT_GRID,
                   help=f"supporting grid size, as the node's `support_grid` parameter (default {DEFAULT_SUPPORT_GRID})")
    p.add_argument("--metric", default="causal", choices=("causal", "causal_median", "offline", "none"),
                   help="metric depth from /depth: causal (the node's: ratios fused frame by frame with the depth "
                        "source; default), causal_median (median scale of the run so far), offline (the paper's "
                        "piecewise median over whole visible runs; holds every frame to the end) or none")
    p.add_argument("--depth-source", default="mono", choices=("mono", "camera"),
                   help="kind of /depth, as the node's `depth_source` parameter (default mono)")
    p.add_argument("--depth-noise", type=float, default=0.0,
                   help="as the node's `depth_noise` parameter (0: the --depth-source preset's)")
    p.add_argument("--ratio-noise", type=float, default=0.0,
                   help="as the node's `ratio_noise` parameter (0: the preset's)")
    p.add_argument("--max-tracks", type=int, default=4096, help="query tracks per frame (default 4096)")
    p.add_argument("--sync-slop", type=float, default=0.0, metavar="SECONDS",
                   help="as the node's `sync_slop` parameter: depth and image are matched to a frame within "
                        "this many seconds (default 0: exact stamps)")
    p.add_argument("--no-image-support", action="store_true",
                   help="do not track a supporting grid on the image when support tracks are absent")
    p.add_argument("--intrinsics", default="p", choices=("p", "k"),
                   help="fx, fy, cx, cy from camera_info's p (default; k where p is all zero) or k, "
                        "as the node's `intrinsics` parameter")
    p.add_argument("--no-strict-frame-id", action="store_true",
                   help="use a depth / image whose frame_id differs from camera_info's (counted) instead of "
                        "ignoring it, as the node's strict_frame_id:=false")
    for name, (opt, default, required) in INPUTS.items():
        p.add_argument(opt, default=default, metavar="NAME",
                       help=f"{'required' if required else 'optional'} input topic of `{name}` (default {default})")
    p.add_argument("--threads", type=int, default=0,
                   help="torch CPU threads (default 0: torch's default; 1 is best on a busy machine)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _pipeline_config(args: argparse.Namespace) -> Any:
    from seurat_ros.pipeline import PipelineConfig

    cfg = PipelineConfig(window=args.window, stride=args.stride, support_grid=args.support_grid,
                         max_tracks=args.max_tracks, use_image_support=not args.no_image_support, blocking=True,
                         inline=True, sync_slop=float(getattr(args, "sync_slop", 0.0)), intrinsics=args.intrinsics,
                         strict_frame_id=not args.no_strict_frame_id)
    try:
        cfg.validate()
    except ValueError as exc:
        raise SeuratError(str(exc)) from None
    return cfg


def set_threads(n: int) -> None:
    """torch intra-op CPU threads (0: leave torch's default)."""
    if n < 0:
        raise SeuratError(f"--threads {n} must be >= 0")
    if n:
        import torch

        torch.set_num_threads(int(n))


def build_lifter(args: argparse.Namespace) -> Any:
    """A factory of StreamingLifters for the options (sharing one predictor); SeuratError with a
    one-line reason when unusable."""
    from seurat_ros.model.lifting.predictor import WindowPredictor, keep_freed_memory, resolve_precision
    from seurat_ros.model.lifting.streaming import StreamingLifter

    keep_freed_memory()  # process-wide: every window reuses the last one's pages (docs/perf.md)
    set_threads(getattr(args, "threads", 0))
    if args.device == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise SeuratError("--device cuda: torch sees no CUDA device")
    iterations = int(getattr(args, "iterations", DEFAULT_ITERATIONS))
    if not 0 <= iterations <= 16:
        raise SeuratError(f"--iterations {iterations} must be in 0..16")
    if args.checkpoint is not None and not Path(args.checkpoint).is_file():
        raise SeuratError(f"checkpoint {args.checkpoint}: no such file")
    try:
        predictor = WindowPredictor.from_checkpoint(args.checkpoint, device=args.device,
                                                    precision=resolve_precision(getattr(args, "precision", "auto"),
                                                                                args.device),
                                                    symmetric=bool(getattr(args, "symmetric", False)),
                                                    iters=iterations or None)
    except SeuratError:
        raise
    except Exception as exc:  # noqa: BLE001 - an unusable checkpoint is a one-line error
        raise SeuratError(f"cannot load checkpoint {args.checkpoint or '(shipped)'}: {type(exc).__name__}: {exc}") from None
    from seurat_ros.node import fusion_params

    try:
        fusion = fusion_params(getattr(args, "depth_source", "mono"), getattr(args, "depth_noise", 0.0),
                               getattr(args, "ratio_noise", 0.0))
    except (ValueError, OSError) as exc:
        raise SeuratError(f"fusion parameters: {exc}") from None

    def make() -> Any:
        return StreamingLifter(predictor, window=args.window, stride=args.stride, grid=args.support_grid,
                               metric=args.metric, fusion=fusion)

    try:
        make()
    except ValueError as exc:
        raise SeuratError(str(exc)) from None
    return make


def replay(reader: Any, writer: Any, make_lifter: Any, cfg: Any, topics: dict[str, str], progress: bool = True,
           log: Any = None) -> dict[str, Any]:
    """Feed `reader`'s messages (topic names in `topics`: input -> bag topic) through a blocking
    `LifterPipeline` and write the outputs with `writer`. Returns the summary counts."""
    import seurat_ros.msg_adapters as ma
    from seurat_ros.pipeline import LifterPipeline
    from tqdm import tqdm

    errors: list[BaseException] = []
    lock = threading.Lock()
    written = {"ratios": 0, "points": 0}

    def on_output(out: Any, frame_id: str) -> None:
        try:
            header = ma.ROSBAGS.header(int(out.stamp_ns), frame_id)
            msg = ma.make_ratio_cloud(ma.ROSBAGS, header, out.ids, out.uv, out.ratio, out.visible)
            log_time = max(0, int(out.stamp_ns))   # a bag's log times cannot be negative; header stamps can
            with lock:
                writer.write(OUT_RATIOS, msg, log_time)
                written["ratios"] += 1
                if getattr(out, "xyz", None) is not None:
                    ids, xyz, vis = out.finite_points()  # a track without a depth estimate yet is left out
                    writer.write(OUT_POINTS, ma.make_points_cloud(ma.ROSBAGS, header, ids, xyz, vis), log_time)
                    written["points"] += 1
        except BaseException as exc:  # noqa: BLE001 - surfaced after the run
            errors.append(exc)
            raise

    writer.add_topic(OUT_RATIOS, CLOUD)
    writer.add_topic(OUT_POINTS, CLOUD)
    by_bag = {bag: name for name, bag in topics.items()}
    total = sum(reader.topics[t].count for t in by_bag)
    present = [name for name, bag in topics.items() if reader.topics[bag].count > 0]
    pipe = LifterPipeline(make_lifter(), cfg, on_output, log or _quiet_log, lifter_factory=make_lifter,
                          expected_topics=lambda: present)
    t0 = time.perf_counter()
    ok = False
    try:
        with tqdm(total=total, unit="msg", desc="replay", disable=not progress, file=sys.stderr) as bar:
            for topic, _t, msg in reader.messages(by_bag):
                pipe.on_message(by_bag[topic], msg)
                bar.update(1)
                if errors:
                    break
        ok = not errors
    finally:
        report = pipe.close(flush=ok)
    if errors:
        exc = errors[0]
        raise SeuratError(str(exc) if isinstance(exc, SeuratError) else f"writing the output failed: "
                          f"{type(exc).__name__}: {exc}")
    st = pipe.stats()
    return {"frames_in": st.frames_in, "frames_out": st.frames_out, "skipped": st.skipped_by_unit(),
            "skipped_by_reason": st.skipped, "points": written["points"], "not_output": report.pending_dropped,
            "seconds": time.perf_counter() - t0, "support_source": st.support_source, "stats": st}


def _quiet_log(level: str, text: str) -> None:
    if level in ("warn", "error"):
        print(f"seurat replay: {level}: {text}", file=sys.stderr)


class _Warnings:
    """Collects the pipeline's warnings: printed after a successful run; on failure only the one-line
    reason is printed, with the first warning of its cause."""

    def __init__(self) -> None:
        self.lines: list[tuple[str, str]] = []

    def __call__(self, level: str, text: str) -> None:
        if level in ("warn", "error") and len(self.lines) < 1000:
            self.lines.append((level, text))

    def first(self, *needles: str) -> str | None:
        for _, text in self.lines:
            if any(n in text for n in needles):
                return text
        return None

    def print(self) -> None:
        for level, text in self.lines:
            print(f"seurat replay: {level}: {text}", file=sys.stderr)


def check_paths(src: Path, out: Path) -> None:
    """SeuratError unless IN and OUT are apart: compared as resolved paths, neither inside the other."""
    a = (src.parent if src.name == "metadata.yaml" else src).resolve()
    b = out.resolve()
    if a == b:
        raise SeuratError(f"IN {src} and OUT {out} are the same path")
    if a in b.parents:
        raise SeuratError(f"OUT {out} is inside IN {src}: refusing to write into the input")
    if b in a.parents:
        raise SeuratError(f"IN {src} is inside OUT {out}: refusing to replace the input")


def check_topics(reader: Any, src: Path, topics: dict[str, str]) -> None:
    """SeuratError when an input topic has the wrong message type, or a required one has no message."""
    for name, bag in topics.items():
        info = reader.topics[bag]
        if info.msgtype != INPUT_TYPES[name]:
            raise SeuratError(f"bag {src}: topic {bag} has type {info.msgtype}, expected {INPUT_TYPES[name]}")
    for name, (_opt, _d, required) in INPUTS.items():
        if required and reader.topics[topics[name]].count == 0:
            raise SeuratError(f"bag {src}: no messages on {topics[name]}")


def check_usable(summary: dict[str, Any], reader: Any, src: Path, topics: dict[str, str], args: Any,
                 warnings: _Warnings) -> None:
    """SeuratError when the run produced nothing, or an input topic of the bag was never usable."""
    st = summary["stats"]

    def why(topic: str) -> str:
        reasons = {k: v for k, v in st.skipped.items() if topic in k}
        text = warnings.first(f"{topic}:")
        listed = ", ".join(f"{k} {v}" for k, v in sorted(reasons.items(), key=lambda kv: -kv[1])[:3])
        return "; ".join(x for x in (listed, f"first: {text}" if text else "") if x) or "no reason recorded"

    if summary["frames_out"] == 0:
        worst = sorted(st.skipped.items(), key=lambda kv: -kv[1])[:3]
        first = next((warnings.first(f"{t}:") for t in ("tracks", "camera_info") if warnings.first(f"{t}:")), None)
        listed = ", ".join(f"{k} {v}" for k, v in worst) or "no frame was complete"
        raise SeuratError(f"no usable frame in {src} ({listed}" + (f"; first: {first}" if first else "") + ")")
    for name in OPTIONAL_TOPICS_USED:
        bag = topics.get(name)
        if bag is None or reader.topics[bag].count == 0:
            continue
        if name == "image" and getattr(args, "no_image_support", False):
            continue
        if st.frames_with.get(name, 0) == 0:
            hint = " (stamps differ from the tracks'? see --sync-slop)" if f"unmatched_{name}" in st.skipped else ""
            raise SeuratError(f"none of the {reader.topics[bag].count} {bag} messages could be used{hint}: {why(name)}")


OPTIONAL_TOPICS_USED = ("support_tracks", "image", "depth")


def run(args: argparse.Namespace) -> int:
    from seurat_ros.bagio import BagWriter, open_bag

    cfg = _pipeline_config(args)
    src, out = Path(args.input), Path(args.output)
    check_paths(src, out)
    warnings = _Warnings()
    with open_bag(src) as reader:
        wanted = {name: getattr(args, opt.lstrip("-").replace("-", "_")) for name, (opt, _d, _r) in INPUTS.items()}
        reader.require([wanted[n] for n, (_o, _d, req) in INPUTS.items() if req])
        topics = {n: t for n, t in wanted.items() if t in reader.topics}
        check_topics(reader, src, topics)
        make_lifter = build_lifter(args)
        with BagWriter(out) as writer:
            summary = replay(reader, writer, make_lifter, cfg, topics, progress=not args.no_progress, log=warnings)
            check_usable(summary, reader, src, topics, args, warnings)
    warnings.print()
    u = summary["skipped"]
    reasons = ", ".join(f"{k} {v}" for k, v in sorted(summary["skipped_by_reason"].items()))
    skipped = (f"{u['frames_lost']} frames lost, {u['messages']} messages and {u['points']} points skipped"
               + (f" ({reasons})" if reasons else ""))
    print(f"replay: {summary['frames_in']} frames in, {summary['frames_out']} frames out "
          f"({summary['points']} with points), {skipped}, "
          f"support from {summary['support_source']}, {summary['seconds']:.2f} s -> {out}")
    return 0
