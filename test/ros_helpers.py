"""Shared helpers for tests that talk real DDS: start `lifter` as a process, publish frames from the
test process, collect outputs and /diagnostics.

Isolation comes from test/conftest.py (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, a random
ROS_DOMAIN_ID): `ros_env()` passes them to subprocesses. rclpy from PyPI needs LD_LIBRARY_PATH,
set by ros-wheels-bootstrapper when Python starts; subprocesses inherit it from this process.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

import seurat_ros.msg_adapters as ma

VENV_BIN = Path(sys.executable).parent


def ros_env(**extra: str) -> dict[str, str]:
    env = dict(os.environ)
    env.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    env.setdefault("OMP_NUM_THREADS", "1")  # 2 shared cores: one torch thread per process
    env["PYTHONUNBUFFERED"] = "1"
    env.update(extra)
    return env


def wait_for(cond: Callable[[], bool], timeout: float, period: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(period)
    return cond()


# ------------------------------------------------------------------------------ frames of a scene
def scene_frame_messages(factory: Any, scene: Any, t: int, *, support: bool = True, image: bool = False,
                         depth: bool = True, frame_id: str = "camera_optical") -> list[tuple[str, Any]]:
    """(topic, message) of frame t of a Scene, in the CONTRACT layout (design.md conventions):
    /tracks holds the query tracks alive at t and inside the image; /support_tracks likewise."""
    stamp = int(scene.frame_stamps()[t])
    header = factory.header(stamp, frame_id)
    out: list[tuple[str, Any]] = [("camera_info", ma.make_camera_info(factory, header, scene.K, scene.width,
                                                                       scene.height))]

    def cloud(tr: Any) -> Any:
        uv = tr.uv[t]  # (N, 2)
        keep = tr.alive[t] & np.isfinite(uv).all(axis=1)
        keep &= (uv[:, 0] >= -0.5) & (uv[:, 0] <= scene.width - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] <= scene.height - 0.5)
        return ma.make_tracks_cloud(factory, header, tr.ids[keep], uv[keep], tr.vis[t][keep])

    out.append(("tracks", cloud(scene.query)))
    if support:
        out.append(("support_tracks", cloud(scene.support)))
    if image:
        img = scene.images[t] if scene.images is not None else fallback_image(scene, t)
        out.append(("image", ma.make_image(factory, header, img, "rgb8")))
    if depth:
        src = scene.mono_depth if scene.mono_depth is not None else scene.depth
        d = src[t] if src is not None else fallback_depth(scene, t)
        out.append(("depth", ma.make_image(factory, header, d.astype(np.float32), "32FC1")))
    return out


def fallback_image(scene: Any, t: int) -> np.ndarray:
    """(H, W, 3) uint8 for scenes built without the renderer: a smooth random texture panning 1 px / frame."""
    import cv2

    h, w = scene.height, scene.width
    rng = np.random.default_rng(scene.seed)
    tex = cv2.GaussianBlur((rng.random((h + 64, w + 64)) * 255).astype(np.uint8), (0, 0), 1.5)
    g = tex[16 + t % 32: 16 + t % 32 + h, 16 + t % 32: 16 + t % 32 + w]
    return np.repeat(g[:, :, None], 3, axis=2)


def fallback_depth(scene: Any, t: int) -> np.ndarray:
    """(H, W) float32 for scenes built without the renderer: a plane at the median true query depth."""
    z = scene.query_depth[t][scene.query.alive[t] & np.isfinite(scene.query_depth[t])]
    return np.full((scene.height, scene.width), float(np.median(z)) if z.size else 2.0, np.float32)


def write_scene_input_bag(scene: Any, path: Path, **kw: Any) -> Path:
    """A contract input bag (root-namespace topics) with the same messages `scene_frame_messages` gives."""
    from seurat_ros.bagio import BagWriter

    types = {"camera_info": "sensor_msgs/msg/CameraInfo", "tracks": "sensor_msgs/msg/PointCloud2",
             "support_tracks": "sensor_msgs/msg/PointCloud2", "image": "sensor_msgs/msg/Image",
             "depth": "sensor_msgs/msg/Image"}
    with BagWriter(path) as w:
        for t in range(scene.num_frames):
            stamp = int(scene.frame_stamps()[t])
            for topic, msg in scene_frame_messages(ma.ROSBAGS, scene, t, **kw):
                w.add_topic("/" + topic, types[topic])
                w.write("/" + topic, msg, stamp)
    return path


def read_output_bag(path: Path) -> dict[str, dict[int, Any]]:
    """{topic: {stamp: numpy structured array}} of an output bag, read with mcap_ros2.reader."""
    from mcap_ros2.reader import read_ros2_messages

    files = [path] if path.is_file() else sorted(path.glob("*.mcap"))
    out: dict[str, dict[int, Any]] = {}
    for f in files:
        for m in read_ros2_messages(str(f)):
            msg = m.ros_msg
            stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            d = out.setdefault(m.channel.topic, {})
            assert stamp not in d, f"{m.channel.topic}: stamp {stamp} twice"
            d[stamp] = (msg.header.frame_id, ma.cloud_to_array(msg))
    return out


# ------------------------------------------------------------------------------ the lifter process
@dataclass
class LifterProcess:
    proc: subprocess.Popen
    log_path: Path

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, sig: int = signal.SIGINT, timeout: float = 60.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        return int(self.proc.returncode)


def start_lifter(tmp: Path, params: dict[str, Any], namespace: str | None = None,
                 remaps: Iterable[str] = (), env: dict[str, str] | None = None,
                 ros_args: Iterable[str] = ()) -> LifterProcess:
    """`lifter --ros-args [-r __ns:=NS] [-r REMAP]... [-p K:=V]... [ROS_ARGS...]`, output to a log file;
    `env` adds to the environment (ros_env())."""
    args = [str(VENV_BIN / "lifter"), "--ros-args"]
    if namespace:
        args += ["-r", f"__ns:={namespace}"]
    for r in remaps:
        args += ["-r", r]
    for k, v in params.items():
        v = str(v).lower() if isinstance(v, bool) else v
        args += ["-p", f"{k}:={v}"]
    args += list(ros_args)
    log_path = tmp / f"lifter_{time.monotonic_ns()}.log"
    fh = open(log_path, "wb")
    proc = subprocess.Popen(args, stdout=fh, stderr=subprocess.STDOUT, env=ros_env(**(env or {})))
    fh.close()
    return LifterProcess(proc, log_path)


# ------------------------------------------------------------------------------ the test's graph
@dataclass
class Received:
    arrays: dict[int, Any] = field(default_factory=dict)   # stamp -> structured array
    frame_ids: dict[int, str] = field(default_factory=dict)
    counts: dict[int, int] = field(default_factory=dict)   # stamp -> times received
    times: dict[int, float] = field(default_factory=dict)  # stamp -> monotonic receive time
    dense: dict[int, bool] = field(default_factory=dict)   # stamp -> is_dense of the last message


class Graph:
    """A node in the test process: input publishers, output and /diagnostics subscribers, spun in a thread."""

    INPUT_TYPES = ("camera_info", "tracks", "support_tracks", "image", "depth")

    def __init__(self, namespace: str = "") -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import CameraInfo, Image, PointCloud2

        self.ns = namespace.rstrip("/")
        self.ctx = Context()
        rclpy.init(context=self.ctx)
        self.node = rclpy.create_node(f"seurat_test_{os.getpid()}_{time.monotonic_ns() % 100000}", context=self.ctx)
        qos = QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE)
        types = {"camera_info": CameraInfo, "tracks": PointCloud2, "support_tracks": PointCloud2, "image": Image,
                 "depth": Image}
        self.pubs = {k: self.node.create_publisher(t, f"{self.ns}/{k}", qos) for k, t in types.items()}
        self.ratios, self.points = Received(), Received()
        self.diag: list[dict[str, str]] = []
        self._lock = threading.Lock()
        self.node.create_subscription(PointCloud2, f"{self.ns}/depth_ratios", self._on(self.ratios), qos)
        self.node.create_subscription(PointCloud2, f"{self.ns}/points", self._on(self.points), qos)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, 50)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self._stop = False
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while not self._stop and self.ctx.ok():
            self.executor.spin_once(timeout_sec=0.05)

    def _on(self, rec: Received):
        def cb(msg: Any) -> None:
            stamp = ma.stamp_to_ns(msg.header.stamp)
            with self._lock:
                rec.counts[stamp] = rec.counts.get(stamp, 0) + 1
                rec.arrays[stamp] = ma.cloud_to_array(msg)
                rec.frame_ids[stamp] = msg.header.frame_id
                rec.times.setdefault(stamp, time.monotonic())
                rec.dense[stamp] = bool(msg.is_dense)
        return cb

    def _on_diag(self, msg: Any) -> None:
        from seurat_ros.diagnostics import parse_key_values

        for st in msg.status:
            if "lifter" in st.name:
                d = parse_key_values(st.values)
                lvl = st.level
                d["_level"] = str(lvl[0] if isinstance(lvl, (bytes, bytearray)) else int(lvl))
                d["_message"], d["_hardware_id"] = st.message, st.hardware_id
                with self._lock:
                    self.diag.append(d)

    def last_diag(self) -> dict[str, str]:
        with self._lock:
            return dict(self.diag[-1]) if self.diag else {}

    def wait_connected(self, topics: Iterable[str] = ("camera_info", "tracks"), timeout: float = 60.0) -> bool:
        """Wait until the lifter subscribes to our publishers and publishes to our subscriptions."""
        def ok() -> bool:
            if any(self.pubs[t].get_subscription_count() < 1 for t in topics):
                return False
            return self.node.count_publishers(f"{self.ns}/depth_ratios") >= 1
        return wait_for(ok, timeout)

    def publish(self, topic: str, msg: Any) -> None:
        self.pubs[topic].publish(msg)

    def close(self) -> None:
        self._stop = True
        self._thread.join(5)
        self.executor.shutdown()
        self.node.destroy_node()
        self.ctx.try_shutdown()


# ------------------------------------------------------------------------------ model and scenes
def tiny_checkpoint(path: Path, seed: int = 0) -> Path:
    """A small, randomly initialised SeuratNet checkpoint in the `load_model` format (fast on CPU)."""
    import torch

    from seurat_ros.model.network import ModelConfig, SeuratNet

    cfg = ModelConfig(hidden=32, layers=1, heads=2, iters=2)
    torch.manual_seed(seed)
    net = SeuratNet(cfg)
    with torch.no_grad():  # the heads start at zero: give the untrained net non-trivial outputs
        for p in net.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    torch.save({"model": net.state_dict(), "config": cfg.to_dict()}, path)
    return path


def small_scene(seed: int = 3, frames: int = 16, queries: int = 64, size: int = 128, render: bool = True) -> Any:
    from seurat_ros.model.synth import SceneConfig, make_scene

    cfg = dict(num_frames=frames, height=size, width=size, num_queries=queries)
    try:
        return make_scene(seed, SceneConfig(render=render, **cfg))
    except ModuleNotFoundError as exc:  # renderer not in this build: tracks only
        if exc.name != "seurat_ros.model.synth_render":
            raise
        return make_scene(seed, SceneConfig(render=False, **cfg))
