"""The `lifter` node (CONTRACT §1): a thin rclpy shell over `LifterPipeline`.

    ros2 run seurat_ros lifter --ros-args -r __ns:=/cam -p window:=8 -p device:=cuda

In (relative names): camera_info, tracks, support_tracks, image, depth.
Out: depth_ratios, points (only while depth is received), debug_image (only while subscribed),
/diagnostics at ~1 Hz (levels from a sliding window, `seurat_ros.diagnostics.DiagnosticsTask`).
The model runs on the pipeline's worker thread; subscription callbacks only convert and queue.
The parameters in DYNAMIC can be set while the node runs (validated).
`flush_after` seconds without input: the frames still waiting are published (end of stream).
SIGINT / SIGTERM: pending frames are flushed (or reported), then the node exits 0.
Unknown parameters and malformed --ros-args stop it at start with a one-line error (exit 2).
"""
from __future__ import annotations

import dataclasses
import signal
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any, Sequence

NODE_NAME = "lifter"
EXIT_BAD_PARAMETER = 2
#: refinement iterations at inference by default: the shipped model was trained with 4, and its
#: first iteration alone is the most accurate on the bench (APD 45.9, against 44.9 / 43.9 / 42.9
#: with 2 / 3 / 4; later iterations add small spurious depth changes on static and shaking
#: cameras) at about a third of the model time (docs/perf.md, docs/bench.txt)
DEFAULT_ITERATIONS = 1
#: supporting grid side by default (grid x grid tracks). The paper uses 24 x 24; the shipped model
#: was trained on grids drawn from 16..24, and 16 x 16 is as accurate on the bench (APD 46.5
#: against 45.9 at 24 x 24, 1 iteration) at about two thirds of the model time and under half of
#: the Lucas-Kanade time when the node tracks its own grid (docs/perf.md, docs/bench.txt)
DEFAULT_SUPPORT_GRID = 16
#: values of the `precision` parameter ("auto" and seurat_ros.model.lifting.predictor.WindowPredictor.PRECISIONS)
PRECISION_CHOICES = ("auto", "fp32", "bf16", "bf16_weights")
#: values of `points_filter`: which tracks of a frame `points` carries
POINTS_FILTERS = ("all", "visible")


class StartupError(Exception):
    """A one-line reason why the node cannot start (printed as `lifter: error: ...`)."""


@dataclass(frozen=True)
class NodeParams:
    window: int
    stride: int
    support_grid: int
    iterations: int
    device: str
    precision: str
    symmetric: bool
    threads: int
    checkpoint: str
    metric: str
    depth_source: str
    depth_noise: float
    ratio_noise: float
    qos_reliability: str
    qos_depth: int
    max_tracks: int
    max_pending: int
    queue_size: int
    use_image_support: bool
    diagnostics_period: float
    sync_slop: float
    flush_after: float
    diagnostics_window: float
    stale_after: float
    intrinsics: str
    strict_frame_id: bool
    points_filter: str


