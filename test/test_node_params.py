"""The lifter over real DDS: run-time parameters through the parameter services (set, validated,
taking effect), the `points_filter` parameter, and `debug_image` (tracks drawn coloured by ratio)
for a subscriber; also the launch file's way of starting it (a params file, remaps, use_sim_time).
"""
from __future__ import annotations

import signal
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
import yaml

import seurat_ros.msg_adapters as ma
import ros_helpers as rh

torch.set_num_threads(1)

ROOT = Path(__file__).resolve().parents[1]
BASE = {"qos_reliability": "reliable", "qos_depth": 200, "queue_size": 64, "diagnostics_period": 0.2}


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("params")
    return {"dir": d, "scene": rh.small_scene(render=True), "ckpt": rh.tiny_checkpoint(d / "tiny.pt")}


# ------------------------------------------------------------------------------ parameter services
def _value(v: Any) -> Any:
    from rcl_interfaces.msg import ParameterType, ParameterValue

    if isinstance(v, bool):
        return ParameterValue(type=ParameterType.PARAMETER_BOOL, bool_value=v)
    if isinstance(v, int):
        return ParameterValue(type=ParameterType.PARAMETER_INTEGER, integer_value=v)
    if isinstance(v, float):
        return ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=v)
    return ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=str(v))


def _call(g: rh.Graph, srv_type: Any, name: str, request: Any, timeout: float = 30.0) -> Any:
    cli = g.node.create_client(srv_type, name)
    try:
        assert cli.wait_for_service(timeout_sec=timeout), f"no service {name}"
        fut = cli.call_async(request)
        assert rh.wait_for(fut.done, timeout), f"{name}: no answer"
        return fut.result()
    finally:
        g.node.destroy_client(cli)


def set_parameters(g: rh.Graph, node: str, values: dict[str, Any]) -> list[tuple[bool, str]]:
    """(successful, reason) per parameter, through `<node>/set_parameters`."""
    from rcl_interfaces.msg import Parameter
    from rcl_interfaces.srv import SetParameters

    req = SetParameters.Request(parameters=[Parameter(name=k, value=_value(v)) for k, v in values.items()])
    res = _call(g, SetParameters, f"{node}/set_parameters", req)
    return [(r.successful, r.reason) for r in res.results]


def get_parameters(g: rh.Graph, node: str, names: list[str]) -> dict[str, Any]:
    from rcl_interfaces.srv import GetParameters
    from rclpy.parameter import parameter_value_to_python

    res = _call(g, GetParameters, f"{node}/get_parameters", GetParameters.Request(names=names))
    return {n: parameter_value_to_python(v) for n, v in zip(names, res.values)}


def describe(g: rh.Graph, node: str, names: list[str]) -> dict[str, Any]:
    from rcl_interfaces.srv import DescribeParameters

    res = _call(g, DescribeParameters, f"{node}/describe_parameters", DescribeParameters.Request(names=names))
    return {d.name: d for d in res.descriptors}


# ------------------------------------------------------------------------------ tests
def _publish(g: rh.Graph, scene, frames, **kw) -> None:
    f = ma.rclpy_factory()
    for t in frames:
        for topic, msg in rh.scene_frame_messages(f, scene, t, **kw):
            g.publish(topic, msg)
        time.sleep(1 / 30)


def test_dynamic_parameters_over_the_parameter_service(data):
    from sensor_msgs.msg import Image
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    scene = data["scene"]
    stamps = [int(s) for s in scene.frame_stamps()]
    g = rh.Graph()
    debug: dict[int, Any] = {}
    g.node.create_subscription(Image, "/debug_image",
                               lambda m: debug.__setitem__(ma.stamp_to_ns(m.header.stamp), m),
                               QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE))
    lp = rh.start_lifter(data["dir"], {**BASE, "checkpoint": str(data["ckpt"])})
    try:
        _run_dynamic(g, lp, scene, stamps, debug)
    finally:
        if lp.alive():
            lp.stop(signal.SIGKILL)
        g.close()


