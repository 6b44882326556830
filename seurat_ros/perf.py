"""`seurat perf`: the speed benchmark (model latency, FLOPs and efficiency, replay throughput,
live-node latency over DDS, memory growth). All numbers come from one run on this machine.

Sections (each a pure-ish function returning plain dicts, so the JSON is the table):
  latency   per-window latency of the window predictor for N query tracks (W frames, a
            grid x grid supporting grid, every refinement iteration), float32 and bfloat16
            autocast, the shipped `WindowPredictor` and its `fast` path (`SeuratNet.encode_support` once)
  flops     matmul FLOPs of one window, analytic (from the config) and counted
            (`torch.utils.flop_counter.FlopCounterMode`; both `seurat_ros.model.flops`),
            achieved GFLOP/s, fraction of a large matmul's GFLOP/s in the same dtype
  replay    frames/s of `seurat replay` on a 30 Hz `seurat synth` bag (support from
            /support_tracks; and LK-tracked from /image)
  node      the `lifter` node's stamp-to-receipt latency over DDS at 30 Hz
  memory    peak RSS and RSS growth of the pipeline over a long looped synthetic stream

Shapes: N queries, M = grid^2 supporting tracks, W window frames, C hidden, H heads.
"""
from __future__ import annotations

import math
import os
import platform
import resource
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

from seurat_ros.config import DEFAULTS, PARAMS
from seurat_ros.errors import SeuratError
from seurat_ros.model.flops import block_flops, counted_flops, window_flops  # noqa: F401 - block_flops re-exported

SECTIONS: tuple[str, ...] = ("latency", "flops", "speedups", "replay", "node", "memory")
DTYPES: tuple[str, ...] = ("float32", "bfloat16")
#: shipped: seurat_ros.model.lifting.predictor.WindowPredictor; fast: its fast path (support once); fast_pure: the
#: same with bfloat16 weights and activations (its "bfloat16" rows; it has no float32 rows)
PREDICTORS: tuple[str, ...] = ("shipped", "fast", "fast_pure")
MAX_QUERIES = 1 << 17          # per window, checked before allocating the synthetic window
MAX_FRAMES = 1_000_000


# ============================================================================ options
@dataclass
class PerfOptions:
    queries: tuple[int, ...] = (1, 10, 100, 1000, 10000)
    dtypes: tuple[str, ...] = DTYPES
    predictors: tuple[str, ...] = PREDICTORS
    sections: tuple[str, ...] = SECTIONS
    window: int = DEFAULTS.window
    grid: int = DEFAULTS.support_grid  # the node's default
    paper_grid: int | None = 24       # the node's default configuration is also swept at this grid (None: not)
    iters: int | None = None          # None: the checkpoint's own
    repeats: int = 20                 # timed windows per configuration (after warm-up)
    warmup: int = 3
    threads: int = 2
    chunk: int = 4096                 # query chunk of the fast predictor (shipped: its default)
    matmul_size: int = 4096
    matmul_repeats: int = 5
    flops_queries: int = 1000         # N of the efficiency row
    replay_frames: int = 120
    replay_queries: int = 1000
    image_size: int = 256
    node_frames: int = 150
    node_queries: int = 1000
    mem_frames: int = 10000
    mem_first: int = 1000             # RSS reference frame
    mem_queries: int = 1000
    checkpoint: str | None = None
    progress: bool = True
    workdir: str | None = None        # where bags go (default: a temporary directory)

    @classmethod
    def quick(cls, **kw: Any) -> "PerfOptions":
        base = dict(queries=(1, 100, 1000), repeats=3, warmup=1, matmul_size=2048, matmul_repeats=3,
                    replay_frames=32, node_frames=60, mem_frames=1500, mem_first=300)
        base.update(kw)
        return cls(**base)

    def validate(self) -> None:
        """SeuratError with a one-line reason for unusable options."""
        checks = [
            (len(self.queries) > 0 and all(1 <= q <= MAX_QUERIES for q in self.queries),
             f"--queries must be in 1..{MAX_QUERIES}"),
            (all(d in DTYPES for d in self.dtypes) and self.dtypes, f"--dtypes must be from {', '.join(DTYPES)}"),
            (all(p in PREDICTORS for p in self.predictors) and self.predictors,
             f"--predictors must be from {', '.join(PREDICTORS)}"),
            (all(s in SECTIONS for s in self.sections) and self.sections,
             f"--sections must be from {', '.join(SECTIONS)}"),
            (bool(variants(self)), "fast_pure needs --dtypes bfloat16"),
            (_within("window", self.window), "--window must be in {}..{}".format(*PARAMS["window"].range)),
            (_within("support_grid", self.grid)
             and (self.paper_grid is None or _within("support_grid", self.paper_grid)),
             "--grid and --paper-grid must be in {}..{}".format(*PARAMS["support_grid"].range)),
            (self.iters is None or _within("iterations", self.iters, 1), "--iters must be in 1..{}".format(
                PARAMS["iterations"].range[1])),
            (1 <= self.repeats <= 10000 and 0 <= self.warmup <= 1000, "--repeats >= 1 and --warmup >= 0"),
            (1 <= self.threads <= 256, "--threads must be in 1..256"),
            (1 <= self.chunk <= MAX_QUERIES, f"--chunk must be in 1..{MAX_QUERIES}"),
            (16 <= self.matmul_size <= 16384, "--matmul-size must be in 16..16384"),
            (1 <= self.flops_queries <= MAX_QUERIES, f"--flops-queries must be in 1..{MAX_QUERIES}"),
            (self.window <= self.replay_frames <= MAX_FRAMES, "--replay-frames must be >= --window"),
            (1 <= self.replay_queries <= 4096 and 1 <= self.node_queries <= 4096 and 1 <= self.mem_queries <= 4096,
             "query counts of replay/node/memory must be in 1..4096 (the pipeline's max_tracks)"),
            (32 <= self.image_size <= 4096, "--image-size must be in 32..4096"),
            (self.window <= self.node_frames <= MAX_FRAMES, "--node-frames must be >= --window"),
            (1 <= self.mem_first < self.mem_frames <= MAX_FRAMES, "need 1 <= --mem-first < --mem-frames"),
        ]
        for ok, why in checks:
            if not ok:
                raise SeuratError(why)


