"""The `lifter` node over real DDS: a separate process fed frame by frame from this process.

- every frame's depth_ratios and points arrive once, with the input stamp and frame_id, equal
  (1e-5) to what `seurat replay` writes for the same bag; input-to-output latency is printed;
- fed only `image` (no support_tracks): output for every frame (LK supporting grid);
- each bad input leaves the node alive and is counted in /diagnostics;
- SIGINT / SIGTERM: pending frames flushed, exit 0, no traceback.
"""
from __future__ import annotations

import signal
import time

import numpy as np
import pytest
import torch

import seurat_ros.msg_adapters as ma
import ros_helpers as rh
from seurat_ros import cli

torch.set_num_threads(1)

BASE = {"qos_reliability": "reliable", "qos_depth": 200, "queue_size": 64, "diagnostics_period": 0.2}


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("node")
    scene = rh.small_scene(render=True)
    return {"dir": d, "scene": scene, "ckpt": rh.tiny_checkpoint(d / "tiny.pt")}


@pytest.fixture()
def graph(request):
    g = rh.Graph(getattr(request, "param", ""))
    yield g
    g.close()


def _publish_scene(g: rh.Graph, scene, period: float = 1 / 30, **kw) -> dict[int, float]:
    """Publish every frame; returns stamp -> monotonic time its last message was published."""
    f = ma.rclpy_factory()
    sent = {}
    for t in range(scene.num_frames):
        for topic, msg in rh.scene_frame_messages(f, scene, t, **kw):
            g.publish(topic, msg)
        sent[int(scene.frame_stamps()[t])] = time.monotonic()
        time.sleep(period)
    return sent


def _start(data, graph, topics=("camera_info", "tracks"), namespace=None, **params):
    lp = rh.start_lifter(data["dir"], {**BASE, "checkpoint": str(data["ckpt"]), **params}, namespace=namespace)
    if not graph.wait_connected(topics, timeout=90):
        lp.stop(signal.SIGKILL)
        pytest.fail("the lifter did not come up:\n" + lp.log())
    return lp


def _stop_clean(lp: rh.LifterProcess, sig=signal.SIGINT) -> str:
    rc = lp.stop(sig)
    log = lp.log()
    assert rc == 0, log
    assert "Traceback" not in log, log
    assert "lifter stopped" in log, log
    return log


def test_node_outputs_every_frame_once_equal_to_replay(data, graph, tmp_path, capsys):
    scene = data["scene"]
    stamps = [int(s) for s in scene.frame_stamps()]
    lp = _start(data, graph, topics=("camera_info", "tracks", "support_tracks", "depth"))
    sent = _publish_scene(graph, scene)
    # the last frames are final only at the end of the stream: SIGTERM flushes them
    assert rh.wait_for(lambda: len(graph.ratios.arrays) >= len(stamps) - 7, 60), lp.log()
    lat = [graph.ratios.times[s] - sent[s] for s in stamps if s in graph.ratios.times]
    assert rh.wait_for(lambda: int(graph.last_diag().get("io_latency_ms/count", 0)) >= len(lat), 10)
    inside = graph.last_diag()
    _stop_clean(lp, signal.SIGTERM)
    assert rh.wait_for(lambda: len(graph.ratios.arrays) == len(stamps) and len(graph.points.arrays) == len(stamps), 10)
    time.sleep(0.3)
    assert sorted(graph.ratios.arrays) == stamps and set(graph.ratios.counts.values()) == {1}
    assert sorted(graph.points.arrays) == stamps and set(graph.points.counts.values()) == {1}
    assert set(graph.ratios.frame_ids.values()) == {"camera_optical"}

    bag = rh.write_scene_input_bag(scene, tmp_path / "in.mcap")
    out = tmp_path / "out.mcap"
    assert cli.main(["replay", str(bag), str(out), "--checkpoint", str(data["ckpt"]), "--no-progress"]) == 0
    ref = rh.read_output_bag(out)
    for s in stamps:
        a, b = graph.ratios.arrays[s], ref["/depth_ratios"][s][1]
        assert np.array_equal(a["track_id"], b["track_id"]) and np.array_equal(a["visible"], b["visible"])
        np.testing.assert_allclose(a["ratio"], b["ratio"], atol=1e-5, rtol=0)
        np.testing.assert_allclose(np.stack([a["u"], a["v"]]), np.stack([b["u"], b["v"]]), atol=1e-5, rtol=0)
        p, q = graph.points.arrays[s], ref["/points"][s][1]
        np.testing.assert_allclose(np.stack([p["x"], p["y"], p["z"]]), np.stack([q["x"], q["y"], q["z"]]),
                                   atol=1e-5, rtol=0, equal_nan=True)
    with capsys.disabled():
        ms = 1e3 * np.array(lat)
        print(f"\n[lifter over DDS] input-to-output latency (frames published at 30 Hz, window 8 / stride 4, "
              f"tiny CPU model): mean {ms.mean():.1f} ms, median {np.median(ms):.1f} ms, max {ms.max():.1f} ms "
              f"over {len(ms)} frames; inside the node (first message -> publish): mean "
              f"{float(inside['io_latency_ms/mean']):.1f} ms; per window {float(inside['window_latency_ms/mean']):.1f} ms")


