"""`seurat bench` reports groups of camera families beside the families (the generalisation protocol)."""
from __future__ import annotations

import dataclasses

import numpy as np

from _toy_scenes import toy_scene
from seurat_ros.model.baselines import METHODS
from seurat_ros import bench as B


def _with_mono(sc, fam):
    mono = np.broadcast_to(sc.query_depth.mean(), (sc.num_frames, sc.height, sc.width)).astype(np.float32)
    return dataclasses.replace(sc, family=fam, mono_depth=mono)


def test_groups_are_the_mean_over_their_scenes_and_are_tabulated():
    def scene(seed, fam):
        return _with_mono(toy_scene(seed), fam)

    scenes = [scene(s, f) for s, f in ((0, "a"), (1, "a"), (2, "b"), (3, "c"))]
    methods = {"constant": METHODS["constant"]}
    res = B.run_bench(scenes, methods, progress=False, groups={"ab": ("a", "b"), "none": ("z",)})
    row = res["constant"]
    assert row["group: ab"]["_scenes"] == 3 and "group: none" not in row
    per = [B.score_depth(s, METHODS["constant"](s))["per_trajectory"]["apd"] for s in scenes[:3]]
    np.testing.assert_allclose(row["group: ab"]["per_trajectory"]["apd"], np.mean(per), rtol=1e-9)
    assert B.families_of(res) == ["a", "b", "c", "group: ab", "all"]
    text = B.format_tables(res)
    assert "== group ab (3 scenes) ==" in text and "== family c (1 scenes) ==" in text


def test_tracks_of_some_families_are_also_scored_by_their_true_depth_change():
    sc = _with_mono(toy_scene(4), "still")
    seen = np.flatnonzero(np.asarray(sc.query_gt.vis).sum(0) >= 8)[:4]   # tracks seen on 8 frames or more
    z = np.array(sc.query_xyz[..., 2], np.float64)
    z[:, seen[:3]] = z[:1, seen[:3]]                      # three tracks whose depth never changes
    z[:, seen[3]] = z[0, seen[3]] * np.linspace(1.0, 1.2, sc.num_frames)   # one that grows by 18 % in log depth
    xyz = np.array(sc.query_xyz, np.float64)
    xyz[..., :2] *= (z / sc.query_xyz[..., 2])[..., None]        # the same rays, the new depths
    xyz[..., 2] = z
    sc = dataclasses.replace(sc, query_xyz=xyz, query_depth=z.astype(np.float32))
    bins = B.change_bins(sc)
    assert (bins[seen[:3]] == 0).all() and bins[seen[3]] == len(B.CHANGE_EDGES) - 2
    unseen = np.asarray(sc.query_gt.vis).sum(0) == 0      # never visible: no depth change to bin
    assert (bins[unseen] == -1).all() and set(bins[~unseen].tolist()) <= set(range(len(B.CHANGE_EDGES) - 1))
    other = _with_mono(toy_scene(5), "moving")
    methods = {"constant": METHODS["constant"]}
    res = B.run_bench([sc, other], methods, progress=False, change_families=("still",))["constant"]
    still, grows = B.change_label(0), B.change_label(len(B.CHANGE_EDGES) - 2)
    assert still == "change: < 0.3 %" and grows == "change: > 10 %"
    # constant depth is exact where nothing changes; the bins never enter the average over scenes
    assert res[still]["per_trajectory"]["apd"] > res[grows]["per_trajectory"]["apd"]
    assert res["all"]["_scenes"] == 2 and res[grows]["_scenes"] == 1 and res[grows]["_families"] == ["still"]
    keys = B.families_of({"constant": res})
    assert keys[:3] == ["moving", "still", "all"] and all(k.startswith(B.CHANGE_PREFIX) for k in keys[3:])
    text = B.format_tables({"constant": res})
    assert "== tracks of still whose true depth changes by > 10 % (1 scenes; per-trajectory columns) ==" in text


def _cell(apd):
    return {"per_trajectory": {"apd": apd}, "_scenes": 1}


def test_held_out_rows_put_the_two_runs_side_by_side_per_family():
    results = {"all": {"studio": _cell(0.6), "driving": _cell(0.3), "static": _cell(0.5), "dolly": _cell(0.4),
                       "group: static camera": _cell(0.55), "all": _cell(0.45)},
               "ex": {"studio": _cell(0.45), "driving": _cell(0.3), "static": _cell(0.55), "dolly": _cell(0.3),
                      "group: static camera": _cell(0.5), "all": _cell(0.4)}}
    rows = B.held_out_rows(results, "ex", "all", ("studio", "driving"))
    by = {r["family"]: r for r in rows}
    assert [r["family"] for r in rows] == ["driving", "studio", "trained in by both"]
    assert by["studio"]["held_out"] and by["driving"]["held_out"] and not by["trained in by both"]["held_out"]
    np.testing.assert_allclose(by["studio"]["ratio"], 0.75)
    np.testing.assert_allclose([by["trained in by both"]["in_family"], by["trained in by both"]["held_out_score"]],
                               [0.45, 0.425])
    text = B.format_held_out(rows, "ex", "all", ("studio", "driving"))
    assert "trained without studio, driving" in text and "0.75" in text and f">= {B.HELD_OUT_TARGET}" in text
    # a family only one row was scored on is left out
    del results["ex"]["dolly"]
    assert "dolly" not in {r["family"] for r in B.held_out_rows(results, "ex", "all", ("studio",))}


def test_paired_rows_compare_two_methods_scene_by_scene():
    scenes = [_with_mono(toy_scene(s), f) for s, f in ((0, "a"), (1, "a"), (2, "a"), (3, "b"))]
    methods = {"oracle": METHODS["oracle"], "constant": METHODS["constant"]}
    res = B.run_bench(scenes, methods, progress=False, groups={"ab": ("a", "b")})
    per = {n: [B.score_depth(s, METHODS[n](s))["per_trajectory"]["apd"] for s in scenes] for n in methods}
    assert [v for _, v in res["oracle"]["a"]["_apd_traj"]] == per["oracle"][:3]
    assert [i for i, _ in res["constant"]["all"]["_apd_traj"]] == [0, 1, 2, 3]
    rows = {r["family"]: r for r in B.paired_rows(res, "oracle", "constant")}
    assert list(rows) == ["a", "b", "group: ab", "all"]
    d = np.array(per["oracle"]) - np.array(per["constant"])
    np.testing.assert_allclose(rows["a"]["difference"], d[:3].mean(), rtol=1e-9)
    np.testing.assert_allclose(rows["a"]["standard_error"], d[:3].std(ddof=1) / np.sqrt(3), rtol=1e-9)
    assert rows["all"]["scenes"] == 4 and rows["all"]["wins"] == int((d > 0).sum()) and rows["all"]["wins"] >= 3
    assert np.isnan(rows["b"]["standard_error"])                    # one scene: no spread to measure
    # the other way round: the opposite difference, the wins become losses
    back = {r["family"]: r for r in B.paired_rows(res, "constant", "oracle")}
    np.testing.assert_allclose(back["all"]["difference"], -rows["all"]["difference"])
    assert back["all"]["losses"] == rows["all"]["wins"]
    text = B.format_paired(list(rows.values()), "oracle", "constant")
    assert "== paired: oracle against constant" in text and "group ab" in text
    assert f"{100 * d.mean():+.1f} +- {100 * d.std(ddof=1) / 2:.1f}" in text
    assert B.paired_rows(res, "oracle", "missing") == []
