"""Fit the causal fusion's noise levels on the training world and write `model/weights/fusion.json`.

    python -m seurat_ros.model.lifting.fusion_fit --scenes 2 --out model/weights/fusion.json

For every training scene (`--scenes` per camera family of the varied world, the "train" split, rendered, noisy
tracker) the model runs as the node runs it (1 iteration, 16x16 supporting grid, W 8, S 4,
no metric), and the chained ratios, the depth source sampled at the tracked positions as the
lifter samples it, and the true depth go to `fusion_fitting.fit_fusion_params` (the measured noise
levels) and `fusion_fitting.tune_fusion_params` (the choices they do not settle), once per kind of
depth source (`seurat_ros.model.depth_sources.DEPTH_KINDS`).
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime
import sys
import time
from pathlib import Path

import numpy as np

from seurat_ros.config import DEFAULTS
from seurat_ros.model.lifting.fusion import FUSION_FILE, write_presets
from seurat_ros.model.lifting.fusion_fitting import (FitSample, fit_fusion_params, load_fit_samples, save_fit_samples,
                                                    tune_fusion_params)

#: the node's configuration (seurat_ros.config defaults)
NODE_ITERATIONS, NODE_GRID, NODE_WINDOW, NODE_STRIDE = (DEFAULTS.iterations, DEFAULTS.support_grid, DEFAULTS.window,
                                                        DEFAULTS.stride)
#: frames of each fit clip that a kind's fit reads (the pass runs the longest). The published
#: level's correction rate trades a level placed by the depth source against the depth change that
#: the source's slowly varying error writes into every track over time, so the clips must outlast
#: that error's correlation time: the monocular source's semivariogram still rises at 16 frames
#: (its fitted AR(1) correlation is 0.995 per frame), and fitted on 24-frame clips its preset
#: (smoothing 0.01, against 0.001) scored 8.9 APD per track less on static cameras over 96 frames. A depth
#: camera's error is white (its semivariogram is flat); fitted on 96-frame clips its choices
#: scored 0.8 lower on 24-frame test clips and 0.3 lower on 96-frame ones (scene by scene) than on 24
#: (model/ablations/README.md, "Fusion fit horizon").
FIT_FRAMES = {"mono": 96, "camera": 24}
#: the published clouds' TC at most this fraction of the depth source's own, by kind (README,
#: "Fusion"): with a depth camera, /points are to be at least twice as smooth as its depth
MAX_TC_RATIO: dict[str, float] = {"camera": 0.5}


def _sci(x: float) -> str:
    m, e = f"{x:.1e}".split("e")
    return f"{m}e{int(e)}"


def preset_table_rows(presets: dict) -> list[str]:
    """The README's preset table rows ("Fusion") for {kind: preset dict} (model/weights/fusion.json)."""
    rows = []
    for kind, p in presets.items():
        noise = f"{_sci(p['depth_noise'])} + {_sci(p['depth_noise_z2'])} z²" if p["depth_noise_z2"] else _sci(p["depth_noise"])
        cells = [f"`{kind}`", _sci(p["ratio_noise"]), _sci(p["ratio_noise_occluded"]), noise,
                 _sci(p["flicker"]) if p["flicker"] else "0", "every track" if p["lookahead"] else "holes only",
                 "yes" if p["publish_ahead"] else "no", "yes" if p["adaptive"] else "no",
                 f"{_sci(p['fault_noise'])} ({_sci(p['fault_prob'])})" if p.get("fault_noise", 0.0) > 0 else "no",
                 f"{p['smoothing']:g}"]
        rows.append("| " + " | ".join(cells) + " |")
    return rows


def scene_fit_samples(scene, ratio: np.ndarray, kinds) -> dict[str, FitSample]:
    """{kind: FitSample} of one scene with its chained ratios (T, N) in query columns."""
    from seurat_ros.model.depth_sources import scene_depth_source
    from seurat_ros.model.predict import frame_tracks
    from seurat_ros.model.geometry import bilinear_sample

    T, N = ratio.shape
    col = {int(i): j for j, i in enumerate(np.asarray(scene.query.ids).tolist())}
    vis = np.zeros((T, N), bool)
    uv = np.full((T, N, 2), np.nan, np.float32)
    for t in range(T):
        ids, u, v = frame_tracks(scene.query, t, scene.height, scene.width)
        c = np.array([col[int(i)] for i in ids], np.int64)
        vis[t, c], uv[t, c] = v, u
    out = {}
    for kind in kinds:
        src = scene_depth_source(scene, kind)
        samples = np.full((T, N), np.nan)
        for t in range(T):
            c = np.flatnonzero(vis[t])
            samples[t, c] = bilinear_sample(src[t], uv[t, c])
        out[kind] = FitSample(ratio, vis, samples, np.asarray(scene.query_depth, np.float64))
    return out


