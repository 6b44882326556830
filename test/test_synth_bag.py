"""Contract bags: `write_scene_bag` / `seurat synth` output read back by the independent mcap_ros2
reader (topics, CONTRACT §1 layouts, identical stamps per frame), the readers used by eval, and
bad input to `seurat synth`."""
from __future__ import annotations

import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from mcap_ros2.reader import read_ros2_messages

import seurat_ros.msg_adapters as ma
from seurat_ros.model.scene import Scene, Tracks
from seurat_ros.bagio import BagWriter
from seurat_ros.errors import SeuratError
from seurat_ros.scene_bag import (CONTRACT_TOPICS, TOPIC_TYPES, frame_tracks, read_contract_bag, read_gt,
                                  read_predictions, write_scene_bag)

H, W = 24, 32
K = np.array([[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]])
TRACK_LAYOUT = [("track_id", 0, 6, 1), ("u", 4, 7, 1), ("v", 8, 7, 1), ("visible", 12, 2, 1)]


def _tracks(xyz: np.ndarray, rng, start: np.ndarray, ids: np.ndarray, noise: float) -> Tracks:
    """Project (T, N, 3) points; tracks start at `start`, some are lost, some leave the image."""
    T, N, _ = xyz.shape
    uvw = xyz @ K.T
    uv = (uvw[..., :2] / uvw[..., 2:]).astype(np.float32) + rng.normal(0, noise, (T, N, 2)).astype(np.float32)
    t = np.arange(T)[:, None]
    alive = t >= start[None]
    alive[-2:, -1] = False  # the last track is lost before the end
    vis = alive & (rng.random((T, N)) > 0.25)
    uv[~alive] = np.nan
    return Tracks(uv=uv, vis=vis, alive=alive, ids=ids.astype(np.uint32))


def hand_scene(T: int = 6, N: int = 7, M: int = 12, seed: int = 0) -> Scene:
    rng = np.random.default_rng(seed)
    q0 = np.stack([rng.uniform(-0.6, 0.6, N), rng.uniform(-0.4, 0.4, N), rng.uniform(1.5, 4.0, N)], 1)
    vel = rng.normal(0, 0.05, (N, 3))
    q0[0] = [0.25, 0.0, 2.0]  # track 0 drifts out of the image to the right (u > W at t >= 3)
    vel[0] = [0.5, 0, 0]
    qxyz = (q0[None] + np.arange(T)[:, None, None] * vel[None]).astype(np.float32)
    s0 = np.stack([rng.uniform(-0.6, 0.6, M), rng.uniform(-0.4, 0.4, M), rng.uniform(1.5, 4.0, M)], 1)
    sxyz = np.repeat(s0[None], T, 0).astype(np.float32)
    q_first = rng.integers(0, 3, N)
    q_first[0] = 0
    qids = rng.permutation(1000)[:N] + 5
    gt = _tracks(qxyz, rng, q_first, qids, 0.0)
    query = Tracks(uv=gt.uv + rng.normal(0, 0.3, gt.uv.shape).astype(np.float32), vis=gt.vis ^ (rng.random((T, N)) < 0.1)
                   & gt.alive, alive=gt.alive, ids=gt.ids)
    support_gt = _tracks(sxyz, rng, rng.integers(0, T, M), np.arange(M), 0.0)
    mono = rng.uniform(1, 5, (T, H, W)).astype(np.float32)
    mono[:, 0, 0] = np.nan
    return Scene(seed=seed, family="dolly", K=K, height=H, width=W, query=query, query_gt=gt, query_first=q_first,
                 query_depth=qxyz[..., 2], query_xyz=qxyz, support=support_gt, support_gt=support_gt,
                 support_depth=sxyz[..., 2], images=rng.integers(0, 256, (T, H, W, 3), dtype=np.uint8),
                 mono_depth=mono, depth=mono)


def _mcap(out: Path) -> Path:
    return next(out.glob("*.mcap")) if out.is_dir() else out


