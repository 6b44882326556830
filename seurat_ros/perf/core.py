"""`seurat perf`'s options (`PerfOptions`), the model under test, timing and statistics helpers.
"""
from __future__ import annotations

import math
import os
import platform
import resource
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from seurat_ros.config import DEFAULTS, PARAMS
from seurat_ros.errors import SeuratError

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


def perf_intrinsics(height: int, width: int) -> np.ndarray:
    """The intrinsics (3, 3) the latency rows pass with their windows, as the node passes its
    camera's: focal length the image's longer side (a 53 degree field of view), centred."""
    f = float(max(height, width))
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def still_camera_window(n: int, m: int, w: int, height: int, width: int, seed: int = 0
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A still camera's window: the supporting tracks of `synthetic_window` held at their first
    position with 0.6 px of jitter, its queries on things that move in front of the camera (their
    walk plus 1.5 px a frame), so that the node's `background_reference` decodes its still
    supports, every query (none moves as the background does) and every query occluded in some
    frame held still, as extra queries: its most expensive window."""
    q_uv, q_vis, s_uv, s_vis = synthetic_window(n, m, w, height, width, seed)
    rng = np.random.default_rng(seed + 1)
    s_still = (s_uv[:, :1] + rng.normal(0.0, 0.6, s_uv.shape)).astype(np.float32)
    q_moving = (q_uv + 1.5 * np.arange(w, dtype=np.float32)[None, :, None]).astype(np.float32)
    return q_moving, q_vis, s_still, np.ones_like(s_vis)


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


def make_predictor(kind: str, net: Any, dtype: str, iters: int | None, chunk: int,
                   background_reference: bool = DEFAULTS.background_reference) -> Any:
    """The predictor of a latency row, with the node's `background_reference`: on the windows of
    `synthetic_window`, which no still or turning camera made, it costs its two tests (the
    rotation fit of the last frame with the intrinsics `perf_intrinsics`: ~1 ms), not its extra
    queries."""
    from seurat_ros.model.lifting.predictor import WindowPredictor

    bf16 = dtype == "bfloat16"
    kw = {"background_reference": background_reference}
    if kind == "shipped":
        return WindowPredictor(net, device="cpu", bf16=bf16, iters=iters, fast=False, **kw)
    if kind == "fast":
        return WindowPredictor(net, device="cpu", bf16=bf16, iters=iters, chunk=chunk, **kw)
    if kind == "fast_pure":
        if not bf16:
            raise SeuratError("fast_pure runs in bfloat16 only")
        return WindowPredictor(net, device="cpu", iters=iters, chunk=chunk, pure_bf16=True, **kw)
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
