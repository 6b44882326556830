"""`seurat bench` reports groups of camera families beside the families (the generalisation protocol)."""
from __future__ import annotations

import dataclasses

import numpy as np

from _toy_scenes import toy_scene
from seurat_ros.model.baselines import METHODS
from seurat_ros import bench as B


def test_groups_are_the_mean_over_their_scenes_and_are_tabulated():
    def scene(seed, fam):
        sc = toy_scene(seed)
        mono = np.broadcast_to(sc.query_depth.mean(), (sc.num_frames, sc.height, sc.width)).astype(np.float32)
        return dataclasses.replace(sc, family=fam, mono_depth=mono)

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
