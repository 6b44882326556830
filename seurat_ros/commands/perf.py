"""`seurat perf`: the speed benchmark of the model and the pipeline (see docs/perf.md).

Prints a table with PASS/FAIL beside each target and writes the same numbers as JSON.
"""
from __future__ import annotations

import argparse
import json
import math
import os
from pathlib import Path

from seurat_ros.errors import SeuratError
from seurat_ros import config as C


#: perf's names of the node's parameters: option and attribute
PERF_FLAGS = {"support_grid": "--grid", "iterations": "--iters"}
PERF_DESTS = {"support_grid": "grid", "iterations": "iters"}


def _ints(text: str) -> tuple[int, ...]:
    try:
        vals = tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not vals:
        raise argparse.ArgumentTypeError("expected at least one integer")
    return vals


def _names(text: str) -> tuple[str, ...]:
    vals = tuple(x.strip() for x in text.split(",") if x.strip())
    if not vals:
        raise argparse.ArgumentTypeError("expected at least one name")
    return vals


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", default="out/perf.json", metavar="FILE", help="write the results as JSON (default out/perf.json)")
    p.add_argument("--quick", action="store_true",
                   help="short run: N in 1,100,1000, 3 repeats, 2048 matmul, short replay/node/memory streams")
    p.add_argument("--sections", type=_names, default=None,
                   help="comma-separated subset of latency,flops,replay,node,memory (default all)")
    p.add_argument("--queries", type=_ints, default=None, help="query counts of the latency sweep (default 1,10,100,1000,10000)")
    p.add_argument("--dtypes", type=_names, default=None, help="float32,bfloat16 (default both)")
    p.add_argument("--predictors", type=_names, default=None,
                   help="shipped (seurat_ros.model.lifting.predictor.WindowPredictor), fast (its support-once path) (default both)")
    p.add_argument("--repeats", type=int, default=None, help="timed windows per configuration (default 20; quick 3)")
    p.add_argument("--warmup", type=int, default=None, help="untimed windows first (default 3; quick 1)")
    p.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    # the lifter's options, from the node's parameters (seurat_ros.config): --window, --grid
    # (support_grid), --iters (iterations, every one measured; 0: the checkpoint's own)
    C.add_arguments(p, ("window", "support_grid", "iterations"), flags=PERF_FLAGS, dests=PERF_DESTS)
    p.add_argument("--paper-grid", type=int, default=24,
                   help="the latency sweep of the node's default configuration runs again at this grid (default 24, "
                        "the paper's; 0: not)")
    p.add_argument("--chunk", type=int, default=4096, help="query chunk of the fast predictor (default 4096)")
    p.add_argument("--matmul-size", type=int, default=None, help="side of the ceiling matmul (default 4096; quick 2048)")
    p.add_argument("--replay-frames", type=int, default=None, help="frames of the replay bag (default 120; quick 32)")
    p.add_argument("--node-frames", type=int, default=None, help="frames published to the node (default 150; quick 60)")
    p.add_argument("--replay-queries", type=int, default=None, help="query tracks of the replay stream (default 1000)")
    p.add_argument("--node-queries", type=int, default=None, help="query tracks published to the node (default 1000)")
    p.add_argument("--mem-frames", type=int, default=None, help="frames of the memory stream (default 10000; quick 1500)")
    p.add_argument("--mem-first", type=int, default=None, help="reference frame of the RSS growth (default 1000; quick 300)")
    p.add_argument("--checkpoint", default=None, help="model checkpoint (default: shipped weights, else a random cpu preset)")
    p.add_argument("--workdir", default=None, help="keep the bags and logs here (default: a temporary directory)")
    p.add_argument("--strict", action="store_true", help="exit 1 when a target fails")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def build_options(args: argparse.Namespace):
    from seurat_ros.perf import PerfOptions

    kw = {}
    for name, key in (("sections", "sections"), ("queries", "queries"), ("dtypes", "dtypes"),
                      ("predictors", "predictors"), ("repeats", "repeats"), ("warmup", "warmup"),
                      ("matmul_size", "matmul_size"), ("replay_frames", "replay_frames"),
                      ("node_frames", "node_frames"), ("mem_frames", "mem_frames"), ("mem_first", "mem_first"),
                      ("replay_queries", "replay_queries"), ("node_queries", "node_queries")):
        v = getattr(args, name)
        if v is not None:
            kw[key] = v
    kw.update(threads=args.threads, window=args.window, grid=args.grid, paper_grid=args.paper_grid or None,
              iters=args.iters or None, chunk=args.chunk, checkpoint=args.checkpoint, workdir=args.workdir, progress=not args.no_progress)
    opt = PerfOptions.quick(**kw) if args.quick else PerfOptions(**kw)
    if args.mem_frames is not None and args.mem_first is None and opt.mem_first >= opt.mem_frames:
        opt.mem_first = max(1, opt.mem_frames // 10)
    opt.validate()
    return opt


def _clean(x):
    """JSON-safe: NaN/Inf -> None, tuples -> lists."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    return x


def write_json(path: Path, res: dict) -> None:
    """Atomic write (a temporary file renamed over FILE)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(json.dumps(_clean(res), indent=2, allow_nan=False) + "\n")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def run(args: argparse.Namespace) -> int:
    from seurat_ros.model.lifting.predictor import keep_freed_memory
    from seurat_ros.perf import format_table, run_perf

    keep_freed_memory()  # process-wide, as the node and replay run (docs/perf.md)
    opt = build_options(args)
    out = Path(args.json)
    if out.exists() and out.is_dir():
        raise SeuratError(f"--json {out} is a directory")
    res = run_perf(opt)
    print(format_table(res))
    try:
        write_json(out, res)
    except OSError as exc:
        raise SeuratError(f"cannot write {out}: {exc}") from None
    print(f"-> {out}")
    failed = [t for t in res["targets"] if t["passed"] is False]
    if res["errors"]:
        return 1
    return 1 if (args.strict and failed) else 0
