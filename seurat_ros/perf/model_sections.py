"""`seurat perf`'s sections on the model alone: per-window latency, FLOPs and efficiency,
the speed-ups one at a time.

Shapes: N queries, M = grid^2 supporting tracks, W window frames.
"""
from __future__ import annotations

import math
from typing import Any, Callable

import numpy as np

from seurat_ros.model.flops import counted_flops, window_flops
from seurat_ros.perf.core import ModelUnderTest, PerfOptions, _repeats, _sweep_rows, default_variant, make_predictor, perf_intrinsics, percentile_stats, still_camera_window, synthetic_window, time_calls, time_round_robin, variants

def latency_section(mut: ModelUnderTest, opt: PerfOptions, bar: Any = None) -> dict[str, Any]:
    """Per-window latency rows for every (predictor, dtype, N), the support-only cost of the fast
    path, and the fitted fixed + per-query cost."""
    import torch

    h = w_img = opt.image_size
    k = perf_intrinsics(h, w_img)
    m = opt.grid * opt.grid
    rows: list[dict[str, Any]] = []
    fits: dict[str, dict[str, float]] = {}
    fns: dict[tuple, Callable[[], Any]] = {}     # every configuration, timed round-robin
    reps: dict[tuple, int] = {}
    configs: list[tuple[str, str]] = []           # (predictor, dtype) in the order they are reported
    windows = {n: synthetic_window(n, m, opt.window, h, w_img, seed=n) for n in opt.queries}
    # the node's default configuration again at the paper's grid (the 24 x 24 sweep)
    ref_grid = opt.paper_grid if opt.paper_grid not in (None, opt.grid) else None
    ref_variant = default_variant()
    if ref_variant not in variants(opt):
        ref_grid = None
    if ref_grid is not None:
        ref_windows = {n: synthetic_window(n, ref_grid * ref_grid, opt.window, h, w_img, seed=n) for n in opt.queries}
        pred = make_predictor(ref_variant[0], mut.net, ref_variant[1], opt.iters, opt.chunk)
        for n in opt.queries:
            fns[("paper",) + ref_variant + (n,)] = lambda pred=pred, win=ref_windows[n]: pred.predict(*win, h, w_img, K=k)
            reps[("paper",) + ref_variant + (n,)] = _repeats(opt, n)
    # the node's default configuration on a still camera's windows (background_reference at work)
    still_variant = ref_variant if ref_variant in variants(opt) else None
    if still_variant is not None:
        still_windows = {n: still_camera_window(n, m, opt.window, h, w_img, seed=n) for n in opt.queries}
        pred = make_predictor(still_variant[0], mut.net, still_variant[1], opt.iters, opt.chunk)
        for n in opt.queries:
            fns[("still",) + still_variant + (n,)] = lambda pred=pred, win=still_windows[n]: pred.predict(*win, h, w_img, K=k)
            reps[("still",) + still_variant + (n,)] = _repeats(opt, n)
    for dtype in opt.dtypes:
        if "fast" in opt.predictors and mut.cfg.two_branch:
            _q, _qv, s_uv, s_vis = synthetic_window(1, m, opt.window, h, w_img, seed=1)
            s_t, sv_t = torch.from_numpy(s_uv)[None], torch.from_numpy(s_vis)[None]
            hw = torch.tensor([[float(h), float(w_img)]])

            def enc(dtype: str = dtype, s_t: Any = s_t, sv_t: Any = sv_t, hw: Any = hw) -> Any:
                with torch.inference_mode(), torch.autocast("cpu", torch.bfloat16, enabled=dtype == "bfloat16"):
                    return mut.net.encode_support(s_t, sv_t, hw, opt.iters, fused=True)
            fns[("support", dtype)], reps[("support", dtype)] = enc, opt.repeats
        for kind in opt.predictors:
            if kind == "fast_pure" and dtype != "bfloat16":
                continue
            pred = make_predictor(kind, mut.net, dtype, opt.iters, opt.chunk)
            configs.append((kind, dtype))
            for n in opt.queries:
                fns[(kind, dtype, n)] = lambda pred=pred, win=windows[n]: pred.predict(*win, h, w_img, K=k)
                reps[(kind, dtype, n)] = _repeats(opt, n)
    if bar is not None:
        bar.set_postfix_str(f"{len(fns)} configurations, round-robin")
    timed = time_round_robin(fns, reps, opt.warmup)
    support = {k[1]: percentile_stats(ts) for k, ts in timed.items() if k[0] == "support"}
    for kind, dtype in configs:
        cfg_rows, fits[f"{kind}/{dtype}"] = _sweep_rows(timed, (kind, dtype), kind, dtype, m, opt)
        rows += cfg_rows
        if bar is not None:
            bar.update(len(cfg_rows))
    paper_rows: list[dict[str, Any]] = []
    if ref_grid is not None:
        paper_rows, fits[f"{ref_variant[0]}/{ref_variant[1]} at {ref_grid}^2"] = _sweep_rows(
            timed, ("paper",) + ref_variant, *ref_variant, ref_grid * ref_grid, opt)
    still_rows: list[dict[str, Any]] = []
    if still_variant is not None:
        still_rows, fits[f"{still_variant[0]}/{still_variant[1]}, still camera"] = _sweep_rows(
            timed, ("still",) + still_variant, *still_variant, m, opt)
    return {"rows": rows, "paper_grid_rows": paper_rows, "paper_grid": ref_grid, "still_camera_rows": still_rows,
            "fit": fits, "support_only": support,
            "iters": opt.iters or mut.cfg.iters, "chunk_fast": opt.chunk}