# name -> (default, description, (lo, hi) | choices | None)
PARAMETERS: dict[str, tuple[Any, str, Any]] = {
    "window": (8, "frames per sliding window (W)", (2, 64)),
    "stride": (4, "frames between window starts (S), 1..window", (1, 64)),
    "support_grid": (DEFAULT_SUPPORT_GRID, "supporting grid size (grid x grid tracks; the paper uses 24, 16 is as "
                     "accurate with the shipped model and faster)", (1, 128)),
    "iterations": (DEFAULT_ITERATIONS, "refinement iterations of the model at inference; 0: the checkpoint's own "
                   "(the shipped model was trained with 4; 1 is the most accurate on the bench and ~3x faster)",
                   (0, 16)),
    "device": ("cpu", "torch device for the model", ("cpu", "cuda")),
    "precision": ("auto", "model arithmetic: auto (bfloat16 weights on a CPU with AMX/AVX512-BF16, else "
                          "float32), fp32, bf16 (autocast) or bf16_weights", PRECISION_CHOICES),
    "symmetric": (False, "also run every window time-reversed and average (more accurate on near-static "
                         "cameras, twice the model time)", None),
    "threads": (0, "torch CPU threads; 0: torch's default", (0, 256)),
    "checkpoint": ("", "model checkpoint path; empty: the weights shipped in the package", None),
    "metric": ("causal", "metric depth from `depth`: causal (the ratios fused frame by frame with the depth source), "
                         "or none", ("causal", "none")),
    "depth_source": ("mono", "kind of `depth`, picks the fusion's fitted noise levels: mono (a monocular depth "
                             "network: scale flicker, smooth errors) or camera (a depth camera)", ("mono", "camera")),
    "depth_noise": (0.0, "variance of a depth sample's log error after the frame's global scale; 0: the "
                         "depth_source preset's", (0.0, 10.0)),
    "ratio_noise": (0.0, "variance of one frame's log depth-ratio increment error; 0: the preset's", (0.0, 10.0)),
    "qos_reliability": ("best_effort", "reliability of the input subscriptions (sensor-data QoS by default)",
                        ("best_effort", "reliable")),
    "qos_depth": (10, "history depth of the input subscriptions", (1, 1000)),
    "max_tracks": (4096, "query tracks per frame; larger clouds are skipped", (1, 1 << 20)),
    "max_pending": (8, "incomplete frames held while waiting for their messages", (1, 1024)),
    "queue_size": (16, "frames queued for the model; beyond, the oldest are dropped", (1, 4096)),
    "use_image_support": (True, "track a supporting grid on `image` when `support_tracks` is not published", None),
    "diagnostics_period": (1.0, "seconds between /diagnostics messages", (0.05, 60.0)),
    "sync_slop": (0.0, "seconds within which `depth` and `image` are matched to a frame's stamp (0: exact)",
                  (0.0, 1.0)),
    "flush_after": (1.0, "seconds without input after which the frames still waiting are published (the "
                         "stream ends there; the next frame starts a new chain); 0: never", (0.0, 3600.0)),
    "diagnostics_window": (5.0, "seconds of the sliding window that /diagnostics levels and rates come from",
                           (0.5, 600.0)),
    "stale_after": (3.0, "/diagnostics is ERROR when input stops for this many seconds once it has started",
                    (0.1, 3600.0)),
    "intrinsics": ("p", "fx, fy, cx, cy from camera_info's p (rectified images, the ROS convention; k where p is "
                        "all zero) or k", ("p", "k")),
    "strict_frame_id": (True, "ignore a depth or image whose frame_id differs from camera_info's (counted); false: "
                              "count and warn but use it", None),
    "points_filter": ("all", "tracks in `points`: all (every track with a metric depth estimate) or visible (those "
                             "that are also visible at the frame)", POINTS_FILTERS),
}
#: parameters every node has, or that rclpy's QoS overrides use
ALWAYS_ALLOWED = ("use_sim_time", "start_type_description_service")
ALLOWED_PREFIXES = ("qos_overrides.",)
#: parameters that can be changed while the node runs (validated like at start-up); the others
#: fix the model, the windows, the QoS or the synchroniser and are read-only
DYNAMIC = ("max_tracks", "queue_size", "symmetric", "diagnostics_period", "strict_frame_id", "points_filter")


def _descriptor(name: str, default: Any, text: str, spec: Any) -> Any:
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

    d = ParameterDescriptor(name=name, description=text, read_only=name not in DYNAMIC)
    if isinstance(default, bool):
        return d
    if isinstance(default, int) and spec is not None:
        d.integer_range = [IntegerRange(from_value=int(spec[0]), to_value=int(spec[1]), step=1)]
    elif isinstance(default, float) and spec is not None:
        d.floating_point_range = [FloatingPointRange(from_value=float(spec[0]), to_value=float(spec[1]), step=0.0)]
    elif isinstance(default, str) and spec is not None:
        d.additional_constraints = "one of: " + ", ".join(spec)
    return d


def check_choice(name: str, value: Any) -> str | None:
    """A one-line reason why `value` is not one of the choices of string parameter `name`, or None."""
    default, _text, spec = PARAMETERS[name]
    if isinstance(default, str) and isinstance(spec, tuple) and value not in spec:
        return f"parameter '{name}'='{value}' must be one of: {', '.join(spec)}"
    return None