def _run_dynamic(g, lp, scene, stamps, debug) -> None:
    try:
        assert g.wait_connected(("camera_info", "tracks", "image", "depth"), 90), lp.log()
        d = describe(g, "/lifter", ["max_tracks", "window", "points_filter"])
        assert not d["max_tracks"].read_only and d["window"].read_only
        assert d["max_tracks"].integer_range[0].to_value == 1 << 20
        # rejected, each with its reason; nothing changes
        ok, why = set_parameters(g, "/lifter", {"window": 4})[0]
        assert not ok and "read-only" in why, why
        ok, why = set_parameters(g, "/lifter", {"queue_size": 0})[0]
        assert not ok and "range" in why, why
        ok, why = set_parameters(g, "/lifter", {"points_filter": "some"})[0]
        assert (ok, why) == (False, "parameter 'points_filter'='some' must be one of: all, visible")
        ok, why = set_parameters(g, "/lifter", {"max_tracks": "many"})[0]
        assert not ok, why
        assert get_parameters(g, "/lifter", ["window", "queue_size", "points_filter", "max_tracks"]) == {
            "window": 8, "queue_size": 64, "points_filter": "all", "max_tracks": 4096}
        # accepted, and in effect for the frames that follow
        assert set_parameters(g, "/lifter", {"points_filter": "visible", "symmetric": True, "still_reference": "on",
                                             "background_reference": False, "background_rotation": False,
                                             "diagnostics_period": 0.1}) == [(True, "")] * 6
        _publish(g, scene, range(8), image=True)
        counts = [ma.read_tracks(dict(rh.scene_frame_messages(ma.ROSBAGS, scene, t))["tracks"]).ids.size
                  for t in range(scene.num_frames)]
        limit = min(counts[8:]) - 1                                   # every later frame is over it
        assert set_parameters(g, "/lifter", {"max_tracks": limit}) == [(True, "")]
        assert get_parameters(g, "/lifter", ["max_tracks"]) == {"max_tracks": limit}
        _publish(g, scene, range(8, scene.num_frames), image=True)
        assert rh.wait_for(lambda: int(g.last_diag().get("skipped/too_many_tracks", 0)) == scene.num_frames - 8, 20), \
            (counts, limit, {k: v for k, v in g.last_diag().items() if "skip" in k or "messages" in k}) or \
            g.last_diag()
        assert rh.wait_for(lambda: len(g.ratios.arrays) >= 4, 60), lp.log()
        rc = lp.stop()
        assert rc == 0 and "Traceback" not in lp.log(), lp.log()
        log = lp.log()
    finally:
        if lp.alive():
            lp.stop(signal.SIGKILL)
    if True:
        diag = g.last_diag()
        # frames 8.. had more tracks than the new max_tracks: skipped, counted; frames 0-7 came out
        assert int(diag["skipped/too_many_tracks"]) == scene.num_frames - 8
        for text in ("points_filter=visible", "symmetric=True", "still_reference=on", "background_reference=False",
                     "diagnostics_period=0.1",
                     "max_tracks="):
            assert "parameters set: " + text in log, log
        assert rh.wait_for(lambda: len(g.points.arrays) == len(g.ratios.arrays), 10)
        assert sorted(g.ratios.arrays) == stamps[:8]
        for s, pts in g.points.arrays.items():                       # points_filter=visible
            assert (pts["visible"] == 1).all() and np.isfinite(pts["x"]).all()
            assert len(pts) < len(g.ratios.arrays[s]) or (g.ratios.arrays[s]["visible"] == 1).all()
        assert any(len(p) < len(g.ratios.arrays[s]) for s, p in g.points.arrays.items())
        # debug_image: one per output frame, the input image with the tracks drawn on it
        assert rh.wait_for(lambda: set(debug) == set(g.ratios.arrays), 10), (sorted(debug), sorted(g.ratios.arrays))
        s0 = stamps[0]
        img = ma.image_to_rgb(debug[s0])
        assert debug[s0].header.frame_id == "camera_optical" and img.shape == (scene.height, scene.width, 3)
        src = scene.images[0] if scene.images is not None else rh.fallback_image(scene, 0)
        changed = (np.abs(img.astype(int) - src.astype(int)).sum(axis=2) > 30)
        r = g.ratios.arrays[s0]
        u, v = np.round(r["u"]).astype(int), np.round(r["v"]).astype(int)
        inside = (u >= 0) & (u < scene.width) & (v >= 0) & (v < scene.height)
        assert changed[v[inside], u[inside]].mean() > 0.9            # a dot at every track
        assert changed.mean() < 0.6                                  # the image around them is kept