def check_contract_layout(out: Path, expect_topics=CONTRACT_TOPICS, depth_encoding: str = "32FC1") -> dict[str, dict[int, object]]:
    """Read with mcap_ros2 only; assert topics, types, layouts and identical stamps; return topic -> stamp -> msg."""
    by_topic: dict[str, dict[int, object]] = defaultdict(dict)
    for m in read_ros2_messages(str(_mcap(out))):
        topic, msg = m.channel.topic, m.ros_msg
        assert m.schema.name == TOPIC_TYPES[topic]
        stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
        assert m.log_time_ns == stamp, "log time = header stamp"
        assert msg.header.frame_id == "camera_optical_frame"
        assert stamp not in by_topic[topic], f"duplicate stamp on {topic}"
        by_topic[topic][stamp] = msg
        if topic in ("/tracks", "/support_tracks"):
            assert [(f.name, f.offset, f.datatype, f.count) for f in msg.fields] == TRACK_LAYOUT
            assert msg.point_step == 16 and msg.height == 1 and not msg.is_bigendian
            assert msg.row_step == 16 * msg.width and len(msg.data) == 16 * msg.width
        elif topic == "/gt/points":
            assert {f.name: f.datatype for f in msg.fields} == {"x": 7, "y": 7, "z": 7, "track_id": 6, "visible": 2}
            assert msg.height == 1 and not msg.is_bigendian
        elif topic == "/image":
            assert msg.encoding == "rgb8" and msg.step == 3 * msg.width
        elif topic == "/depth":
            size = {"32FC1": 4, "16UC1": 2}[depth_encoding]
            assert msg.encoding == depth_encoding and msg.step == size * msg.width and not msg.is_bigendian
        elif topic == "/camera_info":
            assert msg.k[0] > 0 and msg.width > 0 and msg.height > 0
    assert set(by_topic) == set(expect_topics)
    stamps = [sorted(d) for d in by_topic.values()]
    assert all(s == stamps[0] for s in stamps), "every topic has exactly the same stamps"
    return by_topic


@pytest.mark.parametrize("name", ["bag", "one.mcap"])
def test_scene_bag_contents(tmp_path, name):
    sc = hand_scene()
    out = tmp_path / name
    summary = write_scene_bag(sc, out, progress=False)
    assert summary["frames"] == sc.num_frames and set(summary["topics"]) == set(CONTRACT_TOPICS)
    msgs = check_contract_layout(out)
    stamps = sc.frame_stamps()
    assert sorted(msgs["/tracks"]) == stamps.tolist()
    first = sc.query_first
    saw_outside = False
    for t, s in enumerate(stamps):
        tr = ma.read_tracks(msgs["/tracks"][int(s)])
        alive = sc.query.alive[t]
        inside = np.zeros_like(alive)
        uv = sc.query.uv[t]
        inside[alive] = ((uv[alive, 0] >= -0.5) & (uv[alive, 0] < W - 0.5) & (uv[alive, 1] >= -0.5)
                         & (uv[alive, 1] < H - 0.5))
        saw_outside |= bool((alive & ~inside).any())
        np.testing.assert_array_equal(tr.ids, sc.query.ids[inside])
        np.testing.assert_array_equal(tr.uv, uv[inside])
        np.testing.assert_array_equal(tr.vis, sc.query.vis[t][inside])
        sup = ma.read_tracks(msgs["/support_tracks"][int(s)])
        np.testing.assert_array_equal(sup.ids, frame_tracks(sc.support, t, H, W)[0])
        gt = ma.cloud_to_array(msgs["/gt/points"][int(s)])
        np.testing.assert_array_equal(gt["track_id"], sc.query.ids[first <= t])
        np.testing.assert_array_equal(np.stack([gt["x"], gt["y"], gt["z"]], 1), sc.query_xyz[t][first <= t])
        np.testing.assert_array_equal(gt["visible"] != 0, sc.query_gt.vis[t][first <= t])
        np.testing.assert_array_equal(ma.image_to_rgb(msgs["/image"][int(s)]), sc.images[t])
        np.testing.assert_array_equal(ma.depth_image_to_metres(msgs["/depth"][int(s)]), sc.mono_depth[t])
        assert ma.camera_info_to_intrinsics(msgs["/camera_info"][int(s)]).K.tolist() == K.tolist()
    assert saw_outside, "the hand scene must exercise the inside-the-image rule"

    fs = read_contract_bag(out)
    assert fs.stamps.tolist() == stamps.tolist() and fs.frame_id == "camera_optical_frame"
    assert set(fs.topics) == set(CONTRACT_TOPICS)
    np.testing.assert_array_equal(fs.frames[2].image, sc.images[2])
    assert fs.frames[1].K.tolist() == K.tolist() and (fs.frames[1].width, fs.frames[1].height) == (W, H)

    g = read_gt(out)
    order = np.argsort(sc.query.ids)
    np.testing.assert_array_equal(g.ids, sc.query.ids[order])
    present = np.arange(sc.num_frames)[:, None] >= first[order][None]
    np.testing.assert_array_equal(np.isfinite(g.xyz[..., 0]), present)
    np.testing.assert_array_equal(g.xyz[present], sc.query_xyz[:, order][present])
    np.testing.assert_array_equal(g.vis, sc.query_gt.vis[:, order] & present)