def declare_parameters(node: Any) -> NodeParams:
    """Declare every parameter (descriptions, ranges) and read them; StartupError on a bad value."""
    from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException

    import difflib

    from rclpy.parameter import Parameter

    overrides = getattr(node, "_parameter_overrides", {})
    for name in sorted(overrides):
        if name in PARAMETERS or name in ALWAYS_ALLOWED or name.startswith(ALLOWED_PREFIXES):
            continue
        near = difflib.get_close_matches(name, list(PARAMETERS), n=1)
        raise StartupError(f"unknown parameter '{name}'" + (f" (did you mean '{near[0]}'?)" if near else
                                                            f" (known: {', '.join(PARAMETERS)})"))
    values: dict[str, Any] = {}
    for name, (default, text, spec) in PARAMETERS.items():
        given = overrides.get(name)
        if isinstance(default, float) and given is not None and type(given.value) is int:
            overrides[name] = Parameter(name, value=float(given.value))  # `:=2` for a float parameter
        try:
            p = node.declare_parameter(name, default, _descriptor(name, default, text, spec))
        except InvalidParameterTypeException as exc:
            raise StartupError(f"parameter '{name}' must be of type {type(default).__name__} ({exc})") from None
        except InvalidParameterValueException:
            raise StartupError(f"parameter '{name}' is out of range {spec[0]}..{spec[1]}") from None
        v = p.value
        if isinstance(default, float) and isinstance(v, int):
            v = float(v)
        why = check_choice(name, v)
        if why:
            raise StartupError(why)
        values[name] = v
    if values["stride"] > values["window"]:
        raise StartupError(f"parameter 'stride'={values['stride']} must not exceed 'window'={values['window']}")
    return NodeParams(**values)


def _qos(params: NodeParams) -> Any:
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data

    if params.qos_reliability == "best_effort":
        q = qos_profile_sensor_data
        return QoSProfile(history=q.history, depth=params.qos_depth, reliability=q.reliability,
                          durability=q.durability)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=params.qos_depth, reliability=ReliabilityPolicy.RELIABLE)


def fusion_params(depth_source: str, depth_noise: float = 0.0, ratio_noise: float = 0.0) -> Any:
    """The causal fusion's noise levels: the fitted preset of `depth_source` with the overrides
    that are > 0 (shared by the node and `seurat replay`)."""
    from seurat_ros.model.lifting.fusion import FusionParams

    return FusionParams.preset(depth_source, depth_noise=depth_noise, ratio_noise=ratio_noise)


class LifterFactory:
    """Makes StreamingLifters (a fresh one when the stream restarts) around one shared WindowPredictor."""

    def __init__(self, predictor: Any, params: NodeParams, checkpoint: str, fusion: Any = None) -> None:
        self.predictor = predictor
        self.params = params
        self.checkpoint = checkpoint  # the file the weights came from
        self.fusion = fusion          # the causal fusion's noise levels (seurat_ros.model.lifting.fusion.FusionParams)

    def __call__(self) -> Any:
        from seurat_ros.model.lifting.streaming import StreamingLifter

        p = self.params
        return StreamingLifter(self.predictor, window=p.window, stride=p.stride, grid=p.support_grid, metric=p.metric,
                               fusion=self.fusion)


def build_lifter(params: NodeParams) -> LifterFactory:
    """A factory of StreamingLifters sharing the checkpoint's WindowPredictor (a fresh one when the
    stream restarts); StartupError with a one-line reason."""
    try:
        from seurat_ros.model.shipped import default_weights
        from seurat_ros.model.lifting.predictor import WindowPredictor, keep_freed_memory, resolve_precision
    except ImportError as exc:
        raise StartupError(f"the model is not available in this build ({exc})") from None
    import torch

    keep_freed_memory()  # process-wide: every window reuses the last one's pages (docs/perf.md)

    if params.threads > 0:
        torch.set_num_threads(params.threads)
    if params.device == "cuda":
        if not torch.cuda.is_available():
            raise StartupError("device 'cuda' requested but torch sees no CUDA device")
    checkpoint = params.checkpoint or str(default_weights())
    try:
        predictor = WindowPredictor.from_checkpoint(checkpoint, device=params.device,
                                                    precision=resolve_precision(params.precision, params.device),
                                                    symmetric=params.symmetric, iters=params.iterations or None)
    except FileNotFoundError as exc:
        where = exc.filename or (str(exc).split(": ", 1)[-1] if str(exc) else params.checkpoint)
        raise StartupError(f"checkpoint not found: {where}") from None
    except Exception as exc:  # noqa: BLE001 - any unusable checkpoint is a one-line start-up error
        raise StartupError(f"cannot load checkpoint '{params.checkpoint or 'shipped'}': {type(exc).__name__}: {exc}") from None
    try:
        fusion = fusion_params(params.depth_source, params.depth_noise, params.ratio_noise)
    except (ValueError, OSError) as exc:
        raise StartupError(f"fusion parameters: {exc}") from None
    make = LifterFactory(predictor, params, checkpoint, fusion)
    make()  # parameters the lifter rejects fail here, at start-up
    return make