def test_params_file_remaps_and_sim_time_as_the_launch_file_passes_them(data, tmp_path):
    """launch_ros starts a Node with `--ros-args -r __node:= -r __ns:= --params-file FILE
    --params-file OVERRIDES -r from:=to ...`; the same arguments, given to the real lifter."""
    from rosgraph_msgs.msg import Clock

    shipped = yaml.safe_load((ROOT / "config" / "lifter.yaml").read_text())["/**"]["ros__parameters"]
    overrides = tmp_path / "overrides.yaml"
    overrides.write_text(yaml.safe_dump({"/**": {"ros__parameters": {
        "checkpoint": str(data["ckpt"]), "use_sim_time": True, "window": 6, "stride": 3,
        "qos_reliability": "reliable", "diagnostics_period": 0.2}}}))
    args = ["-r", "__node:=lifter", "-r", "__ns:=/cam", "--params-file", str(ROOT / "config" / "lifter.yaml"),
            "--params-file", str(overrides), "-r", "tracks:=/tracker/tracks", "-r", "points:=seurat/points",
            "-r", "depth:=aligned_depth_to_color/image_raw"]
    from builtin_interfaces.msg import Time
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CameraInfo, Image, PointCloud2

    g = rh.Graph()
    qos = QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE)
    pub_tracks = g.node.create_publisher(PointCloud2, "/tracker/tracks", qos)
    pub_info = g.node.create_publisher(CameraInfo, "/cam/camera_info", qos)
    pub_depth = g.node.create_publisher(Image, "/cam/aligned_depth_to_color/image_raw", qos)
    pub_clock = g.node.create_publisher(Clock, "/clock", 10)
    got: dict[int, Any] = {}
    g.node.create_subscription(PointCloud2, "/cam/seurat/points",
                               lambda m: got.__setitem__(ma.stamp_to_ns(m.header.stamp), m), qos)
    diag_secs: list[int] = []
    g.node.create_subscription(DiagnosticArray, "/diagnostics", lambda m: diag_secs.append(m.header.stamp.sec), 50)
    lp = rh.start_lifter(data["dir"], {}, ros_args=args)
    try:
        assert rh.wait_for(lambda: pub_tracks.get_subscription_count() >= 1 and pub_depth.get_subscription_count() >= 1
                           and g.node.count_publishers("/cam/seurat/points") >= 1, 90), lp.log()
        values = get_parameters(g, "/cam/lifter", list(shipped) + ["use_sim_time"])
        assert values["use_sim_time"] is True and values["window"] == 6 and values["stride"] == 3
        for k, v in shipped.items():                                  # the rest from the shipped file
            if k not in ("checkpoint", "window", "stride", "qos_reliability", "diagnostics_period"):
                assert values[k] == v, k
        # simulated time: /diagnostics is stamped with /clock's time
        for _ in range(20):
            pub_clock.publish(Clock(clock=Time(sec=1234, nanosec=0)))
            time.sleep(0.1)
        assert rh.wait_for(lambda: 1234 in diag_secs, 10), diag_secs[-5:]
        f = ma.rclpy_factory()
        scene = data["scene"]
        for t in range(scene.num_frames):
            m = dict(rh.scene_frame_messages(f, scene, t, support=False))
            pub_info.publish(m["camera_info"])
            pub_tracks.publish(m["tracks"])
            pub_depth.publish(m["depth"])
            time.sleep(1 / 30)
        assert rh.wait_for(lambda: len(got) >= 4, 60), lp.log()
        assert lp.stop() == 0 and "Traceback" not in lp.log(), lp.log()
        assert rh.wait_for(lambda: len(got) == scene.num_frames, 10), (len(got), lp.log())
        assert "window 6, stride 3" in lp.log()
    finally:
        if lp.alive():
            lp.stop(signal.SIGKILL)
        g.close()
