"""`seurat eval`: bag reading, frame / track alignment, scoring, bad input; `seurat bench` end to end."""
import json
import subprocess
import sys

import numpy as np
import pytest

from seurat_ros.msg_adapters import ROSBAGS, make_camera_info, make_points_cloud, make_ratio_cloud
from seurat_ros.bagio import BagWriter
from seurat_ros.cli import main
from seurat_ros.commands import eval as E
from seurat_ros.errors import SeuratError

F, W, H = 100.0, 64, 48
K = np.array([[F, 0, 31.5], [0, F, 23.5], [0, 0, 1]])
T0 = 1_700_000_000_000_000_000
DT = 33_333_333
PC2 = "sensor_msgs/msg/PointCloud2"


def truth(T: int = 10, N: int = 5, seed: int = 0):
    """(xyz (T, N, 3), vis (T, N), first (N,)): points moving in depth, some starting late / occluded."""
    rng = np.random.default_rng(seed)
    xyz = np.empty((T, N, 3))
    xyz[..., :2] = rng.uniform(-0.5, 0.5, (1, N, 2)) + 0.01 * np.arange(T)[:, None, None]
    xyz[..., 2] = rng.uniform(3, 5, (1, N)) + 0.05 * np.arange(T)[:, None] * rng.uniform(-1, 1, (1, N))
    first = np.zeros(N, int)
    first[1] = 3
    vis = np.arange(T)[:, None] >= first[None, :]
    vis[5:7, 2] = False
    return xyz, vis, first


def write_bag(path, frames: dict[str, list], K=K, camera=True):
    """frames[topic] = [(stamp, ids, payload, vis)], payload xyz (n, 3) or (uv (n, 2), ratio (n,))."""
    with BagWriter(path) as bw:
        if camera:
            bw.add_topic("/camera_info", "sensor_msgs/msg/CameraInfo")
            hdr = ROSBAGS.header(T0, "cam")
            bw.write("/camera_info", make_camera_info(ROSBAGS, hdr, K, W, H), T0)
        for topic, items in frames.items():
            bw.add_topic(topic, PC2)
            for st, ids, payload, vis in items:
                hdr = ROSBAGS.header(st, "cam")
                if isinstance(payload, tuple):
                    msg = make_ratio_cloud(ROSBAGS, hdr, ids, payload[0], payload[1], vis)
                else:
                    msg = make_points_cloud(ROSBAGS, hdr, ids, payload, vis)
                bw.write(topic, msg, st)


def gt_items(xyz, vis, first, ids=None):
    T, N = vis.shape
    ids = np.arange(10, 10 + N, dtype=np.uint32) if ids is None else ids
    out = []
    for t in range(T):
        alive = t >= first
        out.append((T0 + t * DT, ids[alive], xyz[t, alive], vis[t, alive]))
    return out


def project(xyz):
    return np.stack([xyz[..., 0] / xyz[..., 2] * F + K[0, 2], xyz[..., 1] / xyz[..., 2] * F + K[1, 2]], -1)


def ratio_items(xyz, vis, first):
    T, N = vis.shape
    ids = np.arange(10, 10 + N, dtype=np.uint32)
    z0 = xyz[first, np.arange(N), 2]
    out = []
    for t in range(T):
        alive = t >= first
        uv = project(xyz[t, alive])
        out.append((T0 + t * DT, ids[alive], (uv, xyz[t, alive, 2] / z0[alive]), vis[t, alive]))
    return out


@pytest.fixture()
def gt_bag(tmp_path):
    xyz, vis, first = truth()
    p = tmp_path / "gt"
    write_bag(p, {"/gt/points": gt_items(xyz, vis, first)})
    return p, (xyz, vis, first)