class LifterNode:
    """Subscriptions, publishers, diagnostics timer and run-time parameters around a `LifterPipeline`."""

    def __init__(self, node: Any, params: NodeParams, make_lifter: Any) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import CameraInfo, Image, PointCloud2

        import seurat_ros.msg_adapters as ma
        from seurat_ros.debug_image import ImageCache
        from seurat_ros.pipeline import LifterPipeline, PipelineConfig

        self.node = node
        self.params = params
        self._make_lifter = make_lifter
        self._factory = ma.rclpy_factory()
        self._ma = ma
        self._last_depth = -1.0
        self._image_size: tuple[int, int] | None = None   # (height, width) of the latest camera_info
        self._images = ImageCache(params.window + params.queue_size + params.max_pending)
        from seurat_ros.diagnostics import DiagnosticsTask

        cfg = PipelineConfig(window=params.window, stride=params.stride, support_grid=params.support_grid,
                             max_tracks=params.max_tracks, max_pending=params.max_pending,
                             queue_size=params.queue_size, use_image_support=params.use_image_support,
                             blocking=False, sync_slop=params.sync_slop, intrinsics=params.intrinsics,
                             strict_frame_id=params.strict_frame_id)
        self.pipeline = LifterPipeline(make_lifter(), cfg, self._on_output, self._log, lifter_factory=make_lifter,
                                       expected_topics=self._published_topics)
        self.health = DiagnosticsTask(params.diagnostics_window, params.stale_after)
        self.hardware_id = ""
        out_qos = QoSProfile(depth=max(50, 4 * params.window), reliability=ReliabilityPolicy.RELIABLE)
        self.pub_ratios = node.create_publisher(PointCloud2, "depth_ratios", out_qos)
        self.pub_points = node.create_publisher(PointCloud2, "points", out_qos)
        # reliable (RViz's and Foxglove's default) with a short history: a slow viewer never holds the node up
        self.pub_debug = node.create_publisher(Image, "debug_image", QoSProfile(depth=2, reliability=ReliabilityPolicy.RELIABLE))
        self.pub_diag = node.create_publisher(DiagnosticArray, "/diagnostics", 10)
        qos = _qos(params)
        types = {"camera_info": CameraInfo, "tracks": PointCloud2, "support_tracks": PointCloud2, "image": Image,
                 "depth": Image}
        self.subs = {name: node.create_subscription(t, name, self._callback(name), qos) for name, t in types.items()}
        self.timer = node.create_timer(params.diagnostics_period, self.publish_diagnostics)
        self.flush_timer = None
        if params.flush_after > 0:
            self.flush_timer = node.create_timer(min(0.1, params.flush_after / 4), self._flush_if_idle)
        node.add_on_set_parameters_callback(self._on_set_parameters)

    def _published_topics(self) -> list[str]:
        """Input topics that have a publisher now (the first frame waits for each to deliver once)."""
        out = []
        for name, sub in self.subs.items():
            try:
                if self.node.count_publishers(sub.topic_name) > 0:
                    out.append(name)
            except Exception:  # noqa: BLE001 - a graph query must not stop a frame
                pass
        return out

    def _flush_if_idle(self) -> None:
        if self.pipeline.flush_idle(self.params.flush_after):
            self._log("info", f"no input for {self.params.flush_after:g} s: the frames still waiting are published")

    # ------------------------------------------------------------------------------ inputs
    def _callback(self, topic: str):
        def cb(msg: Any) -> None:
            if topic == "depth":
                self._last_depth = time.monotonic()
            elif topic == "camera_info":
                self._image_size = (int(msg.height), int(msg.width))
                fid = getattr(getattr(msg, "header", None), "frame_id", "")
                if isinstance(fid, str) and fid:
                    self.hardware_id = fid[:256]
            elif topic == "image" and self._debug_wanted():
                self._keep_image(msg)
            self.pipeline.on_message(topic, msg)
        return cb

    def _debug_wanted(self) -> bool:
        return self.pub_debug.get_subscription_count() > 0

    def _keep_image(self, msg: Any) -> None:
        try:
            self._images.put(self._ma.stamp_to_ns(msg.header.stamp), self._ma.image_to_rgb(msg, max_pixels=1 << 26))
        except Exception:  # noqa: BLE001 - a bad image is the pipeline's to count; the debug view just lacks it
            pass

    def _log(self, level: str, text: str) -> None:
        # one call site per severity: rclpy's logger rejects a call site whose severity changes
        lg = self.node.get_logger()
        if level == "debug":
            lg.debug(text)
        elif level == "warn":
            lg.warning(text)
        elif level == "error":
            lg.error(text)
        else:
            lg.info(text)

    # ------------------------------------------------------------------------------ outputs
    def _on_output(self, out: Any, frame_id: str) -> None:
        header = self._factory.header(int(out.stamp_ns), frame_id)
        self.pub_ratios.publish(self._ma.make_ratio_cloud(self._factory, header, out.ids, out.uv, out.ratio,
                                                          out.visible))
        if getattr(out, "xyz", None) is not None:
            ids, xyz, vis = out.finite_points()  # a track without a depth estimate yet is left out
            if self.params.points_filter == "visible":
                ids, xyz, vis = ids[vis], xyz[vis], vis[vis]
            self.pub_points.publish(self._ma.make_points_cloud(self._factory, header, ids, xyz, vis))
        self._publish_debug(out, header)

    def _publish_debug(self, out: Any, header: Any) -> None:
        if not self._debug_wanted():
            self._images.clear()
            return
        from seurat_ros.debug_image import render

        rgb = self._images.pop(int(out.stamp_ns))
        size = rgb.shape[:2] if rgb is not None else self._image_size
        if size is None:
            return
        img = render(rgb, size, out.uv, out.ratio, out.visible)
        self.pub_debug.publish(self._ma.make_image(self._factory, header, img, "rgb8"))

    # ------------------------------------------------------------------------------ parameters
    def _on_set_parameters(self, parameters: list) -> Any:
        """Validate every change first (ranges and read-only are rclpy's, from the descriptors), then apply."""
        from rcl_interfaces.msg import SetParametersResult

        changes: dict[str, Any] = {}
        for p in parameters:
            if p.name not in PARAMETERS:
                continue
            if p.name not in DYNAMIC:
                return SetParametersResult(successful=False, reason=f"parameter '{p.name}' is read-only")
            v = p.value
            default = PARAMETERS[p.name][0]
            if isinstance(default, float) and isinstance(v, int) and not isinstance(v, bool):
                v = float(v)
            if type(v) is not type(default):
                return SetParametersResult(successful=False,
                                           reason=f"parameter '{p.name}' must be of type {type(default).__name__}")
            why = check_choice(p.name, v)
            if why:
                return SetParametersResult(successful=False, reason=why)
            changes[p.name] = v
        if changes:
            try:
                self.apply(changes)
            except ValueError as exc:
                return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def apply(self, changes: dict[str, Any]) -> None:
        """Apply validated run-time parameter values (ValueError with a one-line reason when one is unusable)."""
        pipe = {k: changes[k] for k in ("max_tracks", "queue_size", "strict_frame_id") if k in changes}
        if pipe:
            self.pipeline.reconfigure(**pipe)
        if "symmetric" in changes:
            self._make_lifter.predictor.symmetric = bool(changes["symmetric"])
        if "diagnostics_period" in changes:
            self.timer.timer_period_ns = int(round(changes["diagnostics_period"] * 1e9))
        self.params = dataclasses.replace(self.params, **changes)
        self._log("info", "parameters set: " + ", ".join(f"{k}={v}" for k, v in changes.items()))

    def publish_diagnostics(self) -> None:
        from seurat_ros.diagnostics import diagnostic_array

        stamp = self.node.get_clock().now().to_msg()
        stats = self.pipeline.stats()
        name = f"{self.node.get_fully_qualified_name()}: lifter"
        self.pub_diag.publish(diagnostic_array(stats, stamp, name=name, health=self.health.update(stats),
                                               hardware_id=self.hardware_id or f"camera of {name}"))

    def shutdown(self) -> str:
        """Flush the pipeline, publish what it yields, and return a one-line summary."""
        from rclpy.duration import Duration

        for s in self.subs.values():
            self.node.destroy_subscription(s)
        self.subs = {}
        if self.flush_timer is not None:
            self.node.destroy_timer(self.flush_timer)
            self.flush_timer = None
        t0 = time.monotonic()
        report = self.pipeline.close(flush=True, timeout=60.0)
        for pub in (self.pub_ratios, self.pub_points):
            try:
                pub.wait_for_all_acked(Duration(seconds=1.0))
            except Exception:  # noqa: BLE001 - best effort on the way out
                pass
        self.publish_diagnostics()
        st = self.pipeline.stats()
        u = st.skipped_by_unit()
        return (f"frames in {st.frames_in}, out {st.frames_out} ({report.flushed} flushed in "
                f"{time.monotonic() - t0:.2f} s), lost {u['frames_lost']} (dropped {st.dropped_work}), "
                f"skipped {u['messages']} messages and {u['points']} points, not output {report.pending_dropped}")


