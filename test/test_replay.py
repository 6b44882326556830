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
    from model.windows import FrameInput, StreamingLifter, WindowPredictor, resolve_precision

    import msg_adapters as ma

    out = data["dir"] / "out_dir"
    rc, _, err = _replay(capsys, str(data["bag"]), str(out), "--checkpoint", str(data["ckpt"]))
    assert rc == 0, err
    got = rh.read_output_bag(out)["/depth_ratios"]
    scene = data["scene"]
    # replay's defaults are the node's: precision "auto", DEFAULT_ITERATIONS refinement iterations,
    # a DEFAULT_SUPPORT_GRID supporting grid
    from seurat_ros.node import DEFAULT_ITERATIONS, DEFAULT_SUPPORT_GRID

    predictor = WindowPredictor.from_checkpoint(str(data["ckpt"]), precision=resolve_precision("auto"),
                                                iters=DEFAULT_ITERATIONS)
    lifter = StreamingLifter(predictor, 8, 4, DEFAULT_SUPPORT_GRID, "causal")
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
