"""The motion-similarity term's probe: five bench scenes, a checkpoint, alpha set by hand or as trained.

    .venv/bin/python docs/motion_probe.py CKPT [ALPHA ...]     # ~20 s per alpha on a 2-core CPU

CKPT without the term (`ModelConfig.motion_bias` off, e.g. the shipped weights) gets it with
alpha 0 (`init_weights`: the same function); each ALPHA sets every term's alpha
(`set_motion_strength`); no ALPHA: the checkpoint's own. The node's configuration (1 iteration,
16x16 grid, window 8 / stride 4) on 24-frame test scenes with the scenes' supporting tracks; per
scene, the mean |log-ratio error| of the queries' chained ratios over frames 1-23 and, for static
cameras, the median last-frame log ratio of the static points (`seurat_ros.drift.static_mask`).
The table is in `model/ablations/README.md`, "Motion-similarity attention".
"""
from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import torch

from seurat_ros.commands.bench import make_bench_scene
from seurat_ros.drift import static_mask
from seurat_ros.model.lifting.predictor import WindowPredictor
from seurat_ros.model.network import SeuratNet, load_model
from seurat_ros.model.network_blocks import set_motion_strength
from seurat_ros.model.predict import predict_scene
from seurat_ros.model.run_files import init_weights

#: (family, test seed): the worst static scene (an object covers 57 % of the grid), another
#: static one, a studio, a dolly (whose expansion the term can hide) and a handheld
SCENES = (("static", 2000008), ("static", 2000000), ("studio", 2000006), ("dolly", 2000001), ("handheld", 2000005))
FRAMES = 24


def motion_model(path: Path) -> SeuratNet:
    """The checkpoint as a model with the motion term (alpha 0 when it was trained without)."""
    net, cfg = load_model(path)
    if not cfg.motion_bias:
        cfg = dataclasses.replace(cfg, motion_bias=True)
        net = SeuratNet(cfg)
        init_weights(net, path, cfg)
        net.eval()
    return net


def scene_figures(scene, ratio: np.ndarray) -> tuple[float, float]:
    """(mean |log-ratio error| over frames 1.., median last-frame log ratio of static points or NaN)."""
    d = scene.query_depth.astype(np.float64)
    n = d.shape[1]
    first = np.argmax(np.isfinite(ratio), axis=0)                  # each track's first output frame
    with np.errstate(invalid="ignore", divide="ignore"):
        err = np.abs(np.log(ratio) - np.log(d / d[first, np.arange(n)]))[1:]
    static = static_mask(scene) & np.isfinite(ratio[-1]) if scene.family in ("static", "studio") else None
    st = float(np.median(np.log(ratio[-1, static]))) if static is not None and static.any() else float("nan")
    return float(np.nanmean(err)), st


def main(argv: list[str]) -> int:
    if not argv:
        sys.exit(__doc__)
    torch.set_num_threads(2)
    net = motion_model(Path(argv[0]))
    alphas = [float(a) for a in argv[1:]] or [None]
    scenes = [make_bench_scene(f, s, FRAMES, oracle_tracker=False) for f, s in SCENES]
    for alpha in alphas:
        if alpha is not None:
            set_motion_strength(net, alpha)
        pred = WindowPredictor(net, iters=1)
        cells = []
        for sc in scenes:
            err, st = scene_figures(sc, predict_scene(sc, pred, metric="none", grid=16)["ratio"].astype(np.float64))
            cells.append(f"{sc.family} {sc.seed}: " + (f"static {st:+.3f}, " if np.isfinite(st) else "") + f"error {err:.3f}")
        print(f"alpha {'as trained' if alpha is None else alpha}: " + " | ".join(cells), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
