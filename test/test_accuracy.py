"""Accuracy regression guard of the shipped weights: per-trajectory APD of the node's
configuration (`/points`: 1 iteration, 16x16 grid, background reference, causal fusion, float32) on a few held-out
bench scenes equals the recorded figures (`test/data/accuracy_reference.json`).

A change of the weights, the lifting core, the fusion or the synthetic world moves these
figures; when that is intended, record them again and say why in the commit:

    .venv/bin/python test/test_accuracy.py --record
"""
from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = ROOT / "test" / "data" / "accuracy_reference.json"
WEIGHTS = ROOT / "model" / "weights" / "seurat.pt"
#: (family, test seed): one static camera, one handheld, one outdoor, from the bench's test split
SCENES = (("studio", 2000011), ("shake", 2000012), ("driving", 2000013))
FRAMES = 24
#: how far an APD (a fraction) may move: float32 summation order differs across CPUs and may flip a few of the
#: ~30 000 thresholded points of a scene (3e-5 each); any real change moves it by more
TOLERANCE = 5e-4


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def measure() -> dict[str, float]:
    """{family: per-trajectory APD} of the node's configuration and of constant depth."""
    import torch

    from seurat_ros.bench import score_depth
    from seurat_ros.commands.bench import make_bench_scene
    from seurat_ros.config import DEFAULTS
    from seurat_ros.model.baselines import METHODS
    from seurat_ros.model.predict import make_method

    torch.set_num_threads(1)
    node = make_method(WEIGHTS, metric="causal", grid=DEFAULTS.support_grid, iters=DEFAULTS.iterations,
                       precision="fp32", window=DEFAULTS.window, stride=DEFAULTS.stride,
                       background_reference=DEFAULTS.background_reference)
    out = {}
    for family, seed in SCENES:
        scene = make_bench_scene(family, seed, FRAMES, oracle_tracker=False)
        out[f"{family}/seurat_node"] = score_depth(scene, node(scene))["per_trajectory"]["apd"]
        out[f"{family}/constant"] = score_depth(scene, METHODS["constant"](scene))["per_trajectory"]["apd"]
    return out


@pytest.mark.slow
@pytest.mark.skipif(not WEIGHTS.is_file(), reason="no shipped weights")
def test_shipped_weights_score_the_recorded_figures():
    ref = json.loads(REFERENCE.read_text())
    assert ref["weights_sha256"] == _sha256(WEIGHTS), (
        "the shipped weights changed: record their figures (python test/test_accuracy.py --record)")
    got = measure()
    assert set(got) == set(ref["apd"])
    for key, value in ref["apd"].items():
        assert np.isfinite(got[key]) and abs(got[key] - value) <= TOLERANCE, f"{key}: APD {got[key]:.3f}, recorded {value:.3f}"


if __name__ == "__main__":
    if sys.argv[1:] != ["--record"]:
        sys.exit(f"usage: {sys.argv[0]} --record")
    figures = measure()
    REFERENCE.write_text(json.dumps({"weights_sha256": _sha256(WEIGHTS), "frames": FRAMES,
                                     "apd": {k: round(v, 4) for k, v in figures.items()}}, indent=1) + "\n")
    print(json.dumps(figures, indent=1))