def _within(name: str, value: int, lo: int | None = None) -> bool:
    """`value` is in the range of the node's parameter `name` (from `lo` when given)."""
    low, high = PARAMS[name].range
    return (low if lo is None else lo) <= value <= high


def variants(opt: "PerfOptions") -> list[tuple[str, str]]:
    """(predictor, dtype) pairs measured, fastest expected last (fast_pure has bfloat16 only)."""
    return [(k, d) for k in opt.predictors for d in opt.dtypes if not (k == "fast_pure" and d != "bfloat16")]


# ============================================================================ small pure helpers
def percentile_stats(seconds: Sequence[float]) -> dict[str, float]:
    """Median / p90 / min / max (milliseconds) of timings in seconds."""
    a = np.asarray(seconds, dtype=np.float64) * 1e3
    if a.size == 0:
        return {"median_ms": math.nan, "p90_ms": math.nan, "min_ms": math.nan, "max_ms": math.nan, "n": 0}
    return {"median_ms": float(np.median(a)), "p90_ms": float(np.percentile(a, 90)),
            "min_ms": float(a.min()), "max_ms": float(a.max()), "n": int(a.size)}


def fit_linear(n: Sequence[float], t: Sequence[float]) -> tuple[float, float]:
    """Least-squares t = fixed + per_item * n (weighted by 1/t so small and large N both count).

    Returns (fixed, per_item) in the units of t; (t[0], 0) for a single point."""
    x = np.asarray(n, dtype=np.float64)
    y = np.asarray(t, dtype=np.float64)
    if x.size == 0:
        return math.nan, math.nan
    if x.size == 1 or np.ptp(x) == 0:
        return float(y.mean()), 0.0
    w = 1.0 / np.maximum(y, 1e-12)                                   # relative error
    A = np.stack([np.ones_like(x), x], axis=1) * w[:, None]
    coef, *_ = np.linalg.lstsq(A, y * w, rcond=None)
    return float(coef[0]), float(coef[1])