def test_truth_against_itself_scores_perfectly(tmp_path, gt_bag, capsys):
    gt_path, (xyz, vis, first) = gt_bag
    pred = tmp_path / "pred.mcap"
    write_bag(pred, {"/points": gt_items(xyz, vis, first), "/depth_ratios": ratio_items(xyz, vis, first)}, camera=False)
    js = tmp_path / "out" / "eval.json"
    assert main(["eval", str(pred), "--gt", str(gt_path), "--json", str(js)]) == 0
    out = capsys.readouterr().out
    assert "points/median" in out and "ratios/per_trajectory" in out and "APD" in out
    res = json.loads(js.read_text())
    for s in ("none", "per_trajectory", "median", "scale_and_shift"):
        assert res["points"][s]["apd"] == pytest.approx(1.0)
        assert res["points"][s]["aj"] == pytest.approx(1.0)
        assert res["points"][s]["oa"] == pytest.approx(1.0)
    assert res["points"]["none"]["tc"] == pytest.approx(0.0, abs=1e-6)
    assert res["ratios"]["apd"] == pytest.approx(1.0)
    assert res["ratios"]["aj"] == pytest.approx(1.0)
    assert res["info"] == {"frames": 10, "tracks": 5, "gt_visible_points": int(vis.sum())}


def test_scaled_points_need_scaling_and_missing_tracks_count_as_occluded(tmp_path, gt_bag):
    gt_path, (xyz, vis, first) = gt_bag
    items = gt_items(2.0 * xyz, vis, first)
    st, ids, p, v = items[4]
    items[4] = (st, ids[1:], p[1:], v[1:])  # track 10 missing at frame 4
    pred = tmp_path / "pred"
    write_bag(pred, {"/points": items}, camera=False)
    res = E.evaluate_bags(str(pred), str(gt_path))
    assert "ratios" not in res
    n = int(vis.sum())
    assert res["points"]["none"]["apd"] == 0.0
    assert res["points"]["median"]["apd"] == pytest.approx((n - 1) / n)
    assert res["points"]["median"]["oa"] == pytest.approx(1 - 1 / (vis.size - 3))  # 3 frames before track 11 starts
    assert res["points"]["scale_and_shift"]["apd"] == pytest.approx((n - 1) / n)


def test_gt_to_arrays_by_hand():
    cf = E.CloudFrames(
        stamps=np.array([20, 10]),
        ids=[np.array([7, 3], np.uint32), np.array([3], np.uint32)],
        vis=[np.array([True, False]), np.array([True])],
        xyz=[np.array([[0, 0, 2.0], [1, 1, 3.0]]), np.array([[1, 1, 4.0]])],
        topic="/gt/points",
    )
    g = E.gt_to_arrays(cf)
    assert g.stamps.tolist() == [10, 20]
    assert g.ids.tolist() == [3, 7]
    assert g.query_frame.tolist() == [0, 1]
    assert g.vis.tolist() == [[True, False], [False, True]]
    assert g.xyz[0, 0, 2] == 4.0 and g.xyz[1, 0, 2] == 3.0 and np.isnan(g.xyz[0, 1]).all()
    pred = E.CloudFrames(stamps=np.array([10, 20]), ids=[np.array([3, 99], np.uint32), np.array([7], np.uint32)],
                         vis=[np.array([True, True]), np.array([True])],
                         xyz=[np.array([[1, 1, 4.0], [5, 5, 5.0]]), np.array([[0, 0, 2.0]])], topic="/points")
    xyz, v, unknown = E.pred_to_arrays(g, pred, "xyz")
    assert unknown == 1
    assert v.tolist() == [[True, False], [False, True]]
    with pytest.raises(SeuratError, match="do not match"):
        E.match_frames(g.stamps, E.CloudFrames(stamps=np.array([10, 30]), ids=[], vis=[]))


def _run_cli(*args):
    return subprocess.run([sys.executable, "-m", "seurat_ros.cli", *args], capture_output=True, text=True, timeout=120)


