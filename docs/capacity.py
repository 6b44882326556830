"""Capacity by measurement: the model's width, depth and refinement iterations against speed.

    .venv/bin/python docs/capacity.py [BENCH_JSON]      # ~3 min on a quiet 2-core CPU

Speed: one window of the node's default path (fast predictor, float32, 16x16 supporting grid,
W 8, 1000 queries, `--threads 2`) for every architecture below, timed round-robin
(`seurat_ros.perf.core.time_round_robin`, so every configuration sees the same drift of a shared
VM). The weights are random: speed does not depend on their values.

Accuracy: the rows of BENCH_JSON (the command is in `model/ablations/README.md`, "Capacity"),
per-trajectory APD of the node's `/points` averaged over the bench's families, for the
configurations that were trained.

Writes docs/capacity.json and docs/images/capacity.png (APD against window time).
"""
from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import torch

from seurat_ros.model.network import SeuratNet, load_model
from seurat_ros.perf.core import make_predictor, percentile_stats, synthetic_window, time_round_robin

ROOT = Path(__file__).resolve().parents[1]
QUERIES, GRID, SIZE, REPEATS = 1000, 16, 256, 12
TARGET_MS = 133.0     # seurat perf: the real-time line at stride 4 and 30 Hz
#: (label, hidden, layers, iterations at inference, bench row of the trained model or None)
CONFIGS = [
    ("hidden 64, 2 layers, 1 iteration (shipped)", 64, 2, 1, "seurat_node"),
    ("hidden 64, 2 layers, 2 iterations", 64, 2, 2, "seurat_node_iters2"),
    ("hidden 64, 2 layers, 4 iterations (as trained)", 64, 2, 4, "seurat_node_iters4"),
    ("hidden 64, 3 layers, 1 iteration", 64, 3, 1, "layers3_node"),
    ("hidden 64, 4 layers, 1 iteration", 64, 4, 1, None),
    ("hidden 96, 2 layers, 1 iteration", 96, 2, 1, None),
    ("hidden 128, 2 layers, 1 iteration", 128, 2, 1, None),
]


def speeds() -> dict[str, dict]:
    torch.set_num_threads(2)
    _net, base = load_model(None)
    win = synthetic_window(QUERIES, GRID * GRID, base.window, SIZE, SIZE, seed=QUERIES)
    fns, params = {}, {}
    for label, hidden, layers, iters, _row in CONFIGS:
        torch.manual_seed(0)
        cfg = dataclasses.replace(base, hidden=hidden, layers=layers)
        net = SeuratNet(cfg).eval()
        pred = make_predictor("fast", net, "float32", iters, 4096)
        fns[label] = lambda pred=pred: pred.predict(*win, SIZE, SIZE)
        params[label] = sum(p.numel() for p in net.parameters())
    timed = time_round_robin(fns, REPEATS, warmup=2)
    return {k: {**percentile_stats(v), "parameters": params[k]} for k, v in timed.items()}


def main(bench_json: Path | None) -> dict:
    bench = json.loads(bench_json.read_text()) if bench_json else {}
    summary = bench.get("summary", {})            # {row: {"APD(traj)": fraction, ...}} over every scene
    rows, timed = [], speeds()
    for label, hidden, layers, iters, row in CONFIGS:
        sp = timed[label]
        apd = summary.get(row, {}).get("APD(traj)") if row else None
        rows.append({"config": label, "hidden": hidden, "layers": layers, "iters": iters,
                     "parameters": sp["parameters"], "median_ms": sp["median_ms"], "p90_ms": sp["p90_ms"],
                     "apd_traj": None if apd is None else 100.0 * apd, "bench_row": row})
    print(f"window at {QUERIES} queries, fast float32, {GRID}x{GRID} grid, 2 threads (target <= {TARGET_MS:.0f} ms)")
    print(f"{'configuration':48s} {'params':>8s} {'median ms':>10s} {'p90 ms':>8s} {'APD(traj)':>10s}")
    for r in rows:
        apd = "-" if r["apd_traj"] is None else f"{r['apd_traj']:.1f}"
        print(f"{r['config']:48s} {r['parameters']:8d} {r['median_ms']:10.1f} {r['p90_ms']:8.1f} {apd:>10s}")
    out = {"queries": QUERIES, "grid": GRID, "target_ms": TARGET_MS, "bench": str(bench_json or ""), "rows": rows}
    (ROOT / "docs" / "capacity.json").write_text(json.dumps(out, indent=1) + "\n")
    plot(rows, ROOT / "docs" / "images" / "capacity.png")
    return out


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    trained = [r for r in rows if r["apd_traj"] is not None]
    for r in trained:
        ax.scatter(r["median_ms"], r["apd_traj"], s=40)
        ax.annotate(r["config"], (r["median_ms"], r["apd_traj"]), fontsize=7, xytext=(4, 4), textcoords="offset points")
    ax.margins(x=0.3, y=0.2)
    for r in rows:                                   # speed only: a line at its window time
        if r["apd_traj"] is None:
            ax.axvline(r["median_ms"], color="0.8", lw=1)
            ax.text(r["median_ms"], ax.get_ylim()[0], f" hidden {r['hidden']}, {r['layers']} layers (not trained)",
                    rotation=90, fontsize=7, color="0.4", va="bottom")
    ax.axvline(TARGET_MS, color="r", ls="--", lw=1)
    ax.text(TARGET_MS, np.mean(ax.get_ylim()), " 133 ms target", color="r", fontsize=8)
    ax.set_xlabel(f"window time at {QUERIES} queries (ms, fast float32, 2 threads)")
    ax.set_ylabel("bench APD(traj) of /points (%)")
    ax.set_title("capacity: accuracy against speed")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else None)