@pytest.mark.parametrize("graph", ["/cam"], indirect=True)
def test_node_image_only_uses_lk_support(data, graph):
    """Also: in a namespace, every topic name moves with it (relative names)."""
    scene = data["scene"]
    lp = _start(data, graph, topics=("camera_info", "tracks", "image"), namespace="/cam")
    _publish_scene(graph, scene, support=False, image=True, depth=False)
    assert rh.wait_for(lambda: len(graph.ratios.arrays) >= scene.num_frames - 7, 60), lp.log()
    assert rh.wait_for(lambda: graph.last_diag().get("support_source") == "image", 10), graph.last_diag()
    _stop_clean(lp)
    assert rh.wait_for(lambda: len(graph.ratios.arrays) == scene.num_frames, 10)
    assert set(graph.ratios.counts.values()) == {1}
    assert graph.points.arrays == {}  # no depth received: no points



def test_node_bad_parameter_is_one_line(data, tmp_path):
    lp = rh.start_lifter(tmp_path, {"checkpoint": str(tmp_path / "missing.pt")})
    rc = lp.proc.wait(60)
    assert rc == 2
    assert lp.log().strip().splitlines() == [f"lifter: error: checkpoint not found: {tmp_path / 'missing.pt'}"]
    lp = rh.start_lifter(tmp_path, {"checkpoint": str(data["ckpt"]), "precision": "fp16"})
    assert lp.proc.wait(60) == 2
    assert lp.log().strip().splitlines() == [
        "lifter: error: parameter 'precision'='fp16' must be one of: auto, fp32, bf16, bf16_weights"]


def _bad_cloud(f, header):
    """A PointCloud2 whose data is shorter than width * point_step claims."""
    good = ma.make_tracks_cloud(f, header, np.arange(4, dtype=np.uint32), np.zeros((4, 2), np.float32),
                                np.ones(4, bool))
    good.data = good.data[:10]
    return good


def test_node_survives_and_counts_bad_inputs(data, graph):
    scene = data["scene"]
    f = ma.rclpy_factory()
    lp = _start(data, graph, topics=("camera_info", "tracks", "depth"), max_pending=4)
    stamps = [int(s) for s in scene.frame_stamps()]

    def frame(t: int, **kw):
        return dict(rh.scene_frame_messages(f, scene, t, support=False, **kw))

    def send(msgs: dict, order=("camera_info", "tracks", "image", "depth")):
        for k in order:
            if k in msgs:
                graph.publish(k, msgs[k])
        time.sleep(0.05)

    for t in range(3):
        send(frame(t))
    m = frame(3)
    m["tracks"] = _bad_cloud(f, m["tracks"].header)                    # malformed cloud
    send(m)
    m = frame(4)
    tr = ma.read_tracks(m["tracks"])
    uv = tr.uv.copy()
    uv[:3] = np.nan                                                    # NaN u/v
    uv[3:5] = [[1e4, 5.0], [-20.0, 5.0]]                               # out-of-image u/v
    m["tracks"] = ma.make_tracks_cloud(f, m["tracks"].header, tr.ids, uv, tr.vis)
    send(m)
    m = frame(5)
    m["camera_info"] = ma.make_camera_info(f, m["camera_info"].header, scene.K, scene.width * 2, scene.height)
    send(m)                                                            # resolution change
    m = frame(6)
    m["depth"] = ma.make_image(f, m["depth"].header, np.ones((8, 8), np.float32), "32FC1")
    send(m)                                                            # depth of the wrong size
    m = frame(7)
    img = ma.make_image(f, m["tracks"].header, np.zeros((scene.height, scene.width, 3), np.uint8), "rgb8")
    img.encoding = "yuv422_weird"
    m["image"] = img                                                   # unknown encoding
    send(m)
    send(frame(7))                                                     # duplicate stamp (all topics)
    old = frame(1)
    for k in ("camera_info", "tracks"):
        old[k].header.stamp = f.time(*divmod(stamps[0] - 1000, 1_000_000_000))
    send(old, order=("camera_info", "tracks"))                         # older than the last frame
    for t in range(8, scene.num_frames):
        send(frame(t))

    want = {"skipped/malformed_tracks", "skipped/invalid_uv_points", "skipped/camera_info_resolution_changed",
            "skipped/depth_size_mismatch", "skipped/malformed_image", "skipped/duplicate_stamp",
            "skipped/out_of_order_stamp", "skipped/incomplete_frame"}
    ok = rh.wait_for(lambda: want <= set(graph.last_diag()) and int(graph.last_diag().get("frames_out", 0)) >= 4, 30)
    d = graph.last_diag()
    assert ok, (sorted(set(want) - set(d)), d, lp.log()[-3000:])
    assert lp.alive()
    assert int(d["skipped/invalid_uv_points"]) == 5
    assert int(d["skipped/malformed_tracks"]) == 1 and int(d["skipped/camera_info_resolution_changed"]) == 1
    assert int(d["skipped/depth_size_mismatch"]) == 1 and int(d["skipped/malformed_image"]) == 1
    assert int(d["skipped/duplicate_stamp"]) >= 3 and int(d["skipped/out_of_order_stamp"]) == 2
    log = _stop_clean(lp)
    # every good frame came out once, in stamp order; the malformed and resized frames did not
    got = sorted(graph.ratios.arrays)
    assert set(graph.ratios.counts.values()) == {1}
    assert stamps[3] not in got and stamps[5] not in got
    assert set(stamps) - set(got) == {stamps[3], stamps[5]}, log
    a = graph.ratios.arrays[stamps[4]]
    assert not np.isin(tr.ids[:5], a["track_id"][a["visible"] == 1]).any()  # bad u/v: not visible there
