"""The network behind the lifting core: `Predictor` (the protocol) and `WindowPredictor`
(torch in, numpy out), its `Precision`, and the process-wide allocator tuning that entry points
(the node, `seurat replay`, `seurat perf`, `seurat bench`) apply with `keep_freed_memory()`.

Shapes: N query tracks, M supporting tracks, W window length.
"""
from __future__ import annotations

import enum
from typing import Protocol

import numpy as np


class Predictor(Protocol):
    def predict(self, q_uv: np.ndarray, q_vis: np.ndarray, s_uv: np.ndarray, s_vis: np.ndarray,
                height: int, width: int) -> np.ndarray: ...


#: glibc mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
_MALLOC_KEPT: bool | None = None


def keep_freed_memory() -> bool:
    """Let glibc's malloc keep freed memory for reuse instead of handing it back to the kernel.

    A window allocates hundreds of activation tensors of 0.1-4 MB. With glibc's defaults most
    of them are mapped fresh from the kernel (or the heap top is trimmed after they are freed),
    so every window touches new pages: ~29 000 minor page faults per 1000-query window at 3
    iterations, ~90 ms of a ~410 ms window on a 2-core VM. With the trim threshold raised and
    the mmap threshold at glibc's maximum (32 MiB), later windows reuse the same pages (a few
    dozen page faults, 10-25 % faster there, peak RSS 5-20 MiB higher; docs/perf.md). Process-wide and idempotent;
    the same effect as MALLOC_TRIM_THRESHOLD_ / MALLOC_MMAP_THRESHOLD_ in the environment.
    False where the C library is not glibc (nothing is changed).
    """
    global _MALLOC_KEPT
    if _MALLOC_KEPT is None:
        try:
            import ctypes
            import ctypes.util

            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
            mallopt = libc.mallopt
            mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
            _MALLOC_KEPT = bool(mallopt(_M_TRIM_THRESHOLD, 2**31 - 1)) and bool(mallopt(_M_MMAP_THRESHOLD, 32 << 20))
        except (OSError, AttributeError):
            _MALLOC_KEPT = False
    return _MALLOC_KEPT


def cpu_has_fast_bf16() -> bool:
    """True when this CPU multiplies bfloat16 natively (AMX or AVX512-BF16; Linux cpuinfo flags)."""
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            flags = f.read()
    except OSError:
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


class Precision(enum.StrEnum):
    """How `WindowPredictor` runs the network. String-valued: "fp32" == Precision.FP32, so the
    names of parameters and options work as they are."""

    FP32 = "fp32"                   # float32 weights and activations
    BF16 = "bf16"                   # float32 weights, bfloat16 autocast
    BF16_WEIGHTS = "bf16_weights"   # a bfloat16 copy of the weights, no autocast (fastest with AMX); fast path only
    AUTO = "auto"                   # `resolve_precision`: BF16_WEIGHTS where the CPU multiplies bfloat16 natively, else FP32

    @classmethod
    def parse(cls, precision: "str | Precision") -> "Precision":
        """A name ("fp32", "bf16", "bf16_weights", "auto") or member -> the member; ValueError otherwise."""
        try:
            return cls(precision)
        except ValueError:
            raise ValueError(f"precision {precision!r} is not one of {', '.join(p.value for p in cls)}") from None


def resolve_precision(precision: "str | Precision", device: str = "cpu") -> Precision:
    """AUTO -> bfloat16 weights on a CPU with native bfloat16 (fastest; docs/perf.md), float32
    otherwise (CUDA included); any other name is checked and returned as its member."""
    p = Precision.parse(precision)
    if p is Precision.AUTO:
        return Precision.BF16_WEIGHTS if str(device).startswith("cpu") and cpu_has_fast_bf16() else Precision.FP32
    return p


