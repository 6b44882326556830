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

from seurat_ros import config as C
from seurat_ros.errors import SeuratError

#: the lifter's parameters (seurat_ros.config.LifterConfig) that are options of `seurat replay`
#: (each `--<name>`, a boolean that is true by default `--no-<name>`; see `seurat_ros.config.add_arguments`)
LIFTER_OPTIONS = ("window", "stride", "chain_anchor", "checkpoint", "device", "precision", "iterations", "symmetric",
                  "still_reference", "background_reference", "background_rotation", "support_grid",
                  "metric", "depth_source", "depth_noise", "ratio_noise", "max_tracks", "sync_slop",
                  "use_image_support", "intrinsics", "strict_frame_id", "threads")
#: replay's `metric`: the node's and the lifter's others, for comparison
REPLAY_METRICS = ("causal", "causal_median", "offline", "none")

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
    C.add_arguments(p, LIFTER_OPTIONS, choices={"metric": REPLAY_METRICS}, helps={
        "checkpoint": "model checkpoint (default: the shipped weights)",
        "metric": "metric depth from /depth: causal (the node's: ratios fused frame by frame with the depth source; "
                  "default), causal_median (median scale of the run so far), offline (the paper's piecewise median "
                  "over whole visible runs; holds every frame to the end) or none",
        "threads": "torch CPU threads (default 0: torch's default; 1 is best on a busy machine)",
    })
    for name, (opt, default, required) in INPUTS.items():
        p.add_argument(opt, default=default, metavar="NAME",
                       help=f"{'required' if required else 'optional'} input topic of `{name}` (default {default})")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def lifter_config(args: argparse.Namespace) -> C.LifterConfig:
    """The lifter's configuration of the options; SeuratError with a one-line reason when unusable."""
    cfg = C.from_args(args, LIFTER_OPTIONS)
    try:
        cfg.validate([n for n in LIFTER_OPTIONS if n != "metric"])  # metric: argparse's REPLAY_METRICS
    except ValueError as exc:
        text = str(exc)
        name = text.split("=")[0].split(" ")[0]
        raise SeuratError(text.replace(f"{name}=", f"{C.flag_of(name)} ", 1) if name in C.PARAMS else text) from None
    return cfg


def _pipeline_config(args: argparse.Namespace) -> Any:
    from seurat_ros.pipeline import PipelineConfig

    cfg = PipelineConfig.from_config(lifter_config(args), blocking=True, inline=True)
    try:
        cfg.validate()
    except ValueError as exc:
        raise SeuratError(str(exc)) from None
    return cfg


#: replay's words for why it has no lifter (`seurat_ros.lifter_factory.explain`)
BUILD_MESSAGES = {"no_cuda": "--device cuda: torch sees no CUDA device",
                  "checkpoint_missing": "checkpoint {path}: no such file",
                  "checkpoint_bad": "cannot load checkpoint {checkpoint}: {detail}"}


def build_lifter(args: argparse.Namespace) -> Any:
    """A factory of StreamingLifters for the options (sharing one predictor; `seurat_ros.lifter_factory`);
    SeuratError with a one-line reason when unusable."""
    from seurat_ros.lifter_factory import LifterBuildError, explain
    from seurat_ros.lifter_factory import build_lifter as build
    from seurat_ros.model.lifting.predictor import keep_freed_memory

    keep_freed_memory()  # process-wide: every window reuses the last one's pages (docs/perf.md)
    cfg = lifter_config(args)
    try:
        return build(cfg)
    except LifterBuildError as exc:
        raise SeuratError(explain(exc, BUILD_MESSAGES, cfg.checkpoint or "(shipped)")) from None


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
        if name == "image" and not getattr(args, "use_image_support", True):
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