def test_scene_bag_depth_camera_16uc1(tmp_path):
    from seurat_ros.model.depth_sources import scene_depth_source, to_16uc1

    sc = hand_scene()
    sc.depth = (sc.mono_depth * 1.3).astype(np.float32)
    sc.depth[:, :2, :3] = 25.0                     # beyond the depth camera's range: holes
    out = tmp_path / "cam.mcap"
    summary = write_scene_bag(sc, out, progress=False, depth_kind="camera", depth_encoding="16UC1")
    assert summary["depth"] == "camera 16UC1"
    msgs = check_contract_layout(out, depth_encoding="16UC1")
    want = scene_depth_source(sc, "camera")
    for t, s in enumerate(sc.frame_stamps()):
        m = msgs["/depth"][int(s)]
        raw = np.frombuffer(bytes(m.data), "<u2").reshape(m.height, m.width)
        np.testing.assert_array_equal(raw, to_16uc1(want[t]))
        assert (raw[:2, :3] == 0).all()
        d = ma.depth_image_to_metres(m)
        ok = np.isfinite(want[t])
        assert np.isnan(d[~ok]).all()
        np.testing.assert_allclose(d[ok], sc.depth[t][ok], rtol=0.03)
    with pytest.raises(SeuratError, match="depth encoding"):
        write_scene_bag(sc, tmp_path / "x.mcap", progress=False, depth_encoding="8UC1")


def test_read_predictions_dense(tmp_path):
    f = ma.ROSBAGS
    out = tmp_path / "pred"
    with BagWriter(out) as w:
        for t, ids in enumerate([[3, 1], [1, 3, 8], [8]]):
            h = f.header(100 + t, "c")
            ids = np.array(ids)
            uv = np.stack([ids * 1.0, ids * 2.0], 1)
            w.write("/depth_ratios", ma.make_ratio_cloud(f, h, ids, uv, ids * 0.5 + t, ids != 3), 100 + t)
            if t:
                w.write("/points", ma.make_points_cloud(f, h, ids, np.stack([ids, ids, ids + t], 1), ids != 3), 100 + t)
    p = read_predictions(out)
    assert p.stamps.tolist() == [100, 101, 102] and p.ids.tolist() == [1, 3, 8]
    np.testing.assert_array_equal(p.ratio, np.float32([[0.5, 1.5, np.nan], [1.5, 2.5, 5.0], [np.nan, np.nan, 6.0]]))
    np.testing.assert_array_equal(p.visible, [[True, False, False], [True, False, True], [False, False, True]])
    assert p.uv[1, 2].tolist() == [8.0, 16.0]
    assert np.isnan(p.xyz[0]).all() and p.xyz[2, 2].tolist() == [8, 8, 10]


def _write_frames(out, frames):
    f = ma.ROSBAGS
    with BagWriter(out) as w:
        for topic, stamp in frames:
            h = f.header(stamp, "camera_optical_frame")
            msg = (ma.make_camera_info(f, h, K, W, H) if topic == "/camera_info"
                   else ma.make_tracks_cloud(f, h, np.arange(2), np.ones((2, 2)), np.ones(2, bool)))
            w.write(topic, msg, stamp)


def test_contract_bag_stamp_errors(tmp_path):
    _write_frames(tmp_path / "a", [("/camera_info", 1), ("/tracks", 1), ("/camera_info", 2)])
    with pytest.raises(SeuratError, match="stamps differ across topics: 2 is on /camera_info but not on /tracks"):
        read_contract_bag(tmp_path / "a")
    assert len(read_contract_bag(tmp_path / "a", strict=False)) == 2
    _write_frames(tmp_path / "b", [("/camera_info", 1), ("/tracks", 1), ("/tracks", 1)])
    with pytest.raises(SeuratError, match="/tracks: stamp 1 appears more than once"):
        read_contract_bag(tmp_path / "b", strict=False)
    f = ma.ROSBAGS
    with BagWriter(tmp_path / "c") as w:  # header stamps out of order w.r.t. the recording order
        for log, stamp in ((1, 5), (2, 4)):
            w.write("/tracks", ma.make_tracks_cloud(f, f.header(stamp, "c"), [0], np.ones((1, 2)), [1]), log)
            w.write("/camera_info", ma.make_camera_info(f, f.header(stamp, "c"), K, W, H), log)
    with pytest.raises(SeuratError, match="stamp 4 of message 1 comes before 5 \\(out of order\\)"):
        read_contract_bag(tmp_path / "c")
    _write_frames(tmp_path / "d", [("/camera_info", 1)])
    with pytest.raises(SeuratError, match="missing topic /tracks"):
        read_contract_bag(tmp_path / "d")