@pytest.mark.slow
def test_bad_input_gives_a_one_line_reason(tmp_path, gt_bag):
    gt_path, (xyz, vis, first) = gt_bag
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not a bag at all")
    r = _run_cli("eval", str(junk), "--gt", str(gt_path))
    assert r.returncode == 1 and "error" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    # prediction without /points or /depth_ratios
    empty = tmp_path / "empty"
    write_bag(empty, {"/other": gt_items(xyz, vis, first)}, camera=False)
    with pytest.raises(SeuratError, match="missing topic"):
        E.evaluate_bags(str(empty), str(gt_path))
    # ground truth without /gt/points
    with pytest.raises(SeuratError, match="missing topic /gt/points"):
        E.evaluate_bags(str(gt_path), str(empty))
    # stamps of OUT and IN differ
    shifted = [(st + 1, i, p, v) for st, i, p, v in gt_items(xyz, vis, first)]
    bad = tmp_path / "shifted"
    write_bag(bad, {"/points": shifted}, camera=False)
    r = _run_cli("eval", str(bad), "--gt", str(gt_path))
    assert r.returncode == 1 and "do not match" in r.stderr
    # a frame missing from the prediction
    short = tmp_path / "short"
    write_bag(short, {"/points": gt_items(xyz, vis, first)[:-1]}, camera=False)
    with pytest.raises(SeuratError, match="1 ground-truth frames missing"):
        E.evaluate_bags(str(short), str(gt_path))
    # missing bag
    r = _run_cli("eval", str(tmp_path / "nope"), "--gt", str(gt_path))
    assert r.returncode == 1 and "no such file" in r.stderr


def test_table_format_has_the_columns():
    txt = E.format_table({"points/median": {"apd": 0.5, "aj": 0.25, "oa": 1.0, "tc": 0.01, "absrel": 0.1, "delta1": float("nan")}})
    head, row = txt.splitlines()
    for c in ("APD", "3D-AJ", "OA", "TC", "AbsRel", "δ1"):
        assert c in head
    assert "50.00" in row and "25.00" in row and "n/a" in row


# ----------------------------------------------------------------------------------------------
# bench logic on hand-built scenes (the synthetic world is exercised by the CLI test below)


def test_run_bench_scores_the_oracle_perfectly_and_groups_by_family():
    from seurat_ros.model import baselines as Bl
    from seurat_ros import bench as SB
    from test_baselines import plane_scene

    scenes = [plane_scene(seed=1), plane_scene(seed=2, speed=0.0), plane_scene(seed=3, mono_noise=0.05)]
    scenes[1].family = "static"
    methods = {m: Bl.METHODS[m] for m in ("oracle", "constant", "per_frame", "per_frame_smooth", "density")}
    res = SB.run_bench(iter(scenes), methods, total=3, progress=False)
    assert set(res["oracle"]) == {"dolly", "static", "all"}
    assert res["oracle"]["all"]["_scenes"] == 3 and res["oracle"]["dolly"]["_scenes"] == 2
    for s in SB.SCALINGS:
        assert res["oracle"]["all"][s]["apd"] == pytest.approx(1.0)
        assert res["oracle"]["all"][s]["aj"] == pytest.approx(1.0)
    # constant depth on a receding plane is wrong; on the static plane it is right
    assert res["constant"]["dolly"]["per_trajectory"]["apd"] < 0.5
    assert res["constant"]["static"]["per_trajectory"]["apd"] == pytest.approx(1.0)
    # smoothing helps the noisy per-frame lift on TC
    assert res["per_frame_smooth"]["all"]["per_trajectory"]["tc"] < res["per_frame"]["all"]["per_trajectory"]["tc"]
    txt = SB.format_tables(res)
    assert "family dolly (2 scenes)" in txt and "average over all scenes (3 scenes)" in txt
    assert "APD(traj)" in txt and "d1(s&s)" in txt
    rows = SB.summary_rows(res)
    assert rows["oracle"]["APD(traj)"] == pytest.approx(1.0)


