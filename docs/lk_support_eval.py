"""Accuracy of the node's own supporting grid (Lucas-Kanade on /image) by grid size and LK patch.

    .venv/bin/python docs/lk_support_eval.py [WORKDIR]      # ~10 min on 2 cores

Ten synthetic test bags (`seurat synth --split test --index i`, two per camera family, 48 frames
256x256, 300 queries) are replayed through the pipeline (fast float32 predictor, 1 iteration,
causal metric), once with the bag's /support_tracks and once with /support_tracks left out so the
pipeline tracks its grid on /image; `seurat eval` scores /depth_ratios (APD, per-trajectory
scaling). Results: docs/lk_support_eval.json; summary in docs/perf.md (the LK patch row).
"""
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

import seurat_ros.lk_support as lks
from seurat_ros.model.lifting.streaming import StreamingLifter
from seurat_ros.commands.eval import evaluate_bags
from seurat_ros.perf import load_model_under_test, make_predictor, replay_once

CONFIGS = [(24, 15, "support"), (16, 15, "support"), (24, 15, "lk"), (24, 11, "lk"), (16, 15, "lk"), (16, 11, "lk"),
           (16, 9, "lk")]                                      # (grid, LK patch side, support source)
FAMILIES = ["static", "dolly", "orbit", "shake", "rotation"]


def main(work: Path) -> dict:
    torch.set_num_threads(1)
    work.mkdir(parents=True, exist_ok=True)
    bags = []
    for i, fam in enumerate(FAMILIES * 2):
        b = work / f"bag{i}"
        if not b.exists():
            subprocess.run([sys.executable, "-m", "seurat_ros.cli", "synth", str(b), "--split", "test", "--index", str(i),
                            "--family", fam, "--frames", "48", "--queries", "300", "--size", "256", "--quiet"], check=True)
        bags.append(b)
    mut = load_model_under_test(None, work)
    pred = make_predictor("fast", mut.net, "float32", 1, 4096)
    orig = lks.LKSupportTracker.__init__
    res = {}
    try:
        for grid, ws, src in CONFIGS:
            def init(self, *a, ws=ws, **k):
                orig(self, *a, **k)
                self.win_size = ws
            lks.LKSupportTracker.__init__ = init
            apd = []
            for b in bags:
                out = work / "out"
                replay_once(b, out, lambda grid=grid: StreamingLifter(pred, window=8, stride=4, grid=grid, metric="causal"),
                            src == "support", 8, grid)
                apd.append(evaluate_bags(str(out), str(b))["ratios"]["apd"])
                shutil.rmtree(out)
            key = f"grid{grid} win{ws} {src}"
            res[key] = apd
            print(key, "APD(ratios, per-traj) mean %.2f" % (100 * np.mean(apd)), " ".join("%.1f" % (100 * a) for a in apd),
                  flush=True)
    finally:
        lks.LKSupportTracker.__init__ = orig
    return res


if __name__ == "__main__":
    res = main(Path(sys.argv[1] if len(sys.argv) > 1 else "out/lk_support_eval"))
    Path("docs/lk_support_eval.json").write_text(json.dumps(res, indent=1))