def _seurat(*args: str) -> subprocess.CompletedProcess:
    pytest.importorskip("seurat_ros.model.synth", reason="seurat_ros.model.synth (the synthetic world) is not in this build")
    return subprocess.run([sys.executable, "-m", "seurat_ros.cli", "synth", *args], capture_output=True, text=True,
                          timeout=120)


def test_seurat_synth_tracks_only(tmp_path):
    out = tmp_path / "syn"
    res = _seurat(str(out), "--frames", "6", "--size", "48", "--queries", "12", "--tracks-only", "--quiet")
    assert res.returncode == 0, res.stderr
    assert f"wrote {out}" in res.stdout
    msgs = check_contract_layout(out, ("/camera_info", "/tracks", "/support_tracks", "/gt/points"))
    assert len(msgs["/tracks"]) == 6
    gt = read_gt(out)
    assert gt.ids.size == 12 and gt.xyz.shape == (6, 12, 3)


def test_seurat_synth_rendered(tmp_path):
    pytest.importorskip("seurat_ros.model.synth_render", reason="seurat_ros.model.synth_render (the renderer) is not in this build yet")
    out = tmp_path / "syn.mcap"
    res = _seurat(str(out), "--frames", "5", "--size", "32", "--queries", "8", "--seed", "7", "--family", "orbit",
                  "--oracle-tracker", "--mono-strength", "0.5")
    assert res.returncode == 0, res.stderr
    assert out.is_file() and "orbit" in res.stdout
    msgs = check_contract_layout(out)
    for m in msgs["/depth"].values():
        d = ma.depth_image_to_metres(m)
        assert d.shape == (32, 32) and np.nanmin(d) > 0
    fs = read_contract_bag(out)
    assert len(fs) == 5 and fs.frames[0].image.shape == (32, 32, 3)


def test_seurat_synth_depth_camera(tmp_path):
    pytest.importorskip("seurat_ros.model.synth_render", reason="seurat_ros.model.synth_render (the renderer) is not in this build yet")
    out = tmp_path / "cam.mcap"
    res = _seurat(str(out), "--frames", "4", "--size", "48", "--queries", "8", "--seed", "3", "--no-images",
                  "--depth-kind", "camera", "--depth-encoding", "16UC1", "--quiet")
    assert res.returncode == 0, res.stderr
    assert "depth camera 16UC1" in res.stdout
    msgs = check_contract_layout(out, ("/camera_info", "/tracks", "/support_tracks", "/depth", "/gt/points"),
                                 depth_encoding="16UC1")
    d = np.stack([ma.depth_image_to_metres(m) for m in msgs["/depth"].values()])
    assert d.shape == (4, 48, 48) and np.isfinite(d).mean() > 0.3 and np.nanmin(d) > 0


@pytest.mark.parametrize("args,reason", [
    (["--frames", "1"], "--frames must be >= 2"),
    (["--size", "4"], "--size must be >= 16"),
    (["--family", "bogus"], "unknown --family 'bogus'"),
    (["--mono-strength", "-1"], "--mono-strength must be finite"),
    (["--queries", "0"], "--queries must be >= 1"),
    (["--split", "test", "--index", "-3"], "--index must be"),
])
def test_seurat_synth_bad_args(tmp_path, args, reason):
    out = tmp_path / "x"
    res = _seurat(str(out), "--tracks-only", *args)
    assert res.returncode != 0
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("seurat synth: error:") and reason in lines[0], res.stderr
    assert not out.exists()


def test_seurat_synth_unwritable_out(tmp_path):
    afile = tmp_path / "afile"
    afile.write_text("x")
    res = _seurat(str(afile / "bag"), "--frames", "3", "--size", "32", "--queries", "4", "--tracks-only", "--quiet")
    assert res.returncode == 1
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "cannot write" in lines[0], res.stderr
    assert [p.name for p in tmp_path.iterdir()] == ["afile"]
    res = _seurat(str(tmp_path), "--frames", "3", "--size", "32", "--queries", "4", "--tracks-only", "--quiet")
    assert res.returncode == 1 and "not a bag directory" in res.stderr and afile.exists()