# ============================================================================ FLOPs
# the analytic formula (`window_flops`) and FlopCounterMode's count (`counted_flops`) live beside
# the network they count, in seurat_ros.model.flops


def matmul_call(dtype: str, size: int) -> Callable[[], Any]:
    """One size x size x size matmul in dtype (the machine's ceiling), as a call to time."""
    import torch

    dt = torch.bfloat16 if dtype == "bfloat16" else torch.float32
    g = torch.Generator().manual_seed(0)
    a = torch.randn(size, size, generator=g).to(dt)
    b = torch.randn(size, size, generator=g).to(dt)
    return lambda: torch.mm(a, b)


def flops_section(mut: ModelUnderTest, opt: PerfOptions) -> dict[str, Any]:
    """Analytic and counted FLOPs of a window; the model's GFLOP/s at N = flops_queries against the
    matmul ceiling of its dtype, timed round-robin with it."""
    n, m, w = opt.flops_queries, opt.grid * opt.grid, opt.window
    iters = opt.iters or mut.cfg.iters
    out: dict[str, Any] = {"queries": n, "support": m, "window": w, "iters": iters, "paths": {}}
    for path in ("forward", "fast"):
        parts = window_flops(mut.cfg, n, m, w, iters, path)
        total = sum(parts.values())
        counted = counted_flops(mut.net, n, m, w, iters, path) if (path == "forward" or mut.cfg.two_branch) else None
        out["paths"][path] = {"analytic_gflop": total / 1e9, "counted_gflop": None if counted is None else counted / 1e9,
                              "relative_difference": None if not counted else (total - counted) / counted,
                              "by_component_gflop": {k: v / 1e9 for k, v in sorted(parts.items())}}
    # per query and fixed (support) part of the fast path
    f0 = sum(window_flops(mut.cfg, 0, m, w, iters, "fast").values())
    f1 = sum(window_flops(mut.cfg, 1, m, w, iters, "fast").values())
    out["fast_fixed_gflop"] = f0 / 1e9
    out["fast_per_query_mflop"] = (f1 - f0) / 1e6
    # the ceiling and the model's windows round-robin: their ratio must not depend on when each
    # was timed on a machine whose speed drifts
    win = synthetic_window(n, m, w, opt.image_size, opt.image_size, seed=n)
    fns: dict[tuple, Callable[[], Any]] = {("matmul", d): matmul_call(d, opt.matmul_size) for d in opt.dtypes}
    for kind, dtype in variants(opt):
        pred = make_predictor(kind, mut.net, dtype, opt.iters, opt.chunk)
        fns[(kind, dtype)] = lambda pred=pred: pred.predict(*win, opt.image_size, opt.image_size)
    timed = time_round_robin(fns, opt.matmul_repeats, 1, settle=1)
    ceil = {}
    for dtype in opt.dtypes:
        med = float(np.median(timed[("matmul", dtype)]))
        ceil[dtype] = {"size": opt.matmul_size, "median_s": med, "gflops": 2.0 * opt.matmul_size ** 3 / med / 1e9}
    out["matmul"] = ceil
    shipped_chunk = int(make_predictor("shipped", mut.net, "float32", opt.iters, opt.chunk).chunk)
    out["shipped_chunk"] = shipped_chunk
    eff = []
    for kind, dtype in variants(opt):
        path = "forward" if kind == "shipped" else "fast"
        # the shipped predictor runs the full forward (support included) once per query chunk
        chunks = 1 if path == "fast" else math.ceil(n / shipped_chunk)
        work = (sum(window_flops(mut.cfg, math.ceil(n / chunks), m, w, iters, path).values()) * chunks
                if path == "forward" else sum(window_flops(mut.cfg, n, m, w, iters, "fast").values()))
        median_ms = float(np.median(timed[(kind, dtype)])) * 1e3
        gfs = work / (median_ms / 1e3) / 1e9
        eff.append({"predictor": kind, "dtype": dtype, "queries": n, "median_ms": median_ms,
                    "executed_gflop": work / 1e9, "gflops": gfs, "fraction_of_matmul": gfs / ceil[dtype]["gflops"]})
    out["efficiency"] = eff
    return out


