"""`seurat perf`'s sections on streams: `seurat replay` throughput, the live node's latency
over DDS, memory growth over a long stream.
"""
from __future__ import annotations

import math
import os
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from seurat_ros.config import DEFAULTS
from seurat_ros.errors import SeuratError
from seurat_ros.perf.core import ModelUnderTest, PerfOptions, default_variant, make_predictor, peak_rss_mb, percentile_stats, rss_mb, variants

# ============================================================================ replay
def make_synth_bag(out: Path, frames: int, queries: int, size: int, images: bool, seed: int = 11) -> Path:
    """`seurat synth OUT --queries N --frames T --rate 30` in a subprocess (the command as users run it)."""
    cmd = [sys.executable, "-m", "seurat_ros.cli", "synth", str(out), "--seed", str(seed), "--frames", str(frames),
           "--queries", str(queries), "--size", str(size), "--rate", "30", "--quiet"]
    if not images:
        cmd.append("--no-images")
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise SeuratError(f"seurat synth failed: {(res.stderr or res.stdout).strip().splitlines()[-1:]}")
    return out


def replay_once(bag: Path, out: Path, make_lifter: Callable[[], Any], use_support: bool, window: int,
                grid: int) -> dict[str, Any]:
    """`seurat replay`'s `replay()` over bag; support from /support_tracks, or (use_support False)
    the topic left out so the pipeline tracks the supporting grid on /image with LK."""
    from seurat_ros.bagio import BagWriter, open_bag
    from seurat_ros.commands.replay import INPUTS, replay
    from seurat_ros.pipeline import PipelineConfig

    cfg = PipelineConfig(window=window, stride=window // 2 or 1, support_grid=grid, blocking=True, inline=True)
    with open_bag(bag) as reader:
        topics = {name: default for name, (_o, default, _r) in INPUTS.items() if default in reader.topics}
        if not use_support:
            topics.pop("support_tracks", None)
        elif "support_tracks" not in topics:
            raise SeuratError(f"{bag} has no /support_tracks")
        with BagWriter(out) as writer:
            s = replay(reader, writer, make_lifter, cfg, topics, progress=False)
    fps = s["frames_out"] / s["seconds"] if s["seconds"] > 0 else math.nan
    return {"frames_in": s["frames_in"], "frames_out": s["frames_out"], "seconds": s["seconds"], "fps": fps,
            "support_source": s["support_source"], "skipped": s["skipped"]}


def _lifter_config(opt: PerfOptions, metric: str) -> Any:
    """The node's configuration with perf's window (stride: half of it), grid and `metric`."""
    return DEFAULTS.replace(window=opt.window, stride=max(1, opt.window // 2), support_grid=opt.grid, metric=metric)


def replay_section(mut: ModelUnderTest, opt: PerfOptions, workdir: Path, bar: Any = None) -> dict[str, Any]:
    from seurat_ros.lifter_factory import LifterFactory

    bag = make_synth_bag(workdir / "replay_in", opt.replay_frames, opt.replay_queries, opt.image_size, images=True)
    rows = []
    runs = [("support_tracks", True, k, d) for k, d in variants(opt)]
    node = default_variant()
    lk = node if node in variants(opt) else runs[-1][2:]
    runs.append(("image (LK)", False, *lk))                      # LK with the node's default precision
    for i, (source, use_support, kind, dtype) in enumerate(runs):
        make = LifterFactory(make_predictor(kind, mut.net, dtype, opt.iters, opt.chunk), _lifter_config(opt, "causal"))
        r = replay_once(bag, workdir / f"replay_out_{i}", make, use_support, opt.window, opt.grid)
        rows.append({"input": source, "predictor": kind, "dtype": dtype, "queries": opt.replay_queries, **r})
        if bar is not None:
            bar.set_postfix_str(f"replay {source} {kind} {dtype}: {r['fps']:.1f} fps")
    return {"bag_frames": opt.replay_frames, "rate_hz": 30.0, "image_size": opt.image_size, "rows": rows}


# ============================================================================ the live node over DDS
def node_section(mut: ModelUnderTest, opt: PerfOptions, workdir: Path) -> dict[str, Any]:
    """Start `lifter` (support from /support_tracks, shipped predictor), publish a synthetic
    stream at 30 Hz with header.stamp = publish time, and measure receipt time - stamp of every
    /depth_ratios message (includes the window's inherent W-1 frames of latency)."""
    import random

    from seurat_ros.model.synth import SceneConfig, make_scene

    import seurat_ros.msg_adapters as ma

    env = dict(os.environ)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    env.setdefault("ROS_DOMAIN_ID", str(random.SystemRandom().randint(101, 200)))
    env.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    env["OMP_NUM_THREADS"] = str(opt.threads)
    env["PYTHONUNBUFFERED"] = "1"
    for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID", "RMW_IMPLEMENTATION"):
        os.environ[k] = env[k]
    scene = make_scene(5, SceneConfig(num_frames=min(opt.node_frames, 600), num_queries=opt.node_queries,
                                      height=opt.image_size, width=opt.image_size, render=False))
    lifter_bin = Path(sys.executable).parent / "lifter"
    if not lifter_bin.exists():
        raise SeuratError(f"{lifter_bin} not found (is the package installed?)")
    log_path = workdir / "lifter.log"
    args = [str(lifter_bin), "--ros-args", "-p", f"checkpoint:={mut.checkpoint}", "-p", f"window:={opt.window}",
            "-p", f"stride:={max(1, opt.window // 2)}", "-p", f"support_grid:={opt.grid}",
            "-p", "qos_reliability:=reliable", "-p", "qos_depth:=100", "-p", "metric:=none",
            "-p", f"threads:={opt.threads}", "-p", f"iterations:={opt.iters or 0}"]
    with open(log_path, "wb") as fh:
        proc = subprocess.Popen(args, stdout=fh, stderr=subprocess.STDOUT, env=env)
    peak = math.nan
    try:
        res = _drive_node(scene, opt, proc, ma)
        peak = peak_rss_mb(proc.pid)
    finally:
        if proc.poll() is None:
            proc.send_signal(2)
            try:
                proc.wait(60)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(10)
    if res.get("error"):
        tail = log_path.read_text(errors="replace").strip().splitlines()[-3:]
        res["lifter_log_tail"] = tail
    res["lifter_peak_rss_mb"] = peak
    return res


def _drive_node(scene: Any, opt: PerfOptions, proc: subprocess.Popen, ma: Any) -> dict[str, Any]:
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CameraInfo, PointCloud2

    ctx = Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node(f"seurat_perf_{os.getpid()}", context=ctx)
    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    pubs = {"camera_info": node.create_publisher(CameraInfo, "camera_info", qos),
            "tracks": node.create_publisher(PointCloud2, "tracks", qos),
            "support_tracks": node.create_publisher(PointCloud2, "support_tracks", qos)}
    received: dict[int, float] = {}
    lock = threading.Lock()

    def on_ratios(msg: Any) -> None:
        now = time.time_ns()
        with lock:
            received.setdefault(ma.stamp_to_ns(msg.header.stamp), now)

    node.create_subscription(PointCloud2, "depth_ratios", on_ratios, qos)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    stop = threading.Event()

    def spin() -> None:
        while not stop.is_set() and ctx.ok():
            ex.spin_once(timeout_sec=0.02)

    th = threading.Thread(target=spin, daemon=True)
    th.start()
    fac = ma.rclpy_factory()
    sent: list[int] = []
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                return {"error": f"lifter exited with {proc.returncode} before connecting"}
            if all(p.get_subscription_count() > 0 for p in pubs.values()) and node.count_publishers("depth_ratios"):
                break
            time.sleep(0.05)
        else:
            return {"error": "lifter did not connect within 120 s"}
        time.sleep(0.5)
        period = 1.0 / 30.0
        t_next = time.monotonic()
        for i in range(opt.node_frames):
            t = i % scene.num_frames
            stamp = time.time_ns()
            header = fac.header(stamp, "camera_optical")
            for topic, msg in _frame_msgs(fac, ma, scene, t, header, loop=i // scene.num_frames):
                pubs[topic].publish(msg)
            sent.append(stamp)
            t_next += period
            time.sleep(max(0.0, t_next - time.monotonic()))
        # the last frames are final only at the end of the stream: wait for the output to settle
        t_end = time.monotonic() + 10.0
        last = -1
        while time.monotonic() < t_end:
            with lock:
                k = len(received)
            if k == last and k >= len(sent) - opt.window:
                break
            last = k
            time.sleep(1.0)
    finally:
        stop.set()
        th.join(5)
        ex.shutdown()
        node.destroy_node()
        ctx.try_shutdown()
    with lock:
        lat = [(received[s] - s) / 1e9 for s in sent if s in received]
    st = percentile_stats(lat)
    return {"frames_sent": len(sent), "frames_received": len(lat), "queries": opt.node_queries, "rate_hz": 30.0,
            "latency": st, "window_latency_floor_ms": _latency_floor_ms(opt.window, max(1, opt.window // 2), 30.0)}


def _latency_floor_ms(window: int, stride: int, rate: float) -> dict[str, float]:
    """Latency a frame waits for its deciding window (frames kS..kS+S-1 are final at frame kS+W-1):
    W-S frames for the last frame of a stride, W-1 for the first; their mean over a stride."""
    lo, hi = (window - stride) * 1e3 / rate, (window - 1) * 1e3 / rate
    return {"min": lo, "max": hi, "mean": (lo + hi) / 2}


def _frame_msgs(fac: Any, ma: Any, scene: Any, t: int, header: Any, loop: int = 0) -> list[tuple[str, Any]]:
    """camera_info, tracks, support_tracks of frame t (ids offset per loop so a looped scene starts new tracks)."""
    from seurat_ros.model.geometry import inside_image

    out = [("camera_info", ma.make_camera_info(fac, header, scene.K, scene.width, scene.height))]
    for topic, tr, off in (("tracks", scene.query, 0), ("support_tracks", scene.support, 0)):
        uv = tr.uv[t]
        keep = tr.alive[t] & inside_image(uv, scene.height, scene.width)
        ids = (tr.ids[keep].astype(np.int64) + loop * (int(tr.ids.max()) + 1 if tr.ids.size else 0)) % (1 << 32)
        out.append((topic, ma.make_tracks_cloud(fac, header, ids.astype(np.uint32), uv[keep], tr.vis[t][keep])))
    return out


# ============================================================================ memory
def memory_section(mut: ModelUnderTest, opt: PerfOptions, bar: Any = None) -> dict[str, Any]:
    """Feed a `LifterPipeline` (blocking, support from support_tracks, fast bfloat16 predictor)
    a looped synthetic stream of `mem_frames` frames; RSS at frame `mem_first` and at the end."""
    from seurat_ros.model.synth import SceneConfig, make_scene
    import seurat_ros.msg_adapters as ma
    from seurat_ros.lifter_factory import LifterFactory
    from seurat_ros.pipeline import LifterPipeline, PipelineConfig

    scene = make_scene(9, SceneConfig(num_frames=120, num_queries=opt.mem_queries, height=opt.image_size,
                                      width=opt.image_size, render=False))
    kind, dtype = variants(opt)[-1]
    pred = make_predictor(kind, mut.net, dtype, opt.iters, opt.chunk)
    lifter = LifterFactory(pred, _lifter_config(opt, "none"))()
    outputs = [0]

    def on_output(_out: Any, _fid: str) -> None:
        outputs[0] += 1

    pipe = LifterPipeline(lifter, PipelineConfig(window=opt.window, stride=max(1, opt.window // 2),
                                                 support_grid=opt.grid, blocking=True), on_output, lambda *_: None)
    fac = ma.ROSBAGS
    stamp0 = 1_700_000_000_000_000_000
    samples: list[tuple[int, float]] = []
    t0 = time.perf_counter()
    try:
        for i in range(opt.mem_frames):
            header = fac.header(stamp0 + i * 33_333_333, "camera_optical")
            for topic, msg in _frame_msgs(fac, ma, scene, i % scene.num_frames, header, loop=i // scene.num_frames):
                pipe.on_message(topic, msg)
            if (i + 1) in (opt.mem_first, opt.mem_frames) or (i + 1) % 100 == 0:
                samples.append((i + 1, rss_mb()))
            if bar is not None and (i + 1) % 50 == 0:
                bar.set_postfix_str(f"memory frame {i + 1}/{opt.mem_frames}, RSS {rss_mb():.0f} MiB")
    finally:
        pipe.close(flush=True)
    seconds = time.perf_counter() - t0
    at = dict(samples)
    first, last = at[opt.mem_first], at[opt.mem_frames]
    return {"frames": opt.mem_frames, "queries": opt.mem_queries, "predictor": kind, "dtype": dtype,
            "rss_mb_at": {str(k): v for k, v in samples}, "rss_first_mb": first, "rss_last_mb": last,
            "growth": (last - first) / first, "frames_out": outputs[0], "seconds": seconds,
            "fps": opt.mem_frames / seconds, "peak_rss_mb": peak_rss_mb()}


def _memory_child(opt: PerfOptions, checkpoint: str, conn: Any) -> None:
    import torch

    try:
        torch.set_num_threads(opt.threads)
        from seurat_ros.model.network import load_model

        net, cfg = load_model(checkpoint)
        conn.send(("ok", memory_section(ModelUnderTest(net, cfg, "child", Path(checkpoint)), opt)))
    except BaseException as exc:  # noqa: BLE001 - reported by the parent
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
    finally:
        conn.close()


def memory_in_child(mut: ModelUnderTest, opt: PerfOptions) -> dict[str, Any]:
    """`memory_section` in a fresh (spawned) process, so the RSS is the pipeline's alone and not
    that of the earlier sections' big windows and matmuls."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe(duplex=False)
    p = ctx.Process(target=_memory_child, args=(opt, str(mut.checkpoint), child), daemon=True)
    p.start()
    child.close()
    try:
        status, payload = parent.recv()
    except EOFError:
        status, payload = "error", "the memory process died without a result"
    p.join(60)
    if status != "ok":
        raise SeuratError(f"memory: {payload}")
    return payload
