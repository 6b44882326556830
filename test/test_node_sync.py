"""The `lifter` node over real DDS, as real drivers feed it (issue 13): depth stamped a few ms off
its frame (`sync_slop`), a camera_info published once, a stream that stops (`flush_after`), and
/diagnostics levels from a sliding window (WARN, back to OK, ERROR on silence)."""
from __future__ import annotations

import signal
import time

import numpy as np
import pytest
import torch

import seurat_ros.msg_adapters as ma
import ros_helpers as rh

torch.set_num_threads(1)

MS = 1_000_000


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("node_sync")
    return {"dir": d, "scene": rh.small_scene(frames=40, render=False), "ckpt": rh.tiny_checkpoint(d / "tiny.pt")}




def _levels(g: rh.Graph) -> list[int]:
    with g._lock:
        return [int(d["_level"]) for d in g.diag]


def test_node_approximate_sync_camera_info_once_flush_and_diagnostics(data, graph):
    scene = data["scene"]
    f = ma.rclpy_factory()
    stamps = [int(s) for s in scene.frame_stamps()]
    params = {"qos_reliability": "reliable", "qos_depth": 200, "queue_size": 64, "checkpoint": str(data["ckpt"]),
              "sync_slop": 0.006, "flush_after": 0.5, "diagnostics_period": 0.1, "diagnostics_window": 1.0,
              "stale_after": 2.0}
    lp = rh.start_lifter(data["dir"], params)
    if not graph.wait_connected(("camera_info", "tracks", "support_tracks", "depth"), timeout=90):
        lp.stop(signal.SIGKILL)
        pytest.fail("the lifter did not come up:\n" + lp.log())
    assert rh.wait_for(lambda: graph.last_diag().get("_message") == "waiting for input", 10), graph.last_diag()
    assert graph.last_diag()["_level"] == "0"                        # no input yet: not an error

    # one bad message first: WARN for one diagnostics window, then OK again
    bad = ma.make_image(f, f.header(stamps[0] - 50 * MS, "camera_optical"), np.zeros((4, 4), np.uint8), "mono8")
    graph.publish("depth", bad)
    for t in range(scene.num_frames):
        msgs = dict(rh.scene_frame_messages(f, scene, t))
        if t == 0:
            graph.publish("camera_info", msgs["camera_info"])          # once, as some drivers do
        graph.publish("tracks", msgs["tracks"])
        graph.publish("support_tracks", msgs["support_tracks"])
        d = msgs["depth"]
        d.header.stamp = f.time(*divmod(stamps[t] + (1 + t % 5) * MS, 10**9))   # 1..5 ms after the frame
        graph.publish("depth", d)
        time.sleep(1 / 30)
    t_end = time.monotonic()
    # the tail is published after flush_after seconds without input, while the node keeps running
    ok = rh.wait_for(lambda: len(graph.points.arrays) == len(stamps), 10)
    assert ok, (len(graph.points.arrays), graph.last_diag(), lp.log()[-2000:])
    assert time.monotonic() - t_end < 5.0 and lp.alive()
    assert sorted(graph.points.arrays) == stamps and set(graph.points.counts.values()) == {1}
    assert sorted(graph.ratios.arrays) == stamps
    assert rh.wait_for(lambda: int(graph.last_diag().get("idle_flushes", 0)) == 1, 5), graph.last_diag()
    d = graph.last_diag()
    assert int(d["events/matched_within_slop_depth"]) == len(stamps)
    assert int(d["events/camera_info_cached"]) == len(stamps) - 1
    assert int(d["frames_with/depth"]) == len(stamps) and int(d["skipped/malformed_depth"]) == 1
    assert d["_hardware_id"] == "camera_optical"
    assert float(d["rate_hz/in/tracks"]) >= 0.0
    # levels: WARN after the bad message, OK again within the stream, ERROR once input has stopped
    assert rh.wait_for(lambda: _levels(graph)[-1:] == [2], 6), graph.last_diag()
    assert "no input for" in graph.last_diag()["_message"]
    lv = _levels(graph)
    first_warn = lv.index(1)
    first_ok_after = lv.index(0, first_warn)
    assert 2 not in lv[:first_ok_after] and lv.index(2) > first_ok_after, lv

    # a later stream (newer stamps) is served as well: a new chain, everything published once
    later = [s + 10**10 for s in stamps[:12]]
    for t in range(12):
        for topic, msg in rh.scene_frame_messages(f, scene, t):
            msg.header.stamp = f.time(*divmod(later[t], 10**9))
            graph.publish(topic, msg)
        time.sleep(1 / 30)
    assert rh.wait_for(lambda: set(later) <= set(graph.points.arrays), 10), graph.last_diag()
    assert rh.wait_for(lambda: _levels(graph)[-1:] == [0], 5), graph.last_diag()   # input again: ERROR clears
    rc = lp.stop(signal.SIGINT)
    assert rc == 0 and "Traceback" not in lp.log()
    assert set(graph.points.counts.values()) == {1}
