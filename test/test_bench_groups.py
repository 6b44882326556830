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
