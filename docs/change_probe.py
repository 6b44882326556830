"""How much of a track's true depth change the chained ratios carry, by family and size of change.

    .venv/bin/python docs/change_probe.py CKPT [--scenes N] [--oracle-tracker]   # ~3 s per scene, 2 cores

The node's configuration (1 iteration, 16x16 grid, window 8 / stride 4, no metric) on the
bench's 24-frame test scenes (`--scenes` per family, the bench's seeds). For each scene and each
bin of the tracks' true depth change (`seurat_ros.bench.CHANGE_EDGES`: the range of a track's
true log depth over the frames it is evaluated), over the frames where a track is truly visible:
the least-squares slope of the chained log ratio on the true one (1: the change is carried in
full, 0: the ratios stay at 1), their correlation, and the median |error| against the median
|true log ratio| (an |error| as large as the change is no better than constant depth). The
figures are in `model/ablations/README.md`, "Where static cameras lose".
"""
from __future__ import annotations

import argparse

import numpy as np
import torch

from seurat_ros.bench import CHANGE_EDGES, change_bins, change_label
from seurat_ros.commands.bench import bench_scene_list, families, make_bench_scene
from seurat_ros.config import DEFAULTS
from seurat_ros.model.baselines import started_mask, track_start
from seurat_ros.model.lifting.predictor import WindowPredictor
from seurat_ros.model.predict import predict_scene

FRAMES = 24


def carried(scene, ratio: np.ndarray, bins: np.ndarray, b: int) -> tuple[int, float, float, float, float] | None:
    """(tracks, slope, correlation, median |error|, median |true|) of bin b; None under 10 samples."""
    T, N = ratio.shape
    start = track_start(scene)
    z = np.asarray(scene.query_xyz[..., 2], np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):                          # z <= 0 behind the camera
        truth = np.log(z / z[start, np.arange(N)][None])                          # (T, N)
        pred = np.log(ratio.astype(np.float64))
    sel = ((bins == b)[None] & np.asarray(scene.query_gt.vis, bool) & started_mask(T, start) & np.isfinite(pred)
           & np.isfinite(truth))
    g, p = truth[sel], pred[sel]
    if g.size < 10 or not np.any(g):
        return None
    return (int(sel.any(0).sum()), float(np.sum(g * p) / np.sum(g * g)), float(np.corrcoef(g, p)[0, 1]),
            float(np.median(np.abs(p - g))), float(np.median(np.abs(g))))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--scenes", type=int, default=3, help="test scenes per family (default 3, the bench's)")
    ap.add_argument("--oracle-tracker", action="store_true", help="true 2D tracks (queries and supports)")
    args = ap.parse_args()
    torch.set_num_threads(2)
    pred = WindowPredictor.from_checkpoint(args.checkpoint, iters=DEFAULTS.iterations)
    print(f"{'scene':18s} " + " | ".join(f"{change_label(b)[len('change: '):]:>36s}" for b in range(1, len(CHANGE_EDGES) - 1)))
    for fam, seed in bench_scene_list(args.scenes, families()):
        scene = make_bench_scene(fam, seed, FRAMES, args.oracle_tracker)
        ratio = predict_scene(scene, pred, metric="none", grid=DEFAULTS.support_grid)["ratio"]
        bins = change_bins(scene)
        cells = []
        for b in range(1, len(CHANGE_EDGES) - 1):
            c = carried(scene, ratio, bins, b)
            cells.append(f"{'-':>36s}" if c is None else
                         f"n {c[0]:3d} slope {c[1]:+.2f} r {c[2]:+.2f} |e| {c[3]:.3f}/{c[4]:.3f}")
        print(f"{fam + ' ' + str(seed):18s} " + " | ".join(cells), flush=True)


if __name__ == "__main__":
    main()