def test_prediction_bag_round_trips_through_eval(tmp_path):
    from seurat_ros.model import baselines as Bl
    from seurat_ros.commands.bench import write_prediction_bag
    from test_baselines import plane_scene

    s = plane_scene(seed=4)
    s.query_first = np.array([0, 2, 0, 0, 0, 0])
    s.query_gt.vis[:2, 1] = False
    pred = tmp_path / "pred"
    n = write_prediction_bag(str(pred), s, Bl.oracle_depth(s))
    assert n == 2 * s.num_frames
    stamps = s.frame_stamps()
    T, N = s.query.vis.shape
    items = []
    for t in range(T):
        alive = t >= s.query_first
        items.append((int(stamps[t]), s.query.ids[alive], s.query_xyz[t, alive], s.query_gt.vis[t, alive]))
    gt = tmp_path / "gt"
    write_bag(gt, {"/gt/points": items}, K=s.K)
    res = E.evaluate_bags(str(pred), str(gt))
    assert res["points"]["none"]["apd"] == pytest.approx(1.0)
    assert res["ratios"]["apd"] == pytest.approx(1.0)
    assert res["ratios"]["aj"] == pytest.approx(1.0)


# ----------------------------------------------------------------------------------------------
# with the synthetic world: seurat synth -> prediction bag -> seurat eval; seurat bench


def _points_bag_from_gt(gt_path, out):
    """A prediction bag whose /points are the /gt/points of gt_path (same stamps, ids, vis)."""
    from seurat_ros.bagio import open_bag

    with open_bag(gt_path) as bag, BagWriter(out) as bw:
        bw.add_topic("/points", PC2)
        for _, t, msg in bag.messages(["/gt/points"]):
            bw.write("/points", msg, t)


@pytest.mark.slow
def test_synth_bag_truth_against_itself_and_oracle_prediction(tmp_path, capsys):
    gt = tmp_path / "gt"
    seed = 2_000_003
    assert main(["synth", str(gt), "--seed", str(seed), "--frames", "6", "--oracle-tracker", "--no-images", "--quiet"]) == 0
    pred = tmp_path / "pred.mcap"
    _points_bag_from_gt(gt, pred)
    js = tmp_path / "self.json"
    assert main(["eval", str(pred), "--gt", str(gt), "--json", str(js)]) == 0
    res = json.loads(js.read_text())
    for s in ("none", "per_trajectory", "median", "scale_and_shift"):
        assert res["points"][s]["apd"] == pytest.approx(1.0) and res["points"][s]["aj"] == pytest.approx(1.0)
    # the oracle method of bench, written as a bag, scores 1 as well (oracle tracker: lifted truth)
    ob = tmp_path / "oracle"
    assert main(["bench", "--method", "oracle", "--write-bag", str(ob), "--seed", str(seed), "--frames", "6",
                 "--oracle-tracker"]) == 0
    js2 = tmp_path / "oracle.json"
    assert main(["eval", str(ob), "--gt", str(gt), "--json", str(js2)]) == 0
    res = json.loads(js2.read_text())
    assert res["points"]["none"]["apd"] == pytest.approx(1.0)
    assert res["ratios"]["apd"] == pytest.approx(1.0)
    # a bench bag for a different number of frames does not match the ground truth
    bad = tmp_path / "bad"
    assert main(["bench", "--method", "constant", "--write-bag", str(bad), "--seed", str(seed), "--frames", "5"]) == 0
    assert main(["eval", str(bad), "--gt", str(gt)]) == 1
    assert "do not match" in capsys.readouterr().err