def synthetic_window(n: int, m: int, w: int, height: int, width: int, seed: int = 0
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Random smooth tracks of one window: q_uv (N, W, 2), q_vis (N, W), s_uv (M, W, 2), s_vis (M, W)."""
    if not (0 <= n <= MAX_QUERIES and 1 <= m <= MAX_QUERIES and 1 <= w <= 64):
        raise SeuratError(f"window of {n} queries, {m} supports, {w} frames is out of range")
    rng = np.random.default_rng(seed)

    def tracks(k: int) -> tuple[np.ndarray, np.ndarray]:
        start = rng.random((k, 1, 2)) * np.array([width - 1, height - 1])          # (K, 1, 2)
        walk = np.cumsum(rng.normal(0.0, 1.5, (k, w, 2)), axis=1)                  # (K, W, 2)
        uv = np.clip(start + walk, 0, [width - 1, height - 1]).astype(np.float32)
        vis = rng.random((k, w)) > 0.1
        return uv, vis

    q_uv, q_vis = tracks(n)
    s_uv, s_vis = tracks(m)
    return q_uv, q_vis, s_uv, s_vis


def load_average() -> list[float]:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return []


def rss_mb(pid: int | None = None) -> float:
    """Current resident set size (MiB) of a process (default: this one), from /proc."""
    return _proc_status_mb("VmRSS", pid)


def peak_rss_mb(pid: int | None = None) -> float:
    """Peak resident set size (MiB): VmHWM from /proc (getrusage for this process as fallback)."""
    v = _proc_status_mb("VmHWM", pid)
    if math.isnan(v) and pid is None:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return v


def _proc_status_mb(key: str, pid: int | None) -> float:
    path = Path(f"/proc/{pid if pid is not None else 'self'}/status")
    try:
        for line in path.read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    return math.nan


def machine_info(threads: int) -> dict[str, Any]:
    import torch

    flags = ""
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        pass
    model = next((ln.split(":", 1)[1].strip() for ln in flags.splitlines() if ln.startswith("model name")), platform.processor())
    return {"cpu": model, "cpus_online": os.cpu_count(), "torch_threads": threads, "torch": torch.__version__,
            "python": platform.python_version(), "amx_bf16": "amx_bf16" in flags, "avx512f": "avx512f" in flags,
            "avx512_bf16": "avx512_bf16" in flags,
            "node_default": dict(zip(("predictor", "dtype"), default_variant())),
            "load_average_start": load_average()}


def default_variant() -> tuple[str, str]:
    """(predictor, dtype) of the node's and replay's default `precision:=auto` on this machine:
    bfloat16 weights where the CPU multiplies bfloat16 natively, else float32."""
    from seurat_ros.model.lifting.predictor import resolve_precision

    return ("fast_pure", "bfloat16") if resolve_precision("auto") == "bf16_weights" else ("fast", "float32")


# ============================================================================ the model under test
@dataclass
class ModelUnderTest:
    net: Any
    cfg: Any
    source: str                   # "checkpoint PATH", "shipped", or "random init (preset cpu)"
    checkpoint: Path              # a file `load_model` reads (random init: written to the workdir)


def load_model_under_test(checkpoint: str | None, workdir: Path) -> ModelUnderTest:
    """The given checkpoint, else the shipped weights, else a random `cpu`-preset model (speed does
    not depend on the weight values) saved to workdir so replay and the node can load it."""
    import torch

    from seurat_ros.model.network import DEFAULT_WEIGHTS, PRESETS, SeuratNet, load_model

    if checkpoint is not None:
        if not Path(checkpoint).is_file():
            raise SeuratError(f"checkpoint {checkpoint}: no such file")
        try:
            net, cfg = load_model(checkpoint)
        except (ValueError, RuntimeError) as exc:
            raise SeuratError(f"cannot load checkpoint {checkpoint}: {exc}") from None
        return ModelUnderTest(net, cfg, f"checkpoint {checkpoint}", Path(checkpoint))
    if DEFAULT_WEIGHTS.is_file():
        net, cfg = load_model(None)
        return ModelUnderTest(net, cfg, "shipped", DEFAULT_WEIGHTS)
    cfg = PRESETS["cpu"]
    torch.manual_seed(0)
    net = SeuratNet(cfg).eval()
    with torch.no_grad():  # the heads start at zero: give them weights so outputs (and diffs) are non-trivial
        for head in (net.support.heads, getattr(getattr(net, "query", None), "heads", None)):
            if head is not None:
                for lin in (head.ratio, head.pos):
                    torch.nn.init.normal_(lin.weight, std=0.05)
                    torch.nn.init.normal_(lin.bias, std=0.02)
    path = workdir / "random_cpu_preset.pt"
    torch.save({"model": net.state_dict(), "config": cfg.to_dict()}, path)
    return ModelUnderTest(net, cfg, "random init (preset cpu; no shipped weights)", path)


def make_predictor(kind: str, net: Any, dtype: str, iters: int | None, chunk: int) -> Any:
    from seurat_ros.model.lifting.predictor import WindowPredictor

    bf16 = dtype == "bfloat16"
    if kind == "shipped":
        return WindowPredictor(net, device="cpu", bf16=bf16, iters=iters, fast=False)
    if kind == "fast":
        return WindowPredictor(net, device="cpu", bf16=bf16, iters=iters, chunk=chunk)
    if kind == "fast_pure":
        if not bf16:
            raise SeuratError("fast_pure runs in bfloat16 only")
        return WindowPredictor(net, device="cpu", iters=iters, chunk=chunk, pure_bf16=True)
    raise SeuratError(f"unknown predictor {kind!r}")


# ============================================================================ latency
def time_calls(fn: Callable[[], Any], repeats: int, warmup: int) -> list[float]:
    """Seconds of `repeats` calls of fn after `warmup` untimed calls."""
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def time_round_robin(fns: Mapping[Any, Callable[[], Any]], repeats: Mapping[Any, int] | int,
                     warmup: int, settle: int = 0) -> dict[Any, list[float]]:
    """Seconds of calls of every fn, interleaved: `warmup` untimed rounds, then rounds of one
    call of each fn until each has its `repeats` (an int for all, or per key). On a machine whose
    speed drifts (a shared VM: 20-30 % within minutes), every fn sees the same drift, so their
    medians compare; timed back to back, each would see its own. `settle` untimed calls of a fn
    go right before each of its timed calls, so it is timed in its own steady state (caches
    and allocator warm) rather than right after a different fn (a 4096^3 matmul leaves a model
    window ~20 % slower than it runs back to back)."""
    keys = list(fns)
    want = {k: int(repeats if isinstance(repeats, int) else repeats[k]) for k in keys}
    for _ in range(warmup):
        for k in keys:
            fns[k]()
    out: dict[Any, list[float]] = {k: [] for k in keys}
    for r in range(max(want.values(), default=0)):
        for k in keys:
            if r < want[k]:
                for _ in range(settle):
                    fns[k]()
                t0 = time.perf_counter()
                fns[k]()
                out[k].append(time.perf_counter() - t0)
    return out


def _repeats(opt: PerfOptions, n: int) -> int:
    """Timed windows of a latency configuration with n queries (at most 20 at 10 000 queries)."""
    return opt.repeats if n < 10000 else max(1, min(opt.repeats, 20))


def _sweep_rows(timed: Mapping[tuple, list[float]], key: tuple, kind: str, dtype: str, support: int,
                opt: PerfOptions) -> tuple[list[dict[str, Any]], dict[str, float]]:
    """The latency rows of one configuration (timed[key + (n,)] for every n) and their linear fit."""
    rows = [{"predictor": kind, "dtype": dtype, "queries": n, "support": support, "window": opt.window,
             **percentile_stats(timed[key + (n,)])} for n in opt.queries]
    fixed, per = fit_linear(opt.queries, [r["median_ms"] for r in rows])
    for r in rows:
        r["fit_ms"] = fixed + per * r["queries"]
    return rows, {"fixed_ms": fixed, "per_query_us": per * 1e3}


def latency_section(mut: ModelUnderTest, opt: PerfOptions, bar: Any = None) -> dict[str, Any]:
    """Per-window latency rows for every (predictor, dtype, N), the support-only cost of the fast
    path, and the fitted fixed + per-query cost."""
    import torch

    h = w_img = opt.image_size
    m = opt.grid * opt.grid
    rows: list[dict[str, Any]] = []
    fits: dict[str, dict[str, float]] = {}
    fns: dict[tuple, Callable[[], Any]] = {}     # every configuration, timed round-robin
    reps: dict[tuple, int] = {}
    configs: list[tuple[str, str]] = []           # (predictor, dtype) in the order they are reported
    windows = {n: synthetic_window(n, m, opt.window, h, w_img, seed=n) for n in opt.queries}
    # the node's default configuration again at the paper's grid (the issue's 24 x 24 sweep)
    ref_grid = opt.paper_grid if opt.paper_grid not in (None, opt.grid) else None
    ref_variant = default_variant()
    if ref_variant not in variants(opt):
        ref_grid = None
    if ref_grid is not None:
        ref_windows = {n: synthetic_window(n, ref_grid * ref_grid, opt.window, h, w_img, seed=n) for n in opt.queries}
        pred = make_predictor(ref_variant[0], mut.net, ref_variant[1], opt.iters, opt.chunk)
        for n in opt.queries:
            fns[("paper",) + ref_variant + (n,)] = lambda pred=pred, win=ref_windows[n]: pred.predict(*win, h, w_img)
            reps[("paper",) + ref_variant + (n,)] = _repeats(opt, n)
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
                fns[(kind, dtype, n)] = lambda pred=pred, win=windows[n]: pred.predict(*win, h, w_img)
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
    return {"rows": rows, "paper_grid_rows": paper_rows, "paper_grid": ref_grid, "fit": fits, "support_only": support,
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


# ============================================================================ replay
def make_synth_bag(out: Path, frames: int, queries: int, size: int, images: bool, seed: int = 11) -> Path:
    """`seurat synth OUT --queries N --frames T --rate 30` in a subprocess (the command as users run it)."""
    cmd = [sys.executable, "-m", "seurat_ros.cli", "synth", str(out), "--seed", str(seed), "--frames", str(frames),
           "--queries", str(queries), "--size", str(size), "--rate", "30", "--quiet"]
    if not images:
        cmd.append("--no-images")
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise SeuratError(f"seurat synth failed: {(res.stderr or res.stdout).strip().splitlines()[-1:]}")
    return out


def replay_once(bag: Path, out: Path, make_lifter: Callable[[], Any], use_support: bool, window: int,
                grid: int) -> dict[str, Any]:
    """`seurat replay`'s `replay()` over bag; support from /support_tracks, or (use_support False)
    the topic left out so the pipeline tracks the supporting grid on /image with LK."""
    from seurat_ros.bagio import BagWriter, open_bag
    from seurat_ros.commands.replay import INPUTS, replay
    from seurat_ros.pipeline import PipelineConfig

    cfg = PipelineConfig(window=window, stride=window // 2 or 1, support_grid=grid, blocking=True, inline=True)
    with open_bag(bag) as reader:
        topics = {name: default for name, (_o, default, _r) in INPUTS.items() if default in reader.topics}
        if not use_support:
            topics.pop("support_tracks", None)
        elif "support_tracks" not in topics:
            raise SeuratError(f"{bag} has no /support_tracks")
        with BagWriter(out) as writer:
            s = replay(reader, writer, make_lifter, cfg, topics, progress=False)
    fps = s["frames_out"] / s["seconds"] if s["seconds"] > 0 else math.nan
    return {"frames_in": s["frames_in"], "frames_out": s["frames_out"], "seconds": s["seconds"], "fps": fps,
            "support_source": s["support_source"], "skipped": s["skipped"]}


def _lifter_config(opt: PerfOptions, metric: str) -> Any:
    """The node's configuration with perf's window (stride: half of it), grid and `metric`."""
    return DEFAULTS.replace(window=opt.window, stride=max(1, opt.window // 2), support_grid=opt.grid, metric=metric)


def replay_section(mut: ModelUnderTest, opt: PerfOptions, workdir: Path, bar: Any = None) -> dict[str, Any]:
    from seurat_ros.lifter_factory import LifterFactory

    bag = make_synth_bag(workdir / "replay_in", opt.replay_frames, opt.replay_queries, opt.image_size, images=True)
    rows = []
    runs = [("support_tracks", True, k, d) for k, d in variants(opt)]
    node = default_variant()
    lk = node if node in variants(opt) else runs[-1][2:]
    runs.append(("image (LK)", False, *lk))                      # LK with the node's default precision
    for i, (source, use_support, kind, dtype) in enumerate(runs):
        make = LifterFactory(make_predictor(kind, mut.net, dtype, opt.iters, opt.chunk), _lifter_config(opt, "causal"))
        r = replay_once(bag, workdir / f"replay_out_{i}", make, use_support, opt.window, opt.grid)
        rows.append({"input": source, "predictor": kind, "dtype": dtype, "queries": opt.replay_queries, **r})
        if bar is not None:
            bar.set_postfix_str(f"replay {source} {kind} {dtype}: {r['fps']:.1f} fps")
    return {"bag_frames": opt.replay_frames, "rate_hz": 30.0, "image_size": opt.image_size, "rows": rows}


# ============================================================================ the live node over DDS
def node_section(mut: ModelUnderTest, opt: PerfOptions, workdir: Path) -> dict[str, Any]:
    """Start `lifter` (support from /support_tracks, shipped predictor), publish a synthetic
    stream at 30 Hz with header.stamp = publish time, and measure receipt time - stamp of every
    /depth_ratios message (includes the window's inherent W-1 frames of latency)."""
    import random

    from seurat_ros.model.synth import SceneConfig, make_scene

    import seurat_ros.msg_adapters as ma

    env = dict(os.environ)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    env.setdefault("ROS_DOMAIN_ID", str(random.SystemRandom().randint(101, 200)))
    env.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    env["OMP_NUM_THREADS"] = str(opt.threads)
    env["PYTHONUNBUFFERED"] = "1"
    for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID", "RMW_IMPLEMENTATION"):
        os.environ[k] = env[k]
    scene = make_scene(5, SceneConfig(num_frames=min(opt.node_frames, 600), num_queries=opt.node_queries,
                                      height=opt.image_size, width=opt.image_size, render=False))
    lifter_bin = Path(sys.executable).parent / "lifter"
    if not lifter_bin.exists():
        raise SeuratError(f"{lifter_bin} not found (is the package installed?)")
    log_path = workdir / "lifter.log"
    args = [str(lifter_bin), "--ros-args", "-p", f"checkpoint:={mut.checkpoint}", "-p", f"window:={opt.window}",
            "-p", f"stride:={max(1, opt.window // 2)}", "-p", f"support_grid:={opt.grid}",
            "-p", "qos_reliability:=reliable", "-p", "qos_depth:=100", "-p", "metric:=none",
            "-p", f"threads:={opt.threads}", "-p", f"iterations:={opt.iters or 0}"]
    with open(log_path, "wb") as fh:
        proc = subprocess.Popen(args, stdout=fh, stderr=subprocess.STDOUT, env=env)
    peak = math.nan
    try:
        res = _drive_node(scene, opt, proc, ma)
        peak = peak_rss_mb(proc.pid)
    finally:
        if proc.poll() is None:
            proc.send_signal(2)
            try:
                proc.wait(60)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(10)
    if res.get("error"):
        tail = log_path.read_text(errors="replace").strip().splitlines()[-3:]
        res["lifter_log_tail"] = tail
    res["lifter_peak_rss_mb"] = peak
    return res


def _drive_node(scene: Any, opt: PerfOptions, proc: subprocess.Popen, ma: Any) -> dict[str, Any]:
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CameraInfo, PointCloud2

    ctx = Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node(f"seurat_perf_{os.getpid()}", context=ctx)
    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    pubs = {"camera_info": node.create_publisher(CameraInfo, "camera_info", qos),
            "tracks": node.create_publisher(PointCloud2, "tracks", qos),
            "support_tracks": node.create_publisher(PointCloud2, "support_tracks", qos)}
    received: dict[int, float] = {}
    lock = threading.Lock()

    def on_ratios(msg: Any) -> None:
        now = time.time_ns()
        with lock:
            received.setdefault(ma.stamp_to_ns(msg.header.stamp), now)

    node.create_subscription(PointCloud2, "depth_ratios", on_ratios, qos)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    stop = threading.Event()

    def spin() -> None:
        while not stop.is_set() and ctx.ok():
            ex.spin_once(timeout_sec=0.02)

    th = threading.Thread(target=spin, daemon=True)
    th.start()
    fac = ma.rclpy_factory()
    sent: list[int] = []
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                return {"error": f"lifter exited with {proc.returncode} before connecting"}
            if all(p.get_subscription_count() > 0 for p in pubs.values()) and node.count_publishers("depth_ratios"):
                break
            time.sleep(0.05)
        else:
            return {"error": "lifter did not connect within 120 s"}
        time.sleep(0.5)
        period = 1.0 / 30.0
        t_next = time.monotonic()
        for i in range(opt.node_frames):
            t = i % scene.num_frames
            stamp = time.time_ns()
            header = fac.header(stamp, "camera_optical")
            for topic, msg in _frame_msgs(fac, ma, scene, t, header, loop=i // scene.num_frames):
                pubs[topic].publish(msg)
            sent.append(stamp)
            t_next += period
            time.sleep(max(0.0, t_next - time.monotonic()))
        # the last frames are final only at the end of the stream: wait for the output to settle
        t_end = time.monotonic() + 10.0
        last = -1
        while time.monotonic() < t_end:
            with lock:
                k = len(received)
            if k == last and k >= len(sent) - opt.window:
                break
            last = k
            time.sleep(1.0)
    finally:
        stop.set()
        th.join(5)
        ex.shutdown()
        node.destroy_node()
        ctx.try_shutdown()
    with lock:
        lat = [(received[s] - s) / 1e9 for s in sent if s in received]
    st = percentile_stats(lat)
    return {"frames_sent": len(sent), "frames_received": len(lat), "queries": opt.node_queries, "rate_hz": 30.0,
            "latency": st, "window_latency_floor_ms": _latency_floor_ms(opt.window, max(1, opt.window // 2), 30.0)}


def _latency_floor_ms(window: int, stride: int, rate: float) -> dict[str, float]:
    """Latency a frame waits for its deciding window (frames kS..kS+S-1 are final at frame kS+W-1):
    W-S frames for the last frame of a stride, W-1 for the first; their mean over a stride."""
    lo, hi = (window - stride) * 1e3 / rate, (window - 1) * 1e3 / rate
    return {"min": lo, "max": hi, "mean": (lo + hi) / 2}


def _frame_msgs(fac: Any, ma: Any, scene: Any, t: int, header: Any, loop: int = 0) -> list[tuple[str, Any]]:
    """camera_info, tracks, support_tracks of frame t (ids offset per loop so a looped scene starts new tracks)."""
    from seurat_ros.model.geometry import inside_image

    out = [("camera_info", ma.make_camera_info(fac, header, scene.K, scene.width, scene.height))]
    for topic, tr, off in (("tracks", scene.query, 0), ("support_tracks", scene.support, 0)):
        uv = tr.uv[t]
        keep = tr.alive[t] & inside_image(uv, scene.height, scene.width)
        ids = (tr.ids[keep].astype(np.int64) + loop * (int(tr.ids.max()) + 1 if tr.ids.size else 0)) % (1 << 32)
        out.append((topic, ma.make_tracks_cloud(fac, header, ids.astype(np.uint32), uv[keep], tr.vis[t][keep])))
    return out


# ============================================================================ memory
def memory_section(mut: ModelUnderTest, opt: PerfOptions, bar: Any = None) -> dict[str, Any]:
    """Feed a `LifterPipeline` (blocking, support from support_tracks, fast bfloat16 predictor)
    a looped synthetic stream of `mem_frames` frames; RSS at frame `mem_first` and at the end."""
    from seurat_ros.model.synth import SceneConfig, make_scene
    import seurat_ros.msg_adapters as ma
    from seurat_ros.lifter_factory import LifterFactory
    from seurat_ros.pipeline import LifterPipeline, PipelineConfig

    scene = make_scene(9, SceneConfig(num_frames=120, num_queries=opt.mem_queries, height=opt.image_size,
                                      width=opt.image_size, render=False))
    kind, dtype = variants(opt)[-1]
    pred = make_predictor(kind, mut.net, dtype, opt.iters, opt.chunk)
    lifter = LifterFactory(pred, _lifter_config(opt, "none"))()
    outputs = [0]

    def on_output(_out: Any, _fid: str) -> None:
        outputs[0] += 1

    pipe = LifterPipeline(lifter, PipelineConfig(window=opt.window, stride=max(1, opt.window // 2),
                                                 support_grid=opt.grid, blocking=True), on_output, lambda *_: None)
    fac = ma.ROSBAGS
    stamp0 = 1_700_000_000_000_000_000
    samples: list[tuple[int, float]] = []
    t0 = time.perf_counter()
    try:
        for i in range(opt.mem_frames):
            header = fac.header(stamp0 + i * 33_333_333, "camera_optical")
            for topic, msg in _frame_msgs(fac, ma, scene, i % scene.num_frames, header, loop=i // scene.num_frames):
                pipe.on_message(topic, msg)
            if (i + 1) in (opt.mem_first, opt.mem_frames) or (i + 1) % 100 == 0:
                samples.append((i + 1, rss_mb()))
            if bar is not None and (i + 1) % 50 == 0:
                bar.set_postfix_str(f"memory frame {i + 1}/{opt.mem_frames}, RSS {rss_mb():.0f} MiB")
    finally:
        pipe.close(flush=True)
    seconds = time.perf_counter() - t0
    at = dict(samples)
    first, last = at[opt.mem_first], at[opt.mem_frames]
    return {"frames": opt.mem_frames, "queries": opt.mem_queries, "predictor": kind, "dtype": dtype,
            "rss_mb_at": {str(k): v for k, v in samples}, "rss_first_mb": first, "rss_last_mb": last,
            "growth": (last - first) / first, "frames_out": outputs[0], "seconds": seconds,
            "fps": opt.mem_frames / seconds, "peak_rss_mb": peak_rss_mb()}


def _memory_child(opt: PerfOptions, checkpoint: str, conn: Any) -> None:
    import torch

    try:
        torch.set_num_threads(opt.threads)
        from seurat_ros.model.network import load_model

        net, cfg = load_model(checkpoint)
        conn.send(("ok", memory_section(ModelUnderTest(net, cfg, "child", Path(checkpoint)), opt)))
    except BaseException as exc:  # noqa: BLE001 - reported by the parent
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
    finally:
        conn.close()


def memory_in_child(mut: ModelUnderTest, opt: PerfOptions) -> dict[str, Any]:
    """`memory_section` in a fresh (spawned) process, so the RSS is the pipeline's alone and not
    that of the earlier sections' big windows and matmuls."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe(duplex=False)
    p = ctx.Process(target=_memory_child, args=(opt, str(mut.checkpoint), child), daemon=True)
    p.start()
    child.close()
    try:
        status, payload = parent.recv()
    except EOFError:
        status, payload = "error", "the memory process died without a result"
    p.join(60)
    if status != "ok":
        raise SeuratError(f"memory: {payload}")
    return payload


# ============================================================================ targets and the table
@dataclass
class Target:
    name: str
    value: float | None
    limit: float
    better: str                 # "<=" or ">=" or "<"
    passed: bool | None = None

    def evaluate(self) -> "Target":
        v = self.value
        if v is None or not math.isfinite(v):
            self.passed = None
        elif self.better == "<=":
            self.passed = v <= self.limit
        elif self.better == "<":
            self.passed = v < self.limit
        else:
            self.passed = v >= self.limit
        return self


def _best(rows: Iterable[dict[str, Any]], key: str, pick: Callable[..., Any], **where: Any) -> dict[str, Any] | None:
    sel = [r for r in rows if all(r.get(k) == v for k, v in where.items())]
    return pick(sel, key=lambda r: r[key]) if sel else None


#: (queries, per-window latency limit in ms) of the issue's targets
LATENCY_LIMITS_MS: tuple[tuple[int, float], ...] = ((1000, 133.0), (10000, 1000.0))


def targets(res: dict[str, Any]) -> list[Target]:
    """The issue's targets, evaluated on the best configuration measured."""
    out: list[Target] = []
    lat = res.get("latency", {}).get("rows", [])
    paper = res.get("latency", {}).get("paper_grid_rows", [])
    for n, limit in LATENCY_LIMITS_MS:
        r = _best(lat, "median_ms", min, queries=n)
        out.append(Target(f"window latency, {n} queries (median ms, best: {r['predictor']} {r['dtype']})" if r
                          else f"window latency, {n} queries (median ms)", r["median_ms"] if r else None, limit, "<="))
    eff = res.get("flops", {}).get("efficiency", [])
    node = res.get("machine", {}).get("node_default")
    if node:
        r = _best(eff, "fraction_of_matmul", max, dtype=node["dtype"], predictor=node["predictor"])
        if r is not None:
            out.append(Target(f"node default (precision auto = {node['predictor']} {node['dtype']}): fraction of its "
                              f"dtype's matmul ceiling, 1000 queries", r["fraction_of_matmul"], 0.30, ">="))
        r = _best(lat, "median_ms", min, queries=1000, dtype=node["dtype"], predictor=node["predictor"])
        if r is not None:
            out.append(Target(f"node default ({node['predictor']} {node['dtype']}): window latency, 1000 queries "
                              f"(median ms)", r["median_ms"], 133.0, "<="))
        for n, limit in LATENCY_LIMITS_MS:
            r = _best(paper, "median_ms", min, queries=n)
            if r is not None:
                out.append(Target(f"node default at the paper's {math.isqrt(r['support'])}^2 grid: window latency, {n} "
                                  f"queries (median ms)", r["median_ms"], limit, "<="))
    for dtype in DTYPES:
        r = _best(eff, "fraction_of_matmul", max, dtype=dtype)
        if r is not None:
            out.append(Target(f"fraction of the {dtype} matmul ceiling, 1000 queries (best: {r['predictor']})",
                              r["fraction_of_matmul"], 0.30, ">="))
    rep = res.get("replay", {}).get("rows", [])
    r = _best(rep, "fps", max, input="support_tracks")
    out.append(Target(f"replay frames/s, 1000 queries, /support_tracks (best: {r['predictor']} {r['dtype']})" if r
                      else "replay frames/s, /support_tracks", r["fps"] if r else None, 30.0, ">="))
    r = _best(rep, "fps", max, input="image (LK)")
    out.append(Target(f"replay frames/s, 1000 queries, LK on /image ({r['predictor']} {r['dtype']})" if r
                      else "replay frames/s, LK on /image", r["fps"] if r else None, 30.0, ">="))
    mem = res.get("memory", {})
    out.append(Target(f"RSS growth frame {res.get('options', {}).get('mem_first', '?')} -> "
                      f"{res.get('options', {}).get('mem_frames', '?')}", mem.get("growth"), 0.05, "<"))
    return [t.evaluate() for t in out]


def _fmt(v: Any, spec: str = ".1f") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return format(v, spec)


def format_table(res: dict[str, Any]) -> str:
    """The human-readable report of a result dict."""
    L: list[str] = []
    m = res.get("machine", {})
    L.append(f"seurat perf  {m.get('cpu', '?')}  torch {m.get('torch', '?')}  threads {m.get('torch_threads')}  "
             f"load {m.get('load_average_start')} -> {m.get('load_average_end')}  model: {res.get('model', {}).get('source')}")
    if "avx512_bf16" in m:
        nd = m.get("node_default") or {}
        L.append(f"  CPU: AMX-BF16 {'yes' if m.get('amx_bf16') else 'no'}, AVX512-BF16 "
                 f"{'yes' if m.get('avx512_bf16') else 'no'}, AVX512F {'yes' if m.get('avx512f') else 'no'}; "
                 f"the node's precision:=auto runs {nd.get('predictor')} {nd.get('dtype')} here")
    lat = res.get("latency")
    if lat:
        L.append("")
        L.append(f"per-window latency (W={res['options']['window']}, support {res['options']['grid']}^2, "
                 f"{lat['iters']} iteration{'s' if lat['iters'] != 1 else ''})")
        L.append(f"  {'predictor':<9} {'dtype':<9} {'N':>6} {'median ms':>10} {'p90 ms':>9} {'fit ms':>9} {'runs':>5}")

        def row_line(r: dict[str, Any]) -> str:
            return (f"  {r['predictor']:<9} {r['dtype']:<9} {r['queries']:>6} {_fmt(r['median_ms']):>10} "
                    f"{_fmt(r['p90_ms']):>9} {_fmt(r['fit_ms']):>9} {r['n']:>5}")
        L.extend(row_line(r) for r in lat["rows"])
        if lat.get("paper_grid_rows"):
            L.append(f"  the node's default configuration at the paper's {lat['paper_grid']}^2 grid "
                     f"({lat['paper_grid'] ** 2} supporting tracks):")
            L.extend(row_line(r) for r in lat["paper_grid_rows"])
        for k, f in lat["fit"].items():
            L.append(f"  fit {k:<18} fixed {_fmt(f['fixed_ms'])} ms + {_fmt(f['per_query_us'], '.2f')} us/query")
        for d, s in lat.get("support_only", {}).items():
            L.append(f"  supporting branch alone (fast path, {d}): {_fmt(s['median_ms'])} ms")
    fl = res.get("flops")
    if fl:
        L.append("")
        L.append(f"FLOPs of one window (N={fl['queries']}, M={fl['support']}, W={fl['window']}, {fl['iters']} iteration{'s' if fl['iters'] != 1 else ''})")
        for p, d in fl["paths"].items():
            rel = d["relative_difference"]
            L.append(f"  {p:<8} analytic {_fmt(d['analytic_gflop'], '.2f')} GFLOP, FlopCounterMode "
                     f"{_fmt(d['counted_gflop'], '.2f')} GFLOP (diff {_fmt(None if rel is None else 100 * rel, '.2f')} %)")
        L.append(f"  fast path: fixed {_fmt(fl['fast_fixed_gflop'], '.2f')} GFLOP + {_fmt(fl['fast_per_query_mflop'], '.2f')} MFLOP/query")
        for d, c in fl["matmul"].items():
            L.append(f"  matmul {c['size']}^3 {d:<9} {_fmt(c['gflops'])} GFLOP/s")
        L.append("  (the windows below timed round-robin with the matmuls above)")
        for e in fl["efficiency"]:
            L.append(f"  {e['predictor']:<8} {e['dtype']:<9} {_fmt(e.get('median_ms'))} ms, {_fmt(e['executed_gflop'], '.2f')} GFLOP in the window: "
                     f"{_fmt(e['gflops'])} GFLOP/s = {_fmt(None if e['fraction_of_matmul'] is None else 100 * e['fraction_of_matmul'])} % of matmul")
    sp = res.get("speedups")
    if sp:
        L.append("")
        L.append(f"speed-ups one at a time (N={sp['queries']}, M={sp['support']}): median ms, speed-up vs baseline "
                 f"(measured / predicted by matmul FLOPs{' at each dtype' + chr(39) + 's matmul ceiling' if sp.get('ceilings_used') else ''}), "
                 f"max |log-ratio diff| vs baseline")
        for r in sp["rows"]:
            L.append(f"  {r['step']:<52} {_fmt(r['median_ms']):>8} ms  x{_fmt(r['speedup_vs_baseline'], '.2f')} "
                     f"/ x{_fmt(r['flop_predicted_speedup'], '.2f')}  diff {_fmt(r['max_abs_diff_vs_baseline'], '.3g')}")
    rp = res.get("replay")
    if rp:
        L.append("")
        L.append(f"seurat replay, {rp['bag_frames']} frames at 30 Hz, {rp['image_size']}px")
        for r in rp["rows"]:
            L.append(f"  {r['input']:<15} {r['predictor']:<8} {r['dtype']:<9} N={r['queries']:<5} "
                     f"{_fmt(r['fps']):>7} frames/s ({r['frames_out']} frames in {_fmt(r['seconds'], '.2f')} s, "
                     f"support from {r['support_source']})")
    nd = res.get("node")
    if nd:
        L.append("")
        if nd.get("error"):
            L.append(f"lifter node over DDS: error: {nd['error']}")
        else:
            s = nd["latency"]
            L.append(f"lifter node over DDS, {nd['queries']} queries at 30 Hz: stamp-to-receipt median "
                     f"{_fmt(s['median_ms'])} ms, p90 {_fmt(s['p90_ms'])} ms, max {_fmt(s['max_ms'])} ms "
                     f"({nd['frames_received']}/{nd['frames_sent']} frames; waiting for the window alone: "
                     f"{_fmt(nd['window_latency_floor_ms']['min'])}..{_fmt(nd['window_latency_floor_ms']['max'])} ms; lifter peak RSS {_fmt(nd['lifter_peak_rss_mb'], '.0f')} MiB)")
    mem = res.get("memory")
    if mem:
        L.append("")
        L.append(f"memory: RSS {_fmt(mem['rss_first_mb'], '.0f')} MiB at frame {res['options']['mem_first']} -> "
                 f"{_fmt(mem['rss_last_mb'], '.0f')} MiB at frame {mem['frames']} ({_fmt(100 * mem['growth'], '+.2f')} %), "
                 f"{_fmt(mem['fps'])} frames/s, peak RSS of the pipeline process {_fmt(mem['peak_rss_mb'], '.0f')} MiB")
    for name, err in res.get("errors", {}).items():
        L.append(f"{name}: error: {err}")
    L.append("")
    L.append("targets")
    for t in res.get("targets", []):
        mark = "PASS" if t["passed"] else ("FAIL" if t["passed"] is False else "n/a ")
        L.append(f"  [{mark}] {t['name']}: {_fmt(t['value'], '.3g')} (target {t['better']} {t['limit']:g})")
    return "\n".join(L)


# ============================================================================ the run
def run_perf(opt: PerfOptions) -> dict[str, Any]:
    """Every requested section; a failing section is recorded under "errors" and the rest go on."""
    import torch
    from tqdm import tqdm

    opt.validate()
    torch.set_num_threads(opt.threads)
    res: dict[str, Any] = {"options": asdict(opt), "machine": machine_info(opt.threads), "errors": {}}
    tmp = tempfile.TemporaryDirectory(prefix="seurat_perf_") if opt.workdir is None else None
    workdir = Path(opt.workdir) if opt.workdir is not None else Path(tmp.name)
    workdir.mkdir(parents=True, exist_ok=True)
    try:
        mut = load_model_under_test(opt.checkpoint, workdir)
        res["model"] = {"source": mut.source, "config": mut.cfg.to_dict(),
                        "parameters": sum(p.numel() for p in mut.net.parameters())}
        steps = {"latency": len(opt.queries) * len(variants(opt))}
        total = sum(steps.get(s, 1) for s in opt.sections)
        with tqdm(total=total, desc="perf", unit="step", disable=not opt.progress, file=sys.stderr) as bar:
            for sec in SECTIONS:
                if sec not in opt.sections:
                    continue
                t0 = time.perf_counter()
                try:
                    if sec == "latency":
                        res["latency"] = latency_section(mut, opt, bar)
                    elif sec == "flops":
                        res["flops"] = flops_section(mut, opt)
                    elif sec == "speedups":
                        ceil = {d: c["gflops"] for d, c in res.get("flops", {}).get("matmul", {}).items()}
                        res["speedups"] = speedups_section(mut, opt, ceil or None)
                    elif sec == "replay":
                        res["replay"] = replay_section(mut, opt, workdir, bar)
                    elif sec == "node":
                        res["node"] = node_section(mut, opt, workdir)
                        if res["node"].get("error"):
                            res["errors"]["node"] = res["node"]["error"]
                    elif sec == "memory":
                        res["memory"] = memory_in_child(mut, opt)
                except SeuratError as exc:
                    res["errors"][sec] = str(exc)
                except Exception as exc:  # noqa: BLE001 - one broken section must not lose the others
                    res["errors"][sec] = f"{type(exc).__name__}: {exc}"
                res.setdefault("section_seconds", {})[sec] = time.perf_counter() - t0
                res.setdefault("peak_rss_mb_after", {})[sec] = peak_rss_mb()
                if sec != "latency":
                    bar.update(1)
    finally:
        if tmp is not None:
            tmp.cleanup()
    res["machine"]["load_average_end"] = load_average()
    res["targets"] = [asdict(t) for t in targets(res)]
    return res