def _first_line(exc: BaseException) -> str:
    """One line of an rcl error: its text without rcl's source locations (', at /path/file.c:123')."""
    import re

    text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    text = re.sub(r", at [^,]*\.c:\d+", "", text)
    return text.replace("Failed to parse ROS arguments: ", "")


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv if argv is None else argv)
    try:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions
        from rclpy.utilities import remove_ros_args
    except ImportError as exc:
        print(f"lifter: error: rclpy is not available ({exc})", file=sys.stderr)
        return 1
    try:
        extra = remove_ros_args(argv)[1:]
    except Exception as exc:  # noqa: BLE001 - malformed --ros-args (a -p without value, a bad params file)
        print(f"lifter: error: bad --ros-args: {_first_line(exc)}", file=sys.stderr)
        return EXIT_BAD_PARAMETER
    if extra:
        print(f"lifter: error: unexpected argument '{extra[0]}' (parameters go after --ros-args -p NAME:=VALUE)",
              file=sys.stderr)
        return EXIT_BAD_PARAMETER
    stop = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:  # noqa: BLE001 - e.g. malformed --ros-args
        print(f"lifter: error: cannot start ROS: {_first_line(exc)}", file=sys.stderr)
        return EXIT_BAD_PARAMETER
    node = None
    shell = None
    try:
        try:
            node = rclpy.create_node(NODE_NAME)
        except Exception as exc:  # noqa: BLE001 - e.g. a parameter file rcl could not apply
            raise StartupError(f"cannot create the node: {_first_line(exc)}") from None
        params = declare_parameters(node)
        make_lifter = build_lifter(params)
        shell = LifterNode(node, params, make_lifter)
        node.get_logger().info(
            f"lifter ready: window {params.window}, stride {params.stride}, device {params.device}, "
            f"inputs {params.qos_reliability}, checkpoint {make_lifter.checkpoint}; "
            f"listening on {node.get_namespace().rstrip('/')}/tracks")
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        while not stop.is_set() and rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
        summary = shell.shutdown()
        node.get_logger().info(f"lifter stopped: {summary}")
        executor.shutdown()  # before the context goes: a collected executor would touch a dead context
        return 0
    except StartupError as exc:
        print(f"lifter: error: {exc}", file=sys.stderr)
        return EXIT_BAD_PARAMETER
    except KeyboardInterrupt:
        if shell is not None:
            shell.shutdown()
        return 0
    finally:
        if node is not None:
            try:
                node.destroy_node()
            except Exception:  # noqa: BLE001
                pass
        try:
            rclpy.try_shutdown()
        except Exception:  # noqa: BLE001
            pass
        for s, h in old.items():
            signal.signal(s, h)


if __name__ == "__main__":
    sys.exit(main())