class WindowPredictor:
    """Runs a `SeuratNet` on one window: numpy in, (N, W) float32 log ratios to frame 0 out.

    Queries are independent in the network, so they are split in chunks of `chunk` that share
    the window's supporting tracks (bounded memory for many queries). With `fast` (default) and
    a two-branch model, the supporting branch runs once per window (`SeuratNet.encode_support`,
    its last layer and the position heads skipped) and the query chunks read its cached
    cross-attention keys/values (`SeuratNet.decode_queries`; the same numbers as
    `SeuratNet.forward`), with the CPU kernel fusion of `seurat_ros.model.network_blocks` on the
    CPU; `fast=False` runs the plain forward per chunk. `precision` (a `Precision` or its name):
    "fp32", "bf16" (bfloat16 autocast) or "bf16_weights" (a bfloat16 copy of the weights
    without autocast; the fast path only, else float32); "auto" is resolved here
    (`resolve_precision`). `bf16=True` / `pure_bf16=True` are the older spellings of "bf16" /
    "bf16_weights". `symmetric` also runs the time-reversed window and averages the two
    estimates for the queries visible at both ends of the window (test-time augmentation; up to
    twice the cost): a bias towards one direction of depth change cancels. `still_reference`
    (default: as the checkpoint was trained, `ModelConfig.still_reference`) subtracts the model's
    output for the same window with every track held at its frame-0 position
    (`SeuratNet.encode_support(still=True)`): where nothing moves, no depth change (twice the
    cost, in one batch).
    Non-finite outputs are replaced by 0 (no depth change) and counted in `nonfinite`.
    The predictor changes no process-wide state: entry points call `keep_freed_memory()`.
    """

    #: the precisions a predictor runs (besides "auto", which resolves to one of them)
    PRECISIONS = tuple(p.value for p in Precision if p is not Precision.AUTO)

    def __init__(self, net, device: str = "cpu", bf16: bool = False, iters: int | None = None,
                 chunk: int = 4096, fast: bool = True, pure_bf16: bool = False,
                 precision: "str | Precision | None" = None, symmetric: bool = False,
                 still_reference: bool | None = None):
        import torch

        if int(chunk) < 1:
            raise ValueError(f"chunk={chunk} must be >= 1")
        if precision is None:
            precision = Precision.BF16_WEIGHTS if pure_bf16 else (Precision.BF16 if bf16 else Precision.FP32)
        precision = resolve_precision(precision, device)
        self.symmetric = bool(symmetric)
        self.fast = bool(fast) and bool(getattr(net.cfg, "two_branch", False))
        if precision is Precision.BF16_WEIGHTS and not self.fast:
            precision = Precision.FP32  # the plain forward keeps float32 weights
        if precision is Precision.BF16_WEIGHTS:
            import copy

            net = copy.deepcopy(net).to(torch.bfloat16).eval()
        self.precision: Precision = precision
        self.net = net
        self.set_still_reference(still_reference)
        self.device = torch.device(device)
        #: the fused CPU kernels of the fast path (they apply to float32 only)
        self.fused = self.fast and self.device.type == "cpu"
        self.iters = iters
        self.chunk = int(chunk)
        self.nonfinite = 0
        self.calls = 0

    def set_still_reference(self, still_reference: bool | None) -> None:
        """Subtract the model's output for the window held still; None: as the checkpoint was trained."""
        #: whether windows run with the held-still reference
        self.still_reference = (bool(getattr(self.net.cfg, "still_reference", False)) if still_reference is None
                                else bool(still_reference))

    @property
    def bf16(self) -> bool:
        """bfloat16 autocast (precision "bf16")."""
        return self.precision is Precision.BF16

    @property
    def pure_bf16(self) -> bool:
        """bfloat16 weights (precision "bf16_weights")."""
        return self.precision is Precision.BF16_WEIGHTS

    @classmethod
    def from_checkpoint(cls, path=None, device: str = "cpu", precision: "str | Precision" = Precision.FP32,
                        **kw) -> "WindowPredictor":
        """The predictor of checkpoint `path` (None: the shipped weights); precision as in the constructor."""
        from seurat_ros.model.network import load_model

        net, _cfg = load_model(path, device=device)
        if kw.get("bf16") or kw.get("pure_bf16"):  # the older spellings
            return cls(net, device=device, **kw)
        return cls(net, device=device, precision=precision, **kw)

    def predict(self, q_uv: np.ndarray, q_vis: np.ndarray, s_uv: np.ndarray, s_vis: np.ndarray,
                height: int, width: int) -> np.ndarray:
        """q_uv (N, W, 2), q_vis (N, W), s_uv (M, W, 2), s_vis (M, W) -> (N, W) float32 log ratios."""
        q_uv = np.ascontiguousarray(q_uv, dtype=np.float32)
        s_uv = np.ascontiguousarray(s_uv, dtype=np.float32)
        if q_uv.ndim != 3 or q_uv.shape[-1] != 2:
            raise ValueError(f"q_uv must be (N, W, 2), got {q_uv.shape}")
        n, w, _ = q_uv.shape
        if s_uv.ndim != 3 or s_uv.shape[1:] != (w, 2):
            raise ValueError(f"s_uv must be (M, {w}, 2), got {s_uv.shape}")
        q_vis = np.ascontiguousarray(q_vis, dtype=bool)
        s_vis = np.ascontiguousarray(s_vis, dtype=bool)
        if q_vis.shape != (n, w) or s_vis.shape != s_uv.shape[:2]:
            raise ValueError(f"q_vis {q_vis.shape} / s_vis {s_vis.shape} do not match the positions")
        if n == 0:
            return np.zeros((0, w), np.float32)
        self.calls += 1
        out = self._predict(q_uv, q_vis, s_uv, s_vis, height, width)
        if self.symmetric:
            # the reversed window's log ratios r'_k = log d(W-1-k) / d(W-1), so that
            # log d(t) / d(0) = r'_{W-1-t} - r'_{W-1}
            # only for queries visible at both ends of the window: the reversed window's reference
            # frame is the last one, meaningless for a track that is occluded or gone there
            both = q_vis[:, 0] & q_vis[:, -1]
            if both.any():
                flip = lambda a: np.ascontiguousarray(a[:, ::-1])  # noqa: E731 - reverse the W axis
                rev = self._predict(flip(q_uv[both]), flip(q_vis[both]), flip(s_uv), flip(s_vis),
                                    height, width)[:, ::-1]
                out[both] = 0.5 * (out[both] + (rev - rev[:, :1]))
        return (out - out[:, :1]).astype(np.float32)

    def _predict(self, q_uv: np.ndarray, q_vis: np.ndarray, s_uv: np.ndarray, s_vis: np.ndarray,
                 height: int, width: int) -> np.ndarray:
        import torch

        n, w, _ = q_uv.shape
        dev = self.device
        s_uv_t = torch.from_numpy(s_uv)[None].to(dev)                       # (1, M, W, 2)
        s_vis_t = torch.from_numpy(s_vis)[None].to(dev)                     # (1, M, W)
        hw = torch.tensor([[float(height), float(width)]], device=dev)       # (1, 2)
        out = np.empty((n, w), np.float32)
        with torch.inference_mode(), torch.autocast(dev.type, dtype=torch.bfloat16, enabled=self.bf16):
            still = self.still_reference
            cache = (self.net.encode_support(s_uv_t, s_vis_t, hw, self.iters, fused=self.fused, still=still)
                     if self.fast else None)
            for lo in range(0, n, self.chunk):
                hi = min(n, lo + self.chunk)
                qu = torch.from_numpy(q_uv[lo:hi])[None].to(dev)            # (1, n', W, 2)
                qv = torch.from_numpy(q_vis[lo:hi])[None].to(dev)           # (1, n', W)
                if cache is not None:
                    lr = self.net.decode_queries(cache, qu, qv)["q_log_ratio"]
                else:
                    lr = self.net(qu, qv, s_uv_t, s_vis_t, hw, iters=self.iters, still=still)["q_log_ratio"]
                out[lo:hi] = lr[0].float().cpu().numpy()
        bad = ~np.isfinite(out)
        if bad.any():
            self.nonfinite += int(bad.sum())
            out[bad] = 0.0
        return out - out[:, :1]