@pytest.mark.slow
def test_bench_cli_writes_tables_json_and_png(tmp_path, capsys):
    js, png = tmp_path / "b.json", tmp_path / "b.png"
    rc = main(["bench", "--scenes", "1", "--family", "static", "--frames", "5", "--method", "constant",
               "--method", "oracle", "--json", str(js), "--png", str(png), "--no-progress"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "family static (1 scenes)" in out and "average over all scenes" in out
    data = json.loads(js.read_text())
    assert data["meta"]["plan"][0][0] == "static"
    # both kinds of depth source by default: camera rows, the oracle (no depth source) once
    assert set(data["results"]) == {"constant", "constant@camera", "oracle"}
    assert data["meta"]["depth"] == "both"
    assert data["summary"]["oracle"]["APD(traj)"] > 0.8
    # the depth camera is far closer to the truth than the monocular network
    assert data["summary"]["constant@camera"]["APD(med)"] > data["summary"]["constant"]["APD(med)"]
    assert png.stat().st_size > 1000


def test_bench_cli_rejects_bad_arguments(capsys):
    assert main(["bench", "--method", "nope"]) == 1
    assert "unknown method" in capsys.readouterr().err
    assert main(["bench", "--frames", "1"]) == 1
    assert main(["bench", "--write-bag", "x", "--method", "oracle"]) == 1
    assert "--seed" in capsys.readouterr().err
    assert main(["bench", "--family", "sideways"]) == 1


@pytest.mark.slow
def test_bench_extra_model_rows(tmp_path, capsys):
    """`--extra NAME=CKPT,...` adds model rows (ablations) beside the baselines."""
    from ros_helpers import tiny_checkpoint

    from seurat_ros.commands.bench import parse_extra

    assert parse_extra(["a=x.pt", "b=y.pt,window=0,metric=causal"]) == {
        "a": {"checkpoint": "x.pt"}, "b": {"checkpoint": "y.pt", "window": 0, "metric": "causal"}}
    assert parse_extra(["c=z.pt,precision=bf16_weights,iters=3,symmetric=1"]) == {
        "c": {"checkpoint": "z.pt", "precision": "bf16_weights", "iters": 3, "symmetric": 1}}
    for bad in ("noequals", "a=", "a=x.pt,colour=red", "a=x.pt,window=eight", "a=x.pt,iters=many"):
        with pytest.raises(SeuratError):
            parse_extra([bad])
    ck = tiny_checkpoint(tmp_path / "tiny.pt")
    js = tmp_path / "b.json"
    rc = main(["bench", "--scenes", "1", "--family", "static", "--frames", "10", "--method", "constant",
               "--method", "tiny_whole", "--method", "tiny_causal", "--depth", "mono",
               "--extra", f"tiny_whole={ck},window=0", "--extra", f"tiny_causal={ck},metric=causal",
               "--json", str(js), "--png", "", "--no-progress"])
    assert rc == 0, capsys.readouterr().err
    data = json.loads(js.read_text())
    assert set(data["results"]) == {"constant", "tiny_whole", "tiny_causal"}
    assert 0.0 <= data["summary"]["tiny_whole"]["APD(traj)"] <= 1.0
    assert main(["bench", "--extra", f"x={tmp_path / 'missing.pt'}", "--method", "x"]) == 1
    assert main(["bench", "--extra", f"x={ck},precision=fp8", "--method", "x"]) == 1
    assert "precision" in capsys.readouterr().err


@pytest.mark.slow
def test_bench_row_with_its_own_fusion_presets(tmp_path):
    """`fusion=FILE` of an --extra row: the causal metric uses that file's preset for the scene's
    kind of depth source; the shipped presets written to a file give the shipped row exactly."""
    from ros_helpers import tiny_checkpoint

    from seurat_ros.commands.bench import make_bench_scene, parse_extra
    from seurat_ros.model.lifting.fusion import FusionParams, load_presets, write_presets
    from seurat_ros.model.predict import make_method

    assert parse_extra(["f=z.pt,metric=causal,fusion=runs/f.json"]) == {
        "f": {"checkpoint": "z.pt", "metric": "causal", "fusion": "runs/f.json"}}
    ck = tiny_checkpoint(tmp_path / "tiny.pt")
    shipped = {k: FusionParams(**v) for k, v in load_presets().items()}
    same, fast = tmp_path / "same.json", tmp_path / "fast.json"
    write_presets(same, shipped)
    write_presets(fast, {**shipped, "mono": FusionParams.preset("mono", same, smoothing=1.0)})
    scene = make_bench_scene("static", 2000006, 12, oracle_tracker=False)
    depth = {name: make_method(ck, metric="causal", grid=8, iters=1, fusion=f)(scene)
             for name, f in (("shipped", None), ("same", same), ("fast", fast))}
    np.testing.assert_array_equal(depth["same"], depth["shipped"])
    known = np.isfinite(depth["shipped"])
    assert known.any() and np.array_equal(known, np.isfinite(depth["fast"]))
    assert not np.allclose(depth["fast"][known], depth["shipped"][known])


@pytest.mark.slow
def test_bench_held_out_study_reads_the_families_from_the_checkpoint(tmp_path, capsys):
    """`--held-out OUT=IN`: the families OUT's checkpoint was not trained on are held out, and
    the two rows are tabulated side by side per family (the leave-family-out study)."""
    import torch
    from ros_helpers import tiny_checkpoint

    ck_in = tiny_checkpoint(tmp_path / "in.pt")
    ck_out = tmp_path / "out.pt"
    doc = torch.load(ck_in, weights_only=True)
    from seurat_ros.model.synth import CAMERA_FAMILIES

    doc["data"] = {"families": [f for f in CAMERA_FAMILIES if f != "studio"]}
    torch.save(doc, ck_out)
    js = tmp_path / "b.json"
    args = ["bench", "--scenes", "1", "--family", "static", "--family", "studio", "--frames", "6", "--depth", "mono",
            "--method", "a", "--method", "x", "--extra", f"a={ck_in}", "--extra", f"x={ck_out}",
            "--json", str(js), "--png", "", "--no-progress"]
    assert main(args + ["--held-out", "x=a"]) == 0, capsys.readouterr().err
    out = capsys.readouterr().out
    assert "leave-family-out: x (trained without studio) against a" in out
    held = json.loads(js.read_text())["held_out"]["x"]
    assert held["families"] == ["studio"] and held["in_family_row"] == "a"
    assert [(r["family"], r["held_out"]) for r in held["rows"]] == [("studio", True), ("trained in by both", False)]
    # the IN row trained on every family cannot be the held-out one; rows must be benched
    assert main(args + ["--held-out", "a=x"]) == 1
    assert "trained on every family" in capsys.readouterr().err
    assert main(args + ["--held-out", "x=nope"]) == 1
    assert "not benched" in capsys.readouterr().err


def test_bench_paired_compares_two_rows_scene_by_scene(tmp_path, capsys):
    """`--paired A=B` prints and stores A's per-trajectory APD against B's, scene by scene."""
    js = tmp_path / "b.json"
    args = ["bench", "--scenes", "2", "--family", "static", "--frames", "6", "--depth", "mono", "--method", "oracle",
            "--method", "constant", "--json", str(js), "--png", "", "--no-progress"]
    assert main(args + ["--paired", "oracle=constant"]) == 0, capsys.readouterr().err
    assert "== paired: oracle against constant" in capsys.readouterr().out
    doc = json.loads(js.read_text())
    rows = {r["family"]: r for r in doc["paired"]["oracle=constant"]}
    assert rows["static"]["scenes"] == 2 and rows["static"]["difference"] > 0
    cells = doc["results"]
    assert rows["all"]["difference"] == pytest.approx(cells["oracle"]["all"]["per_trajectory"]["apd"]
                                                      - cells["constant"]["all"]["per_trajectory"]["apd"])
    for bad, msg in (("oracle", "expected A=B"), ("oracle=oracle", "expected A=B"), ("oracle=nope", "not benched")):
        assert main(args + ["--paired", bad]) == 1
        assert msg in capsys.readouterr().err
