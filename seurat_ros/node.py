"""The `lifter` node (CONTRACT §1): a thin rclpy shell over `LifterPipeline`.

    ros2 run seurat_ros lifter --ros-args -r __ns:=/cam -p window:=8 -p device:=cuda

In (relative names): camera_info, tracks, support_tracks, image, depth.
Out: depth_ratios, points (only while depth is received), debug_image (only while subscribed),
/diagnostics at ~1 Hz (levels from a sliding window, `seurat_ros.diagnostics.DiagnosticsTask`).
The model runs on the pipeline's worker thread; subscription callbacks only convert and queue.
The parameters are those of `seurat_ros.config.LifterConfig` (declared from it, with its
descriptions and ranges); its dynamic ones can be set while the node runs (validated).
`flush_after` seconds without input: the frames still waiting are published (end of stream).
SIGINT / SIGTERM: pending frames are flushed (or reported), then the node exits 0.
Unknown parameters and malformed --ros-args stop it at start with a one-line error (exit 2).
"""
from __future__ import annotations

import signal
import sys
import threading
import time
from typing import Any, Sequence

from seurat_ros.config import PARAMS, LifterConfig, Param, check_choice, check_value
from seurat_ros.lifter_factory import LifterBuildError, LifterFactory, explain
from seurat_ros.lifter_factory import build_lifter as _build
from seurat_ros.errors import StartupError

NODE_NAME = "lifter"
#: the node's words for why it has no lifter (`seurat_ros.lifter_factory.explain`)
BUILD_MESSAGES = {"no_cuda": "device 'cuda' requested but torch sees no CUDA device",
                  "checkpoint_missing": "checkpoint not found: {path}",
                  "checkpoint_bad": "cannot load checkpoint '{checkpoint}': {detail}"}
EXIT_BAD_PARAMETER = 2
#: the node's parameters (seurat_ros.config.LifterConfig)
NodeParams = LifterConfig
#: parameters every node has, or that rclpy's QoS overrides use
ALWAYS_ALLOWED = ("use_sim_time", "start_type_description_service")
ALLOWED_PREFIXES = ("qos_overrides.",)


def _descriptor(p: Param) -> Any:
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

    d = ParameterDescriptor(name=p.name, description=p.text, read_only=not p.dynamic)
    if p.type is int and p.range is not None:
        d.integer_range = [IntegerRange(from_value=int(p.range[0]), to_value=int(p.range[1]), step=1)]
    elif p.type is float and p.range is not None:
        d.floating_point_range = [FloatingPointRange(from_value=float(p.range[0]), to_value=float(p.range[1]),
                                                     step=0.0)]
    elif p.type is str and p.choices is not None:
        d.additional_constraints = "one of: " + ", ".join(p.choices)
    return d


def declare_parameters(node: Any) -> NodeParams:
    """Declare every parameter (descriptions, ranges) and read them; StartupError on a bad value."""
    import difflib

    from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
    from rclpy.parameter import Parameter

    overrides = getattr(node, "_parameter_overrides", {})
    for name in sorted(overrides):
        if name in PARAMS or name in ALWAYS_ALLOWED or name.startswith(ALLOWED_PREFIXES):
            continue
        near = difflib.get_close_matches(name, list(PARAMS), n=1)
        raise StartupError(f"unknown parameter '{name}'" + (f" (did you mean '{near[0]}'?)" if near else
                                                            f" (known: {', '.join(PARAMS)})"))
    values: dict[str, Any] = {}
    for name, p in PARAMS.items():
        given = overrides.get(name)
        if p.type is float and given is not None and type(given.value) is int:
            overrides[name] = Parameter(name, value=float(given.value))  # `:=2` for a float parameter
        try:
            v = node.declare_parameter(name, p.default, _descriptor(p)).value
        except InvalidParameterTypeException as exc:
            raise StartupError(f"parameter '{name}' must be of type {p.type.__name__} ({exc})") from None
        except InvalidParameterValueException:
            raise StartupError(f"parameter '{name}' is out of range {p.range[0]}..{p.range[1]}") from None
        if p.type is float and isinstance(v, int):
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


def build_lifter(params: NodeParams) -> LifterFactory:
    """A factory of StreamingLifters sharing the checkpoint's WindowPredictor (a fresh one when the
    stream restarts; `seurat_ros.lifter_factory`); StartupError with a one-line reason."""
    try:
        from seurat_ros.model.lifting.predictor import keep_freed_memory

        keep_freed_memory()  # process-wide: every window reuses the last one's pages (docs/perf.md)
        return _build(params)
    except ImportError as exc:
        raise StartupError(f"the model is not available in this build ({exc})") from None
    except LifterBuildError as exc:
        raise StartupError(explain(exc, BUILD_MESSAGES, params.checkpoint or "shipped")) from None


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

        cfg = PipelineConfig.from_config(params, blocking=False)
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
            spec = PARAMS.get(p.name)
            if spec is None:
                continue
            if not spec.dynamic:
                return SetParametersResult(successful=False, reason=f"parameter '{p.name}' is read-only")
            v = p.value
            if spec.type is float and isinstance(v, int) and not isinstance(v, bool):
                v = float(v)
            if type(v) is not spec.type:
                return SetParametersResult(successful=False,
                                           reason=f"parameter '{p.name}' must be of type {spec.type.__name__}")
            why = check_choice(p.name, v) or check_value(p.name, v)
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
        if "background_reference" in changes:
            self._make_lifter.predictor.background_reference = bool(changes["background_reference"])
        if "background_rotation" in changes:
            self._make_lifter.predictor.background_rotation = bool(changes["background_rotation"])
        if "still_reference" in changes:
            self._make_lifter.predictor.set_still_reference(
                self.params.replace(still_reference=changes["still_reference"]).still_reference_flag())
        if "diagnostics_period" in changes:
            self.timer.timer_period_ns = int(round(changes["diagnostics_period"] * 1e9))
        self.params = self.params.replace(**changes)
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
    """The `lifter` node: 0 after a clean stop; a `StartupError` is the one place start-up errors
    become a line `lifter: error: <reason>` on stderr and the exit code (2 bad parameter or argument,
    1 no rclpy)."""
    try:
        return _run(list(sys.argv if argv is None else argv))
    except StartupError as exc:
        print(f"lifter: error: {exc}", file=sys.stderr)
        return exc.exit_code


def _run(argv: list[str]) -> int:
    try:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions
        from rclpy.utilities import remove_ros_args
    except ImportError as exc:
        raise StartupError(f"rclpy is not available ({exc})", exit_code=1) from None
    try:
        extra = remove_ros_args(argv)[1:]
    except Exception as exc:  # noqa: BLE001 - malformed --ros-args (a -p without value, a bad params file)
        raise StartupError(f"bad --ros-args: {_first_line(exc)}", EXIT_BAD_PARAMETER) from None
    if extra:
        raise StartupError(f"unexpected argument '{extra[0]}' (parameters go after --ros-args -p NAME:=VALUE)",
                           EXIT_BAD_PARAMETER)
    stop = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:  # noqa: BLE001 - e.g. malformed --ros-args
        raise StartupError(f"cannot start ROS: {_first_line(exc)}", EXIT_BAD_PARAMETER) from None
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