def first_frames(sample: FitSample, frames: int | None) -> FitSample:
    """The sample's first `frames` frames (None: all). Ratios are chained from each track's first
    frame, so a clip's first frames are a shorter clip."""
    if frames is None or sample.ratio.shape[0] <= frames:
        return sample
    return FitSample(**{f.name: np.asarray(getattr(sample, f.name))[:frames] for f in dataclasses.fields(sample)})


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m seurat_ros.model.lifting.fusion_fit", description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", type=int, default=2, help="training scenes per camera family (default 2)")
    ap.add_argument("--frames", type=int, default=max(FIT_FRAMES.values()),
                    help="frames per scene (default %(default)s); each kind's fit reads at most its FIT_FRAMES of them")
    ap.add_argument("--out", default=str(FUSION_FILE), help="fusion JSON to write (default: the shipped one)")
    ap.add_argument("--checkpoint", default=None, help="model weights (default: the shipped ones)")
    ap.add_argument("--samples", default=None, metavar="NPZ",
                    help="keep the model's pass over the fit scenes here: read it when the file exists (the "
                         "other options that shape the pass are then ignored), write it otherwise")
    args = ap.parse_args(argv)
    from tqdm import tqdm

    from seurat_ros.model import synth
    from seurat_ros.model.depth_sources import DEPTH_KINDS
    from seurat_ros.model.predict import predict_scene
    from seurat_ros.model.lifting.predictor import WindowPredictor

    fams = list(synth.CAMERA_FAMILIES)
    seeds = synth.scene_seeds("train", args.scenes * len(fams))
    t0 = time.perf_counter()
    if args.samples and Path(args.samples).exists():
        data = load_fit_samples(args.samples)
        seeds = seeds[:len(data[DEPTH_KINDS[0]])]
        print(f"read the model's pass over {len(seeds)} fit scenes from {args.samples}")
    else:
        pred = WindowPredictor.from_checkpoint(args.checkpoint, iters=NODE_ITERATIONS,
                                               background_reference=DEFAULTS.background_reference)
        data = {k: [] for k in DEPTH_KINDS}
        for i, seed in enumerate(tqdm(seeds, desc="fit-fusion", unit="scene")):
            cfg = synth.SceneConfig.varied(num_frames=args.frames, family=fams[i % len(fams)], render=True)
            scene = synth.make_scene(int(seed), cfg)
            ratio = predict_scene(scene, pred, window=NODE_WINDOW, stride=NODE_STRIDE, metric="none",
                                  grid=NODE_GRID)["ratio"]
            for kind, s in scene_fit_samples(scene, ratio.astype(np.float64), DEPTH_KINDS).items():
                data[kind].append(s)
        if args.samples:
            save_fit_samples(args.samples, data)
    presets, stats = {}, {}
    data = {kind: [first_frames(d, FIT_FRAMES.get(kind)) for d in ds] for kind, ds in data.items()}
    for kind in DEPTH_KINDS:
        measured, stats[kind] = fit_fusion_params(data[kind])
        stats[kind]["clip_frames"] = int(data[kind][0].ratio.shape[0])
        bound = stats[kind]["max_tc_ratio"] = MAX_TC_RATIO.get(kind)
        presets[kind], rows = tune_fusion_params(data[kind], measured, NODE_WINDOW, NODE_STRIDE,
                                                 depth_model=stats[kind]["depth_noise_vs_depth"], max_tc_ratio=bound)
        stats[kind]["measured"] = {k: v for k, v in measured.__dict__.items()}
        stats[kind]["candidates"] = rows
        for r in rows:
            print(f"  {kind} {r}")
        print(f"{kind}: {presets[kind]}")
    meta = {"fitted": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
            "command": "python -m seurat_ros.model.lifting.fusion_fit " + " ".join(sys.argv[1:] if argv is None else argv),
            "scenes": len(seeds), "split": "train", "frames": {k: stats[k]["clip_frames"] for k in DEPTH_KINDS},
            "model": f"{args.checkpoint or 'shipped weights'}, {NODE_ITERATIONS} iteration, grid {NODE_GRID}, "
                     f"W {NODE_WINDOW}, S {NODE_STRIDE}",
            "counts": stats, "seconds": round(time.perf_counter() - t0, 1)}
    doc = write_presets(args.out, presets, meta)
    print(f"wrote {args.out}; the README's preset table:")
    print("\n".join(preset_table_rows(doc["presets"])))
    return 0


if __name__ == "__main__":
    sys.exit(main())
