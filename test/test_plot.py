"""Plotting module (PNG / MP4 writers) and, once the bag tools exist, `seurat plot`."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from seurat_ros.errors import SeuratError
from seurat_ros.plotting import (
    RatioVideoWriter, colorbar_strip, lookup_positions, plot_bar_chart, plot_depth_over_time, plot_tracks_3d,
    ratio_colors,
)


def _png_ok(path) -> np.ndarray:
    img = cv2.imread(str(path))
    assert img is not None and img.shape[0] >= 64 and img.shape[1] >= 64
    assert img.std() > 5          # something was drawn
    return img


def test_ratio_colors_diverge_around_one():
    r = np.array([0.25, 0.5, 0.8, 1.0, 1.25, 2.0, 4.0, np.nan, -1.0])
    bgr = ratio_colors(r, max_ratio=2.0).astype(int)
    blue, red = bgr[:, 0], bgr[:, 2]
    # approaching (<1) is blue-dominant, receding (>1) red-dominant, 1 is neutral
    assert (blue[:3] > red[:3]).all() and (red[4:7] > blue[4:7]).all()
    assert abs(blue[3] - red[3]) < 40
    # blue minus red falls as the ratio grows, saturating at 1/max_ratio and max_ratio
    diff = blue[:7] - red[:7]
    assert (np.diff(diff[1:6]) < 0).all()
    assert np.array_equal(bgr[0], bgr[1]) and np.array_equal(bgr[5], bgr[6])
    assert (bgr[7] == 128).all() and (bgr[8] == 128).all()


def test_colorbar_strip_runs_red_to_blue():
    strip = colorbar_strip(200).astype(int)
    col = strip[40:160, 15]
    assert col[0, 2] > col[0, 0] and col[-1, 0] > col[-1, 2]


def test_lookup_positions():
    known = np.array([7, 3, 9], np.uint32)
    uv = np.array([[7, 7], [3, 3], [9, 9]], np.float32)
    pos = lookup_positions(np.array([3, 4, 9], np.uint32), known, uv)
    assert pos[0].tolist() == [3, 3] and np.isnan(pos[1]).all() and pos[2].tolist() == [9, 9]
    assert np.isnan(lookup_positions(np.array([1], np.uint32), known[:0], uv[:0])).all()


@pytest.mark.slow
def test_pngs_are_written(tmp_path):
    t = np.arange(20)
    curves = {i: {"ours": (t, 1 + 0.02 * i * t), "truth": (t, 1 + 0.021 * i * t),
                  "per-frame lift": (t, np.where(t % 5 == 0, np.nan, 1 + 0.02 * i * t))} for i in range(4)}
    p = plot_depth_over_time(tmp_path / "sub" / "depth.png", curves)
    _png_ok(p)
    tracks = {i: (t, np.stack([np.sin(t / 4 + i), 0.01 * t, 2 + i + 0.05 * t], 1)) for i in range(5)}
    tracks[99] = (t, np.full((20, 3), np.nan))       # nothing finite: skipped, not a crash
    for mode in ("track", "time"):
        _png_ok(plot_tracks_3d(tmp_path / f"3d_{mode}.png", tracks, color_by=mode))
    _png_ok(plot_bar_chart(tmp_path / "bars.png", {"a": {"APD": 0.5, "AbsRel": 0.1}, "b": {"APD": 0.3}},
                           ["APD", "AbsRel"], higher_is_better={"APD": True, "AbsRel": False}))
    assert sorted(x.name for x in tmp_path.rglob("*") if x.is_file()) == \
        ["3d_time.png", "3d_track.png", "bars.png", "depth.png"]      # no temporaries left


def test_plot_inputs_checked(tmp_path):
    with pytest.raises(SeuratError):
        plot_depth_over_time(tmp_path / "x.png", {})
    with pytest.raises(SeuratError):
        plot_tracks_3d(tmp_path / "x.png", {1: (np.arange(3), np.full((3, 3), np.nan))})
    with pytest.raises(SeuratError):
        plot_tracks_3d(tmp_path / "x.png", {1: (np.arange(3), np.ones((3, 3)))}, color_by="speed")
    assert not list(tmp_path.iterdir())


def test_ratio_video(tmp_path):
    path = tmp_path / "v.mp4"
    ids = np.arange(30, dtype=np.uint32)
    with RatioVideoWriter(path, 10.0, (160, 120)) as w:
        for k in range(12):
            uv = np.stack([np.linspace(5, 150, 30) + k, np.full(30, 60.0)], 1)
            img = np.full((120, 160, 3), 90, np.uint8)
            w.add(img, ids[k % 3:], uv[k % 3:], np.exp(np.linspace(-1, 1, 30))[k % 3:], np.ones(30 - k % 3, bool))
    cap = cv2.VideoCapture(str(path))
    n = 0
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        n += 1
        assert frame.shape[0] == 120 and frame.shape[1] > 160      # frame + legend strip
    assert n == 12
    # leftmost dots approach (blue), rightmost recede (red)
    first = cv2.VideoCapture(str(path)).read()[1].astype(int)
    assert first[60, 6, 0] > first[60, 6, 2] and first[60, 149, 2] > first[60, 149, 0]


def test_ratio_video_not_left_behind_on_error(tmp_path):
    path = tmp_path / "v.mp4"
    with pytest.raises(RuntimeError):
        with RatioVideoWriter(path, 10.0, (64, 48)) as w:
            w.add(np.zeros((48, 64, 3), np.uint8), np.zeros(0, np.uint32), np.zeros((0, 2)), np.zeros(0), np.zeros(0, bool))
            raise RuntimeError("boom")
    assert not list(tmp_path.iterdir())


# ---- `seurat plot` over real replays (tiny random checkpoint: the plumbing, not the accuracy) ----

@pytest.fixture(scope="module")
def replays(tmp_path_factory):
    """(1) a video-like bag: tracked with `seurat track` from images + metric /depth, replayed;
    (2) a synthetic bag with ground truth (tracks only), replayed."""
    import sys
    from pathlib import Path

    import torch

    import seurat_ros.msg_adapters as ma
    from seurat_ros.bagio import BagWriter
    from seurat_ros.cli import main

    torch.set_num_threads(1)
    sys.path.insert(0, str(Path(__file__).parent))
    import ros_helpers as rh

    d = tmp_path_factory.mktemp("plot")
    ckpt = rh.tiny_checkpoint(d / "tiny.pt")
    rng = np.random.default_rng(1)
    tex = cv2.normalize(cv2.GaussianBlur((rng.random((200, 260)) * 255).astype(np.uint8), (0, 0), 1.5),
                        None, 0, 255, cv2.NORM_MINMAX)
    f = ma.ROSBAGS
    K = np.array([[80.0, 0, 63.5], [0, 80.0, 47.5], [0, 0, 1]])
    raw = d / "raw.mcap"
    with BagWriter(raw) as bag:
        for i in range(12):
            s = 10**9 + i * 50_000_000
            hdr = f.header(s, "cam")
            g = np.ascontiguousarray(tex[20 + i:116 + i, 30 + 2 * i:158 + 2 * i])
            bag.write("/camera_info", ma.make_camera_info(f, hdr, K, 128, 96), s)
            bag.write("/image", ma.make_image(f, hdr, np.repeat(g[:, :, None], 3, 2), "rgb8"), s)
            bag.write("/depth", ma.make_image(f, hdr, np.full((96, 128), 3.0 + 0.1 * i, np.float32), "32FC1"), s)
    tracked, rep = d / "tracked.mcap", d / "rep.mcap"
    assert main(["track", str(raw), str(tracked), "--queries", "24", "--quiet"]) == 0
    assert main(["replay", str(tracked), str(rep), "--checkpoint", str(ckpt), "--no-progress"]) == 0
    syn, syn_rep = d / "syn.mcap", d / "syn_rep.mcap"
    assert main(["synth", str(syn), "--frames", "12", "--size", "96", "--queries", "24", "--tracks-only",
                 "--quiet"]) == 0
    assert main(["replay", str(syn), str(syn_rep), "--checkpoint", str(ckpt), "--no-progress"]) == 0
    return dict(dir=d, tracked=tracked, rep=rep, syn=syn, syn_rep=syn_rep)


@pytest.mark.slow
def test_plot_video_bag_with_depth(replays, capsys):
    from seurat_ros.cli import main
    from seurat_ros.commands.plot import make_plots
    from seurat_ros.scene_bag import read_predictions

    out = replays["dir"] / "pics"
    assert main(["plot", str(replays["rep"]), "--input", str(replays["tracked"]), "--out", str(out)]) == 0
    printed = capsys.readouterr().out.split()
    names = sorted(p.split("/")[-1] for p in printed)
    assert names == ["depth_over_time.png", "summary.json", "tracks.mp4", "tracks_3d.png", "tracks_last.png"]
    import json
    summ = json.loads((out / "summary.json").read_text())
    assert summ["frames"] == 12 and summ["tracks"] >= 20 and summ["all_ratios_finite"]
    for p in printed:
        if p.endswith(".png"):
            _png_ok(p)
    cap = cv2.VideoCapture(str(out / "tracks.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == len(read_predictions(replays["rep"]).stamps)
    # the per-frame lift of a constant depth map is that depth at every track: check the sampling
    preds = read_predictions(replays["rep"])
    from seurat_ros.commands.plot import stream_input
    st = stream_input(str(replays["tracked"]), preds, replays["dir"] / "tmp", False, 2.0, progress=False)
    present = np.isfinite(preds.ratio)
    assert np.allclose(st.lift_z[present], (3.0 + 0.1 * np.arange(len(preds.stamps)))[:, None].repeat(
        preds.ratio.shape[1], 1)[present], atol=1e-5)
    assert st.K is not None and st.K[0, 0] == 80.0
    # chosen ids, and an id that is not there
    ids = preds.ids[:2].tolist()
    paths = make_plots(replays["rep"], replays["dir"] / "pics2", replays["tracked"], track_ids=ids, video=False,
                       progress=False)
    assert [p.name for p in paths] == ["depth_over_time.png", "tracks_3d.png", "summary.json"]
    with pytest.raises(SeuratError, match="not in"):
        make_plots(replays["rep"], replays["dir"] / "pics3", replays["tracked"], track_ids=[123456789],
                   video=False, progress=False)


def test_plot_synthetic_with_truth_and_no_points(replays, capsys):
    from seurat_ros.cli import main

    out = replays["dir"] / "syn_pics"
    assert main(["plot", str(replays["syn_rep"]), "--input", str(replays["syn"]), "--out", str(out),
                 "--color-by", "time"]) == 0
    printed = capsys.readouterr().out.split()
    assert sorted(p.split("/")[-1] for p in printed) == ["depth_over_time.png", "summary.json", "tracks_3d.png"]
    for p in printed:
        if p.endswith(".png"):
            _png_ok(p)


def test_choose_tracks_prefers_long_varying_tracks():
    from seurat_ros.commands.plot import choose_tracks

    T = 20
    ratio = np.ones((T, 5), np.float32)
    ratio[:, 1] = np.linspace(1, 2, T)        # varies most
    ratio[:, 3] = np.linspace(1, 0.7, T)      # second
    ratio[:18, 4] = np.nan                    # varies wildly but only 2 frames
    ratio[18:, 4] = [1.0, 5.0]
    assert choose_tracks(ratio, 2).tolist() == [1, 3]
    assert len(choose_tracks(ratio, 10)) == 5


def test_plot_bad_inputs(replays, tmp_path, capsys):
    from seurat_ros.cli import main

    cases = [
        [str(tmp_path / "nope.mcap"), "--out", str(tmp_path / "o")],
        [str(replays["tracked"]), "--out", str(tmp_path / "o")],                 # not a replay: no /depth_ratios
        [str(replays["rep"]), "--out", str(tmp_path / "o"), "--tracks", "a,b"],
        [str(replays["rep"]), "--out", str(tmp_path / "o"), "--max-ratio", "0.5"],
    ]
    for args in cases:
        rc = main(["plot", *args])
        err = capsys.readouterr().err.strip()
        assert rc == 1 and err.startswith("seurat plot: error:") and "\n" not in err, (args, err)
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())
