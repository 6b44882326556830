"""`seurat replay IN OUT` (CONTRACT §3): outputs per input frame with the input stamps, readable by
mcap_ros2; equal to the StreamingLifter run directly; bad input -> one line, non-zero, no OUT."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import ros_helpers as rh
from seurat_ros import cli

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("replay")
    scene = rh.small_scene(render=True)
    ckpt = rh.tiny_checkpoint(d / "tiny.pt")
    bag = rh.write_scene_input_bag(scene, d / "in_bag")
    return {"dir": d, "scene": scene, "ckpt": ckpt, "bag": bag}


def _replay(capsys, *args: str) -> tuple[int, str, str]:
    rc = cli.main(["replay", *args, "--no-progress"])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def test_replay_writes_one_output_per_frame_with_input_stamps(data, capsys):
    out = data["dir"] / "out.mcap"
    rc, stdout, err = _replay(capsys, str(data["bag"]), str(out), "--checkpoint", str(data["ckpt"]))
    assert rc == 0, err
    assert "16 frames in, 16 frames out" in stdout
    got = rh.read_output_bag(out)
    scene = data["scene"]
    stamps = [int(s) for s in scene.frame_stamps()]
    assert sorted(got["/depth_ratios"]) == stamps
    assert sorted(got["/points"]) == stamps  # every frame carries depth
    for t, s in enumerate(stamps):
        fid, arr = got["/depth_ratios"][s]
        assert fid == "camera_optical"
        assert arr.dtype.names[:5] == ("track_id", "u", "v", "ratio", "visible")
        assert np.all(np.isfinite(arr["ratio"])) and np.all(arr["ratio"] > 0)
        if t == 0:  # every track is a query from the first frame it appears in: ratio 1 there
            np.testing.assert_allclose(arr["ratio"], 1.0, atol=1e-6)
        _, pts = got["/points"][s]
        # a track is in /points once it has a depth estimate; no coordinate is ever non-finite
        assert np.isin(pts["track_id"], arr["track_id"]).all()
        assert all(np.isfinite(pts[c]).all() for c in ("x", "y", "z")) and (pts["z"] > 0).all()
        assert np.isin(arr["track_id"][arr["visible"] == 1], pts["track_id"]).mean() > 0.5


def test_replay_depth_camera_16uc1_with_holes(data, capsys):
    """A depth camera's 16UC1 millimetres with holes (0) through replay's depth-camera preset:
    /points only for tracks with an estimate, all finite, close to the truth; --metric offline too."""
    from seurat_ros.scene_bag import write_scene_bag

    scene = data["scene"]
    if scene.depth is None:
        pytest.skip("the renderer is not in this build")
    bag = data["dir"] / "cam.mcap"
    write_scene_bag(scene, bag, progress=False, depth_kind="camera", depth_encoding="16UC1")
    for metric in ("causal", "offline"):
        out = data["dir"] / f"cam_out_{metric}.mcap"
        rc, _, err = _replay(capsys, str(bag), str(out), "--depth-source", "camera", "--metric", metric)  # shipped weights
        assert rc == 0, err
        got = rh.read_output_bag(out)
        assert sorted(got["/points"]) == [int(s) for s in scene.frame_stamps()]
        col = {int(i): j for j, i in enumerate(scene.query.ids.tolist())}
        errs = []
        for t, s in enumerate(scene.frame_stamps()):
            _, pts = got["/points"][int(s)]
            assert all(np.isfinite(pts[c]).all() for c in ("x", "y", "z"))
            c = np.array([col[int(i)] for i in pts["track_id"]], np.int64)
            if c.size:
                errs.append(np.abs(pts["z"] / scene.query_depth[t, c] - 1.0)[pts["visible"] == 1])
        assert np.median(np.concatenate(errs)) < 0.05, metric   # metric depth from the camera
    with pytest.raises(SystemExit):  # argparse: an unknown kind of depth source
        _replay(capsys, str(bag), str(data["dir"] / "x.mcap"), "--depth-source", "lidar")
    assert not (data["dir"] / "x.mcap").exists()


def test_replay_equals_the_streaming_lifter_run_directly(data, capsys):
    from seurat_ros.model.lifting.predictor import WindowPredictor, resolve_precision
    from seurat_ros.model.lifting.streaming import FrameInput, StreamingLifter

    import seurat_ros.msg_adapters as ma

    out = data["dir"] / "out_dir"
    rc, _, err = _replay(capsys, str(data["bag"]), str(out), "--checkpoint", str(data["ckpt"]))
    assert rc == 0, err
    got = rh.read_output_bag(out)["/depth_ratios"]
    scene = data["scene"]
    # replay's defaults are the node's (seurat_ros.config): precision "auto", 1 refinement iteration,
    # a 16 x 16 supporting grid, the background reference on
    from seurat_ros.config import DEFAULTS

    assert (DEFAULTS.precision, DEFAULTS.iterations, DEFAULTS.support_grid, DEFAULTS.background_reference) == \
        ("auto", 1, 16, True)
    predictor = WindowPredictor.from_checkpoint(str(data["ckpt"]), precision=resolve_precision("auto"),
                                                iters=DEFAULTS.iterations, background_reference=True)
    lifter = StreamingLifter(predictor, 8, 4, DEFAULTS.support_grid, "causal")
    direct = []
    for t in range(scene.num_frames):
        msgs = dict(rh.scene_frame_messages(ma.ROSBAGS, scene, t))
        q, s = ma.read_tracks(msgs["tracks"]), ma.read_tracks(msgs["support_tracks"])
        direct += lifter.push(FrameInput(int(scene.frame_stamps()[t]), scene.K, scene.height, scene.width,
                                         q.ids, q.uv, q.vis, s.ids, s.uv, s.vis,
                                         ma.depth_image_to_metres(msgs["depth"]) if "depth" in msgs else None))
    direct += lifter.flush()
    assert [o.stamp_ns for o in direct] == sorted(got)
    for o in direct:
        arr = got[o.stamp_ns][1]
        assert np.array_equal(arr["track_id"], o.ids)
        np.testing.assert_allclose(arr["ratio"], o.ratio, rtol=0, atol=1e-6)


def test_replay_precision_option(data, capsys):
    """--precision fp32 and bf16_weights both run; they differ by bfloat16 rounding only;
    --symmetric averages with the time-reversed windows."""
    ratios = {}
    for prec in ("fp32", "bf16_weights"):
        out = data["dir"] / f"out_{prec}.mcap"
        rc, _, err = _replay(capsys, str(data["bag"]), str(out), "--checkpoint", str(data["ckpt"]),
                             "--precision", prec)
        assert rc == 0, err
        got = rh.read_output_bag(out)["/depth_ratios"]
        ratios[prec] = np.concatenate([got[s][1]["ratio"] for s in sorted(got)])
    assert np.abs(ratios["fp32"] - 1).max() > 1e-3          # the tiny net changes depth
    diff = np.abs(np.log(ratios["fp32"]) - np.log(ratios["bf16_weights"]))
    assert 0 < diff.max() < 0.1
    out = data["dir"] / "out_sym.mcap"
    rc, _, err = _replay(capsys, str(data["bag"]), str(out), "--checkpoint", str(data["ckpt"]),
                         "--precision", "fp32", "--symmetric")
    assert rc == 0, err
    got = rh.read_output_bag(out)["/depth_ratios"]
    sym = np.concatenate([got[s][1]["ratio"] for s in sorted(got)])
    assert sym.shape == ratios["fp32"].shape and np.isfinite(sym).all()
    assert np.abs(np.log(sym) - np.log(ratios["fp32"])).max() > 1e-4   # the reversed runs count
    with pytest.raises(SystemExit) as exc:  # argparse: usage + one line
        _replay(capsys, str(data["bag"]), str(data["dir"] / "x.mcap"), "--precision", "fp16")
    assert exc.value.code == 2 and "--precision" in capsys.readouterr().err


def test_replay_image_only_bag_uses_lk_support(data, capsys):
    bag = rh.write_scene_input_bag(data["scene"], data["dir"] / "in_img.mcap", support=False, image=True)
    out = data["dir"] / "out_img.mcap"
    rc, stdout, err = _replay(capsys, str(bag), str(out), "--checkpoint", str(data["ckpt"]))
    assert rc == 0, err
    assert "support from image" in stdout
    assert len(rh.read_output_bag(out)["/depth_ratios"]) == data["scene"].num_frames


def test_replay_renamed_input_topic(data, capsys, tmp_path):
    out = tmp_path / "o.mcap"
    rc, _, err = _replay(capsys, str(data["bag"]), str(out), "--checkpoint", str(data["ckpt"]),
                         "--tracks-topic", "/cam/tracks")
    assert rc == 1 and not out.exists()
    assert err.strip().splitlines() == [err.strip()] and "missing topic /cam/tracks" in err


def test_replay_truncated_bag(data, capsys, tmp_path):
    src = next(Path(data["bag"]).glob("*.mcap"))
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(src.read_bytes()[: src.stat().st_size // 2])
    out = tmp_path / "o.mcap"
    rc, _, err = _replay(capsys, str(cut), str(out), "--checkpoint", str(data["ckpt"]))
    assert rc == 1, err
    assert len(err.strip().splitlines()) == 1 and err.startswith("seurat replay: error:")
    assert not out.exists() and [p.name for p in tmp_path.iterdir()] == ["cut.mcap"]


def test_replay_unwritable_output(data, capsys, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    out = blocker / "o.mcap"
    rc, _, err = _replay(capsys, str(data["bag"]), str(out), "--checkpoint", str(data["ckpt"]))
    assert rc == 1 and len(err.strip().splitlines()) == 1, err
    assert "cannot write" in err and not out.exists()


def test_replay_subprocess_missing_checkpoint_is_one_line(data, tmp_path):
    out = tmp_path / "o.mcap"
    res = subprocess.run([sys.executable, "-m", "seurat_ros.cli", "replay", str(data["bag"]), str(out),
                          "--checkpoint", str(tmp_path / "nope.pt")], capture_output=True, text=True, timeout=120)
    assert res.returncode == 1
    assert res.stderr.strip().splitlines() == [f"seurat replay: error: checkpoint {tmp_path / 'nope.pt'}: no such file"]
    assert not out.exists()


# ------------------------------------------------------------------- hostile input (issue 15)
TYPES = {"camera_info": "sensor_msgs/msg/CameraInfo", "tracks": "sensor_msgs/msg/PointCloud2",
         "support_tracks": "sensor_msgs/msg/PointCloud2", "image": "sensor_msgs/msg/Image",
         "depth": "sensor_msgs/msg/Image"}


def _write_bag(path: Path, frames, types=TYPES) -> Path:
    """A bag of [(topic, msg, log_time)] in the given order."""
    from seurat_ros.bagio import BagWriter

    with BagWriter(path) as w:
        for topic in types:
            w.add_topic("/" + topic, types[topic])
        for topic, msg, t in frames:
            w.write("/" + topic, msg, t)
    return path


def _scene_msgs(scene, t, **kw):
    import seurat_ros.msg_adapters as ma

    return rh.scene_frame_messages(ma.ROSBAGS, scene, t, **kw)


def _one_line_error(rc, err, *needles):
    assert rc == 1, err
    assert len(err.strip().splitlines()) == 1 and err.startswith("seurat replay: error:"), err
    for n in needles:
        assert n in err, err


def test_replay_never_writes_into_or_over_its_input(data, capsys, tmp_path):
    import shutil

    rec = tmp_path / "rec"
    shutil.copytree(data["bag"], rec)
    inner = next(rec.glob("*.mcap"))
    before = {p.name: p.read_bytes() for p in rec.iterdir()}
    ck = ("--checkpoint", str(data["ckpt"]))
    for src, out, why in ((inner, rec, "inside OUT"), (rec, rec / "out.mcap", "inside IN"),
                          (rec, inner, "inside IN"), (rec, tmp_path / "x" / ".." / "rec", "same path")):
        rc, _, err = _replay(capsys, str(src), str(out), *ck)
        _one_line_error(rc, err, why)
        assert {p.name: p.read_bytes() for p in rec.iterdir()} == before
    link = tmp_path / "link"
    link.symlink_to(rec)
    rc, _, err = _replay(capsys, str(link), str(rec), *ck)       # the same directory through a link
    _one_line_error(rc, err, "same path")
    assert {p.name: p.read_bytes() for p in rec.iterdir()} == before


def test_replay_fails_on_unusable_input(data, capsys, tmp_path):
    import seurat_ros.msg_adapters as ma

    scene = data["scene"]
    ck = ("--checkpoint", str(data["ckpt"]))
    def flat():   # fresh messages each time (the cases change them)
        return [(tp, m, int(scene.frame_stamps()[t])) for t in range(scene.num_frames) for tp, m in _scene_msgs(scene, t)]

    cases = {}
    cases["empty"] = (_write_bag(tmp_path / "empty.mcap", []), "no messages on /tracks")
    cases["tracks_images"] = (_write_bag(tmp_path / "ti.mcap", [], types={**TYPES, "tracks": TYPES["image"]}),
                              "topic /tracks has type sensor_msgs/msg/Image")
    mono = []
    for tp, m, t in flat():
        if tp == "depth":
            m = ma.make_image(ma.ROSBAGS, m.header, np.zeros((m.height, m.width), np.uint8), "mono8")
            m.encoding = "mono16"
        mono.append((tp, m, t))
    cases["depth_mono16"] = (_write_bag(tmp_path / "mono.mcap", mono), "none of the 16 /depth messages")
    big = []
    for tp, m, t in flat():
        if tp in ("tracks", "support_tracks"):
            m.is_bigendian = True
        big.append((tp, m, t))
    cases["big_endian"] = (_write_bag(tmp_path / "big.mcap", big), "no usable frame")
    off = flat()
    for tp, m, t in off:
        if tp == "depth":   # a header of its own (a frame's messages share one)
            m.header = ma.ROSBAGS.header(t + 2_000_000, m.header.frame_id)
    cases["depth_2ms_off"] = (_write_bag(tmp_path / "off.mcap", off), "--sync-slop")
    for name, (bag, why) in cases.items():
        out = tmp_path / f"out_{name}.mcap"
        rc, _, err = _replay(capsys, str(bag), str(out), *ck)
        _one_line_error(rc, err, why)
        assert not out.exists() and not list(tmp_path.glob(f".out_{name}*")), name
    # the 2 ms offset is fine within --sync-slop
    out = tmp_path / "out_slop.mcap"
    rc, stdout, err = _replay(capsys, str(cases["depth_2ms_off"][0]), str(out), *ck, "--sync-slop", "0.003")
    assert rc == 0, err
    assert len(rh.read_output_bag(out)["/points"]) == scene.num_frames


def test_replay_hostile_bag_gets_every_frame(data, capsys, tmp_path):
    """depth logged two frames after its tracks, a 0x0 image, negative stamps, played twice (a loop):
    every frame of both passes comes out, with /points."""
    import seurat_ros.msg_adapters as ma
    from mcap_ros2.reader import read_ros2_messages

    scene = data["scene"]
    F = ma.ROSBAGS
    T = scene.num_frames
    shift = -int(scene.frame_stamps()[0]) - 10**9        # stamps from -1 s
    items, log = [], 0
    for _ in range(2):
        late = []
        for t in range(T + 2):
            if t < T:
                stamp = int(scene.frame_stamps()[t]) + shift
                for tp, m in _scene_msgs(scene, t, image=True):
                    m.header.stamp = F.time(*divmod(stamp, 10**9))
                    if tp == "image" and t == 5:
                        m = ma.make_image(F, m.header, np.zeros((0, 0, 3), np.uint8), "rgb8")
                    if tp == "depth":
                        late.append(m)
                        continue
                    log += 1000
                    items.append((tp, m, log))
            if t >= 2:
                log += 1000
                items.append(("depth", late[t - 2], log))
    bag = _write_bag(tmp_path / "hostile.mcap", items)
    out = tmp_path / "out.mcap"
    rc, stdout, err = _replay(capsys, str(bag), str(out), "--checkpoint", str(data["ckpt"]))
    assert rc == 0, err
    assert "Traceback" not in err
    assert f"{2 * T} frames in, {2 * T} frames out ({2 * T} with points)" in stdout, stdout
    counts: dict[str, dict[int, int]] = {}
    for m in read_ros2_messages(str(out)):
        s = m.ros_msg.header.stamp.sec * 10**9 + m.ros_msg.header.stamp.nanosec
        counts.setdefault(m.channel.topic, {}).setdefault(s, 0)
        counts[m.channel.topic][s] += 1
    want = {int(s) + shift: 2 for s in scene.frame_stamps()}
    assert counts["/depth_ratios"] == want and counts["/points"] == want
    assert min(want) < 0


def test_replay_detects_corrupt_payloads(data, capsys, tmp_path):
    """MCAP chunk CRCs are written, and checked on reading: a flipped byte in a depth image is an error."""
    src = next(Path(data["bag"]).glob("*.mcap"))
    raw = bytearray(src.read_bytes())
    at = len(raw) // 3
    raw[at] ^= 0x01
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(raw))
    out = tmp_path / "o.mcap"
    rc, _, err = _replay(capsys, str(bad), str(out), "--checkpoint", str(data["ckpt"]))
    _one_line_error(rc, err, "corrupt")
    assert not out.exists()


@pytest.mark.slow
def test_replay_sigterm_leaves_nothing_behind(data, tmp_path):
    import signal
    import time

    scene = data["scene"]
    items = []
    for k in range(6):   # a longer bag (6 passes with advancing stamps)
        for t in range(scene.num_frames):
            stamp = int(scene.frame_stamps()[t]) + k * 10**9
            for tp, m in _scene_msgs(scene, t):
                m.header.stamp = type(m.header.stamp)(sec=stamp // 10**9, nanosec=stamp % 10**9)
                items.append((tp, m, stamp))
    bag = _write_bag(tmp_path / "long.mcap", items)
    outdir = tmp_path / "outs"
    outdir.mkdir()
    proc = subprocess.Popen([sys.executable, "-m", "seurat_ros.cli", "replay", str(bag), str(outdir / "o.mcap"),
                             "--checkpoint", str(data["ckpt"]), "--no-progress"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert rh.wait_for(lambda: any(outdir.iterdir()) or proc.poll() is not None, 60)
    time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert err.strip().splitlines() == ["seurat replay: terminated"], err
    assert list(outdir.iterdir()) == []


def test_replay_late_optional_topics_give_the_same_output_as_on_time(data, capsys, tmp_path):
    """support_tracks one frame and depth two frames after their tracks in the bag: the same outputs
    as the bag with every message on time (nothing falls back to other support, no frame lacks depth)."""
    scene = data["scene"]
    T = scene.num_frames
    items, log, queue = [], 0, []
    for t in range(T + 2):
        if t < T:
            for tp, m in _scene_msgs(scene, t):
                if tp in ("support_tracks", "depth"):
                    queue.append((t + (1 if tp == "support_tracks" else 2), tp, m))
                    continue
                log += 1000
                items.append((tp, m, log))
        for due, tp, m in [q for q in queue if q[0] == t]:
            log += 1000
            items.append((tp, m, log))
    bag = _write_bag(tmp_path / "late.mcap", items)
    ck = ("--checkpoint", str(data["ckpt"]))
    outs = {}
    for name, src in (("late", bag), ("on_time", data["bag"])):
        outs[name] = tmp_path / f"{name}_out.mcap"
        rc, stdout, err = _replay(capsys, str(src), str(outs[name]), *ck)
        assert rc == 0, err
        assert f"{T} frames out ({T} with points)" in stdout and "support from support_tracks" in stdout, stdout
    a, b = rh.read_output_bag(outs["late"]), rh.read_output_bag(outs["on_time"])
    for topic in ("/depth_ratios", "/points"):
        assert sorted(a[topic]) == sorted(b[topic])
        for s in a[topic]:
            x, y = a[topic][s][1], b[topic][s][1]
            for f in x.dtype.names:
                np.testing.assert_array_equal(x[f], y[f])


def test_replay_short_loop_keeps_every_pass(data, capsys, tmp_path):
    """a 3-frame loop played four times (shorter than RESTART_AFTER frames): every pass comes out."""
    from mcap_ros2.reader import read_ros2_messages

    scene = data["scene"]
    items, log = [], 0
    for _ in range(4):
        for t in range(3):
            for tp, m in _scene_msgs(scene, t):
                log += 1000
                items.append((tp, m, log))
    bag = _write_bag(tmp_path / "loop.mcap", items)
    out = tmp_path / "o.mcap"
    rc, stdout, err = _replay(capsys, str(bag), str(out), "--checkpoint", str(data["ckpt"]))
    assert rc == 0, err
    assert "12 frames in, 12 frames out" in stdout, stdout
    stamps = [m.ros_msg.header.stamp.sec * 10**9 + m.ros_msg.header.stamp.nanosec
              for m in read_ros2_messages(str(out)) if m.channel.topic == "/depth_ratios"]
    assert sorted(stamps) == sorted([int(s) for s in scene.frame_stamps()[:3]] * 4)   # log time order
