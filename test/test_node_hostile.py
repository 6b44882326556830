"""The `lifter` node over real DDS against what a hostile stream does (issue 15): depth that lags
its tracks, a looping stream, a warning followed by an error, a 0x0 image, an out-of-range
camera_info, a lone future stamp, all-NaN depth. The node stays up and publishes every valid frame."""
from __future__ import annotations

import signal
import time
import types

import numpy as np
import pytest
import torch

import seurat_ros.msg_adapters as ma
import ros_helpers as rh

torch.set_num_threads(1)

BASE = {"qos_reliability": "reliable", "qos_depth": 200, "queue_size": 64, "diagnostics_period": 0.2,
        "flush_after": 0.0}


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("node_hostile")
    return {"dir": d, "scene": rh.small_scene(frames=16, render=False), "ckpt": rh.tiny_checkpoint(d / "tiny.pt")}




def _start(data, graph, topics, **params):
    lp = rh.start_lifter(data["dir"], {**BASE, "checkpoint": str(data["ckpt"]), **params})
    if not graph.wait_connected(topics, timeout=90):
        lp.stop(signal.SIGKILL)
        pytest.fail("the lifter did not come up:\n" + lp.log())
    return lp


def test_log_severities_from_one_logger_never_raise():
    """rclpy raises when one call site logs with two severities: warn then error (and error then
    warn) through the node's log function must both just log."""
    import rclpy
    from rclpy.context import Context

    from seurat_ros.node import LifterNode

    ctx = Context()
    rclpy.init(context=ctx)
    try:
        node = rclpy.create_node("seurat_log_test", context=ctx)
        shell = types.SimpleNamespace(node=node)
        for order in (("warn", "error", "info", "debug", "warn"), ("error", "warn", "error")):
            for level in order:
                LifterNode._log(shell, level, f"a {level} message")
        node.destroy_node()
    finally:
        ctx.try_shutdown()


def test_node_depth_lagging_its_tracks_and_a_looping_stream(data, graph):
    """depth two frames behind its tracks: /points for every frame; the stream played twice
    (a looping bag): every frame of the second pass comes out too."""
    scene = data["scene"]
    f = ma.rclpy_factory()
    stamps = [int(s) for s in scene.frame_stamps()]
    lp = _start(data, graph, ("camera_info", "tracks", "support_tracks", "depth"))
    lag = 2
    for _ in range(2):
        held = []
        for t in range(scene.num_frames + lag):
            if t < scene.num_frames:
                msgs = dict(rh.scene_frame_messages(f, scene, t))
                for k in ("camera_info", "tracks", "support_tracks"):
                    graph.publish(k, msgs[k])
                held.append(msgs["depth"])
            if t >= lag:
                graph.publish("depth", held[t - lag])
            time.sleep(1 / 30)
        time.sleep(0.3)
    # the last window - 1 frames of the second pass wait for more input (flush_after is off here)
    assert rh.wait_for(lambda: sum(graph.ratios.counts.values()) >= 2 * len(stamps) - 7, 30), \
        (sorted(graph.ratios.counts.values()), graph.last_diag(), lp.log()[-2000:])
    rc = lp.stop(signal.SIGINT)
    assert rc == 0 and "Traceback" not in lp.log()
    time.sleep(0.3)
    assert all(graph.ratios.counts[s] == 2 for s in stamps), graph.ratios.counts
    assert all(graph.points.counts.get(s) == 2 for s in stamps), graph.points.counts
    d = graph.last_diag()
    assert int(d["stream_restarts"]) == 1 and int(d["frames_with/depth"]) == 2 * len(stamps), d


def test_node_survives_hostile_frames_and_keeps_publishing(data, graph):
    scene = data["scene"]
    f = ma.rclpy_factory()
    stamps = [int(s) for s in scene.frame_stamps()]
    lp = _start(data, graph, ("camera_info", "tracks", "image", "depth"))

    def send(msgs: dict) -> None:
        for k in ("camera_info", "tracks", "image", "depth"):
            if k in msgs:
                graph.publish(k, msgs[k])
        time.sleep(1 / 30)

    for t in range(scene.num_frames):
        m = dict(rh.scene_frame_messages(f, scene, t, support=False))
        h = m["tracks"].header
        if t == 3:                                                    # a warning first: malformed tracks
            m["tracks"].data = m["tracks"].data[:10]
        if t == 4:                                                    # then a camera_info far out of range
            m["camera_info"] = ma.make_camera_info(f, h, scene.K, 70000, 10)
        if t == 5:                                                    # a 0x0 rgb8 image
            m["image"] = ma.make_image(f, h, np.zeros((0, 0, 3), np.uint8), "rgb8")
        if t == 6:                                                    # one pair stamped an hour ahead
            future = f.header(stamps[t] + 3600 * 10**9, "camera_optical")
            send({"camera_info": ma.make_camera_info(f, future, scene.K, scene.width, scene.height),
                  "tracks": ma.make_tracks_cloud(f, future, *ma.read_tracks(m["tracks"]))})
        if t in (0, 1, 2):                                            # depth all NaN: no metric scale yet
            m["depth"] = ma.make_image(f, h, np.full((scene.height, scene.width), np.nan, np.float32), "32FC1")
        send(m)
    good = [s for i, s in enumerate(stamps) if i != 3]
    assert rh.wait_for(lambda: len(graph.ratios.arrays) >= len(good) - 7, 30), (graph.last_diag(), lp.log()[-3000:])
    assert lp.alive(), lp.log()[-3000:]
    d = graph.last_diag()
    rc = lp.stop(signal.SIGINT)
    log = lp.log()
    assert rc == 0 and "Traceback" not in log, log[-3000:]
    time.sleep(0.3)
    assert sorted(graph.ratios.arrays) == good and sorted(graph.points.arrays) == good, (d, log[-3000:])
    assert set(graph.ratios.counts.values()) == {1}
    for s in good:   # is_dense exactly when every point is finite
        p = graph.points.arrays[s]
        finite = bool(np.isfinite(np.stack([p["x"], p["y"], p["z"]])).all())
        assert graph.points.dense[s] == finite, s
    # no NaN is ever published, also for the frames whose depth was all NaN (only tracks with an estimate)
    assert all(graph.points.dense[s] for s in good)
    d = graph.last_diag()
    assert int(d["skipped/malformed_tracks"]) == 1 and int(d["skipped/malformed_camera_info"]) == 1, d
    assert int(d["skipped/image_size_mismatch"]) == 1 and int(d["skipped/stamp_jump"]) == 1, d
    assert int(d.get("skipped/worker_error", 0)) == 0 and int(d["stream_restarts"]) == 0, d