# ============================================================================ speed-ups, one at a time
def speedups_section(mut: ModelUnderTest, opt: PerfOptions, ceilings: dict[str, float] | None = None) -> dict[str, Any]:
    """Each inference speed-up alone at N = flops_queries, with the speed-up predicted if time
    were matmul FLOPs / the matmul ceiling of the step's dtype (`ceilings`: GFLOP/s by dtype,
    from the flops section; without them the dtype is ignored)."""
    import torch

    from seurat_ros.model.network import ModelConfig, SeuratNet

    n, m, w = opt.flops_queries, opt.grid * opt.grid, opt.window
    h = opt.image_size
    q_uv, q_vis, s_uv, s_vis = synthetic_window(n, m, w, h, h, seed=5)
    cfg = mut.cfg
    iters = opt.iters or cfg.iters
    shipped_chunk = int(make_predictor("shipped", mut.net, "float32", opt.iters, opt.chunk).chunk)
    fwd = sum(window_flops(cfg, math.ceil(n / math.ceil(n / shipped_chunk)), m, w, iters, "forward").values())
    fwd *= math.ceil(n / shipped_chunk)
    fast = sum(window_flops(cfg, n, m, w, iters, "fast").values())
    small_cfg = ModelConfig(**{**cfg.to_dict(), "hidden": max(cfg.heads, cfg.hidden // 2)})
    torch.manual_seed(0)
    small = SeuratNet(small_cfg).eval()
    small_fl = sum(window_flops(small_cfg, n, m, w, iters, "fast").values())
    from seurat_ros.model.lifting.predictor import WindowPredictor

    f32, bf = "float32", "bfloat16"
    steps = [  # name, predictor, executed matmul FLOPs, dtype of the matmuls
        ("shipped float32 (baseline)", WindowPredictor(mut.net, iters=opt.iters, fast=False), fwd, f32),
        ("shipped + bfloat16 autocast", WindowPredictor(mut.net, bf16=True, iters=opt.iters, fast=False), fwd, bf),
        ("support once + cached cross K/V, float32", WindowPredictor(mut.net, iters=opt.iters, chunk=opt.chunk),
         fast, f32),
        ("  same, queries in chunks of 64 (less batching)",
         WindowPredictor(mut.net, iters=opt.iters, chunk=64), fast, f32),
        ("support once, bfloat16 autocast", WindowPredictor(mut.net, bf16=True, iters=opt.iters, chunk=opt.chunk),
         fast, bf),
        ("support once, bfloat16 weights (no autocast)",
         WindowPredictor(mut.net, pure_bf16=True, iters=opt.iters, chunk=opt.chunk), fast, bf),
        (f"  same, hidden {small_cfg.hidden} instead of {cfg.hidden} (untrained)",
         WindowPredictor(small, pure_bf16=True, iters=opt.iters, chunk=opt.chunk), small_fl, bf),
    ]
    ceil = {d: (ceilings or {}).get(d, 1.0) for d in (f32, bf)}
    ref = steps[0][1].predict(q_uv, q_vis, s_uv, s_vis, h, h)
    rows = []
    for name, pred, fl, dtype in steps:
        st = percentile_stats(time_calls(lambda: pred.predict(q_uv, q_vis, s_uv, s_vis, h, h), opt.repeats, opt.warmup))
        out = pred.predict(q_uv, q_vis, s_uv, s_vis, h, h)
        diff = float(np.abs(out - ref).max()) if pred.net.cfg.hidden == cfg.hidden else None
        rows.append({"step": name, "dtype": dtype, "median_ms": st["median_ms"], "p90_ms": st["p90_ms"],
                     "gflop": fl / 1e9, "max_abs_diff_vs_baseline": diff})
    base = rows[0]
    for r in rows:
        r["speedup_vs_baseline"] = base["median_ms"] / r["median_ms"]
        r["flop_predicted_speedup"] = (base["gflop"] / ceil[base["dtype"]]) / (r["gflop"] / ceil[r["dtype"]])
    return {"queries": n, "support": m, "window": w, "rows": rows, "ceilings_used": bool(ceilings)}
