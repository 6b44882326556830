"""The network behind the lifting core: `Predictor` (the protocol) and `WindowPredictor`
(torch in, numpy out), its `Precision`, and the process-wide allocator tuning that entry points
(the node, `seurat replay`, `seurat perf`, `seurat bench`) apply with `keep_freed_memory()`.

Shapes: N query tracks, M supporting tracks, W window length.
"""
from __future__ import annotations

import enum
from typing import Protocol

import numpy as np

from seurat_ros.model.lifting.rotation import check_intrinsics, rotation_background


class Predictor(Protocol):
    """(N, W) log depth ratios to frame 0 of a window of N query and M supporting tracks; K (3, 3),
    the camera's intrinsics where the caller has them (None: unknown; only the geometric tests of
    the background read them, the network never does)."""

    def predict(self, q_uv: np.ndarray, q_vis: np.ndarray, s_uv: np.ndarray, s_vis: np.ndarray,
                height: int, width: int, K: np.ndarray | None = None) -> np.ndarray: ...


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


#: `background_reference`: a window is a still camera's when the camera's image motion
#: (`camera_flow`, the robust affine fit to the supporting tracks) moves the supports visible in
#: every frame (the BACKGROUND_FLOW_QUANTILE of them: `camera_motion`) by no more than
#: BACKGROUND_FLOW of the image's longer side, or BACKGROUND_FLOW_PX pixels if that is more (the
#: fit's own noise), in any frame (a still camera: ~0.1-0.5 %, a shaking one 2-10 %, on the
#: bench), and at least BACKGROUND_FRACTION of the supports visible in every frame are still:
#: within BACKGROUND_STILL_PX pixels of their frame-0 position in every frame (a few times the
#: jitter of a good tracker, ~0.6 px), or BACKGROUND_STILL_SIGMA times the window's measured jitter
#: if that is more (`still_tracks`; a noisy tracker's jitter reaches 1-1.5 px). The reference needs
#: at least BACKGROUND_MIN still supports, decodes at most BACKGROUND_MAX of them (evenly spaced in
#: the grid's order) and gives each query visible throughout the median log ratios of its
#: BACKGROUND_NEIGHBOURS nearest still supports (by position in the window's first frame).
BACKGROUND_FLOW, BACKGROUND_FLOW_PX, BACKGROUND_FLOW_QUANTILE = 0.01, 2.0, 0.9
BACKGROUND_FRACTION, BACKGROUND_STILL_PX = 0.4, 3.0
BACKGROUND_MIN, BACKGROUND_MAX, BACKGROUND_NEIGHBOURS, BACKGROUND_STILL_SIGMA = 16, 128, 8, 4.0
#: `background_queries`: the frames of the window in which a query must be seen to be tested
BACKGROUND_QUERY_SEEN = 2


def camera_motion(s_uv: np.ndarray, s_vis: np.ndarray, height: int, width: int, at: np.ndarray) -> float:
    """How far (px) the camera's image motion (`camera_flow`, fitted to every support of the
    window: s_uv (M, W, 2) px, s_vis (M, W)) takes the tracks `at` (M,) bool over the window: the
    BACKGROUND_FLOW_QUANTILE of their largest displacement from their frame-0 position. Measured
    where the tracks are, not extrapolated to the image's corners, where a fit to supports that
    cover part of the image (the rest hidden by what moves in front) is least sure."""
    import torch

    from seurat_ros.model.network_features import apply_affine, camera_flow, normalise_positions

    if not at.any():
        return float("inf")
    hw = torch.tensor([[float(height), float(width)]])
    p = normalise_positions(torch.from_numpy(np.ascontiguousarray(s_uv, np.float32))[None], hw)   # (1, M, W, 2)
    a = camera_flow(p, torch.from_numpy(np.ascontiguousarray(s_vis, bool))[None])                  # (1, W, 3, 2)
    p0 = p[0, torch.from_numpy(np.asarray(at, bool)), 0]                                         # (K, 2)
    x0 = torch.cat([p0, torch.ones(p0.shape[0], 1)], dim=-1)[None]                               # (1, K, 3)
    moved = (apply_affine(x0, a)[0] - p0).norm(dim=-1).amax(dim=0)                               # (K,)
    return float(torch.quantile(moved, BACKGROUND_FLOW_QUANTILE)) * float(max(height, width))


def jitter_px(uv: np.ndarray) -> float:
    """A robust estimate of the per-frame position noise (px, per coordinate) of tracks uv (M, W, 2)
    from their second differences, less the frame's median over the tracks (a shaking camera's,
    common to all): white noise of sigma s gives second differences of sigma s * sqrt(6), smooth
    motion almost none, and the median ignores the few tracks that jump."""
    if uv.shape[0] == 0 or uv.shape[1] < 3:
        return 0.0
    d2 = uv[:, 2:] - 2.0 * uv[:, 1:-1] + uv[:, :-2]                                 # (M, W-2, 2)
    d2 = d2 - np.median(d2, axis=0, keepdims=True)
    return float(1.4826 * np.median(np.abs(d2)) / np.sqrt(6.0))


def still_limit(uv: np.ndarray) -> float:
    """How far (px) a background track of uv (K, W, 2) may stray from where the background takes
    it: BACKGROUND_STILL_PX, or BACKGROUND_STILL_SIGMA times their jitter (`jitter_px`) if more."""
    return max(BACKGROUND_STILL_PX, BACKGROUND_STILL_SIGMA * jitter_px(uv))


def seen_throughout(uv: np.ndarray, vis: np.ndarray) -> np.ndarray:
    """(M,) bool: the tracks uv (M, W, 2), vis (M, W) visible in every frame, at finite positions."""
    return vis.all(axis=1) & np.isfinite(uv).all(axis=(1, 2))


def evenly_spaced(idx: np.ndarray, most: int = BACKGROUND_MAX) -> np.ndarray:
    """At most `most` of the indices idx (K,), evenly spaced in their order."""
    if idx.size <= most:
        return idx
    return idx[np.linspace(0, idx.size - 1, most).round().astype(np.int64)]


def still_tracks(s_uv: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """(M,) bool: the tracks s_uv (M, W, 2) px that stay within `still_limit` of the tracks `seen`
    (M,) of their frame-0 position in every frame: a noisy tracker's still points."""
    return np.abs(s_uv - s_uv[:, :1]).max(axis=(1, 2)) <= still_limit(s_uv[seen])   # Chebyshev, px


def still_background(s_uv: np.ndarray, s_vis: np.ndarray, height: int, width: int) -> np.ndarray | None:
    """Indices of a window's still supporting tracks, s_uv (M, W, 2) px, s_vis (M, W), when the
    window is a still camera's (see `BACKGROUND_FLOW`), else None. At most `BACKGROUND_MAX`,
    evenly spaced."""
    seen = s_vis.all(axis=1)                                                    # (M,)
    still = np.flatnonzero(seen & still_tracks(s_uv, seen))
    if still.size < max(BACKGROUND_MIN, BACKGROUND_FRACTION * seen.sum()):
        return None
    if camera_motion(s_uv, s_vis, height, width, seen) > max(BACKGROUND_FLOW * max(height, width), BACKGROUND_FLOW_PX):
        return None
    return evenly_spaced(still)


#: `background_reference` under a camera that turns: where one homography maps the supports seen in
#: every frame of the window from frame 0 (BACKGROUND_FRACTION of them, within the still-track limit
#: of `still_tracks` in every frame) and, scaled to determinant 1, has eigenvalues of modulus within
#: BACKGROUND_HOMOGRAPHY_TOL of 1 in every frame, those supports' depth ratios are geometry:
#: z_t / z_0 = (H_t [u_0, 1])_3. A rotation (H = K R K^-1) gives eigenvalues of modulus 1; a
#: translation t seen on a plane at distance d adds about |t| / d, which is also the error it
#: leaves in those ratios: the tolerance bounds it at ~1 %, about the model's own error there.
BACKGROUND_HOMOGRAPHY_TOL = 0.01
#: RANSAC iterations of each homography: enough to find a BACKGROUND_FRACTION inlier set with
#: 99.5 % confidence (log 0.005 / log(1 - 0.4^4) = 204), and a bound on a rejected window's cost
BACKGROUND_RANSAC_ITERS = 256


def fit_homography(p0: np.ndarray, p1: np.ndarray, robust: bool = True) -> np.ndarray | None:
    """The homography (3, 3) taking points p0 (K, 2) to p1 (K, 2) px (robust: RANSAC, then least
    squares on its inliers; else least squares on all), scaled to determinant 1; None if there is
    none with a positive determinant."""
    import cv2

    p0, p1 = np.ascontiguousarray(p0, np.float64), np.ascontiguousarray(p1, np.float64)
    if robust:
        h, _ = cv2.findHomography(p0, p1, cv2.RANSAC, BACKGROUND_STILL_PX, maxIters=BACKGROUND_RANSAC_ITERS)
    else:
        h, _ = cv2.findHomography(p0, p1, 0)
    det = np.linalg.det(h) if h is not None else np.nan
    if not np.isfinite(det) or det <= 0:
        return None
    return h / np.cbrt(det)


def is_rotation(h: np.ndarray) -> bool:
    """Whether a determinant-1 homography is a rotation's (K R K^-1), or a plane's passed parallel
    to it: eigenvalues of modulus 1, within BACKGROUND_HOMOGRAPHY_TOL."""
    return bool(np.abs(np.abs(np.linalg.eigvals(h)) - 1.0).max() <= BACKGROUND_HOMOGRAPHY_TOL)


def map_through(hs: np.ndarray, uv0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points uv0 (K, 2) px carried by homographies hs (W, 3, 3): (uv (K, W, 2) px, the log of
    the third coordinate (K, W), the log depth ratio to frame 0 of a point the homography maps)."""
    x = np.concatenate([uv0, np.ones((uv0.shape[0], 1))], axis=1) @ np.transpose(hs, (0, 2, 1))   # (W, K, 3)
    z = x[..., 2]
    uv = x[..., :2] / np.where(np.abs(z) > 1e-9, z, 1e-9)[..., None]
    return np.transpose(uv, (1, 0, 2)), np.log(np.maximum(np.abs(z), 1e-9)).T


def turning_supports(s_uv: np.ndarray, s_vis: np.ndarray) -> tuple[np.ndarray, float, np.ndarray, float] | None:
    """What a turning-camera test reads of a window's supports s_uv (M, W, 2) px, s_vis (M, W):
    (indices (K0,) of those seen throughout, how many of them the background must hold, their
    positions (K0, W, 2) float64, the still-track limit px); None when too few are seen throughout."""
    seen = np.flatnonzero(seen_throughout(s_uv, s_vis))
    need = max(BACKGROUND_MIN, BACKGROUND_FRACTION * seen.size)
    if seen.size < need:
        return None
    uv = np.asarray(s_uv[seen], np.float64)
    return seen, need, uv, still_limit(uv)


def homography_background(s_uv: np.ndarray, s_vis: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Under a turning camera (see BACKGROUND_HOMOGRAPHY_TOL): (indices (K,) of the supports the
    window's homographies map, at most `BACKGROUND_MAX` evenly spaced; their log depth ratios
    (K, W) to frame 0; the homographies (W, 3, 3) from frame 0); else None. s_uv (M, W, 2) px,
    s_vis (M, W). The last frame is tried first: most windows of a travelling camera fail there."""
    sup = turning_supports(s_uv, s_vis)
    if sup is None:
        return None
    seen, need, uv, limit = sup                                                # uv (K0, W, 2)
    w = uv.shape[1]
    hs = np.zeros((w, 3, 3))
    hs[0] = np.eye(3)
    for t in (w - 1, *range(1, w - 1)):
        h = fit_homography(uv[:, 0], uv[:, t])
        if h is None or not is_rotation(h):
            return None
        hs[t] = h
        if t == w - 1 and (np.abs(map_through(h[None], uv[:, 0])[0][:, 0] - uv[:, t]).max(axis=1) <= limit).sum() < need:
            return None
    mapped, _ = map_through(hs, uv[:, 0])
    inl = np.flatnonzero(np.abs(mapped - uv).max(axis=(1, 2)) <= limit)       # Chebyshev, px
    if inl.size < need:
        return None
    # every frame fitted again to the same supports, those mapped in every frame: each frame's own
    # RANSAC inliers differ, and so would the ratios' fitting error from frame to frame
    for t in range(1, w):
        h = fit_homography(uv[inl, 0], uv[inl, t], robust=False)
        if h is None:
            return None
        hs[t] = h
    keep = evenly_spaced(inl)
    return seen[keep], map_through(hs, uv[keep, 0])[1].astype(np.float32), hs


def background_queries(q_uv: np.ndarray, q_vis: np.ndarray, s_uv: np.ndarray, s_vis: np.ndarray,
                       hs: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """The queries that pass the background's own test in a background window: seen in at least
    BACKGROUND_QUERY_SEEN frames of it and, in every frame they are seen, within the supports'
    still-track limit (`still_limit`) of where the background takes their frame-0 position (that
    position itself under a still camera; carried by the homographies hs (W, 3, 3) under a turning
    one). A background point hidden for part of the window stays background. -> ((N,) bool,
    (B, W) their log depth ratios from the geometry: 0 under a still camera, `map_through`'s under
    a turning one). q_uv (N, W, 2) px (occluded frames filled as the lifter fills them), q_vis (N, W),
    s_uv (M, W, 2) px, s_vis (M, W). Each query is tested on its own track and the window's
    supports only (queries stay independent)."""
    n, w, _ = q_uv.shape
    limit = still_limit(np.asarray(s_uv[seen_throughout(s_uv, s_vis)], np.float64))
    ok = (q_vis.sum(axis=1) >= min(BACKGROUND_QUERY_SEEN, w)) & np.isfinite(q_uv).all(axis=(1, 2))   # (N,)
    uv = np.asarray(q_uv, np.float64)
    if hs is None:
        where, lr = uv[:, :1], np.zeros((n, w))
    else:
        where, lr = map_through(hs, uv[:, 0])
    with np.errstate(invalid="ignore"):
        off = np.where(q_vis[..., None], np.abs(uv - where), 0.0).max(axis=(1, 2))   # Chebyshev, px
    bg = ok & (off <= limit)
    return bg, lr[bg].astype(np.float32)


def background_offsets(q_uv0: np.ndarray, b_uv0: np.ndarray, b_lr: np.ndarray,
                       k: int = BACKGROUND_NEIGHBOURS) -> np.ndarray:
    """Each query's reference: the median log ratios of its k nearest background supports (the
    network's error on them). q_uv0 (N, 2), b_uv0 (K, 2) first-frame positions, b_lr (K, W) -> (N, W)."""
    k = min(int(k), b_uv0.shape[0])
    d2 = np.square(q_uv0[:, None, :] - b_uv0[None]).sum(-1)                     # (N, K)
    near = np.argpartition(d2, k - 1, axis=1)[:, :k]                            # (N, k)
    return np.median(b_lr[near], axis=1)                                         # (N, W)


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
    cost, in one batch). `background_reference` removes the depth change the network gives a still
    camera's background: in a window whose supporting tracks show no camera motion
    (`still_background`), a point that stays put in the image keeps its depth, so what the network
    answers for one is its error there. The still supports are decoded as queries too, and each
    query visible in every frame of the window has subtracted, frame by frame, the median log
    ratios of its nearest still supports (`background_offsets`; they carry the same tracker noise);
    a query occluded in some frame has subtracted the answer for itself held at its frame-0
    position with the same visibility (the network's guess for an occluded still point). The
    references use only the supports and the query itself, so each query stays independent of
    the others. With `background_homography` (default) the same holds under a camera that turns
    (`homography_background`): the supports that the window's homographies map are the
    background, their depth ratios are known from the homographies, and what the network answers
    beyond those is its error; an occluded query is carried by the homographies instead of held.
    With `background_rotation` (default) and the intrinsics K passed to `predict`, the turning
    camera is first fitted as one rotation per frame (`rotation.rotation_background`: 3 parameters
    instead of a homography's 8, and a bound on the translation left); where that fails, the
    homographies are tried as before (they also map a plane that a travelling camera passes).
    With `background_queries` (default) a query that passes the supports' own test of being
    background (`background_queries`: within the still-track limit of where the background takes
    it in every frame it is seen, at least two) is background, and gets the geometry's depth ratio
    (none under a still camera) instead of the network's answer less the reference.
    Counted in `background_windows` (of them under a turning camera: `homography_windows`; queries
    given the background's ratio: `background_query_count`).
    Non-finite outputs are replaced by 0 (no depth change) and counted in `nonfinite`.
    The predictor changes no process-wide state: entry points call `keep_freed_memory()`.
    """

    #: the precisions a predictor runs (besides "auto", which resolves to one of them)
    PRECISIONS = tuple(p.value for p in Precision if p is not Precision.AUTO)

    def __init__(self, net, device: str = "cpu", bf16: bool = False, iters: int | None = None,
                 chunk: int = 4096, fast: bool = True, pure_bf16: bool = False,
                 precision: "str | Precision | None" = None, symmetric: bool = False,
                 still_reference: bool | None = None, background_reference: bool = False,
                 background_homography: bool = True, background_queries: bool = True,
                 background_rotation: bool = True):
        import torch

        if int(chunk) < 1:
            raise ValueError(f"chunk={chunk} must be >= 1")
        if precision is None:
            precision = Precision.BF16_WEIGHTS if pure_bf16 else (Precision.BF16 if bf16 else Precision.FP32)
        precision = resolve_precision(precision, device)
        self.symmetric = bool(symmetric)
        self.background_reference = bool(background_reference)
        self.background_homography = bool(background_homography)
        self.background_queries = bool(background_queries)
        self.background_rotation = bool(background_rotation)
        self.background_windows = self.homography_windows = self.background_query_count = 0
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
                height: int, width: int, K: np.ndarray | None = None) -> np.ndarray:
        """q_uv (N, W, 2), q_vis (N, W), s_uv (M, W, 2), s_vis (M, W) -> (N, W) float32 log ratios;
        K (3, 3) the intrinsics of the window's camera, or None."""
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
        if K is not None:
            K = check_intrinsics(K)
        if n == 0:
            return np.zeros((0, w), np.float32)
        self.calls += 1
        still = still_background(s_uv, s_vis, height, width) if self.background_reference else None
        hs = geo = None
        if still is None and self.background_reference and self.background_homography:
            turn = rotation_background(s_uv, s_vis, K) if K is not None and self.background_rotation else None
            if turn is None:
                # no rotation's: a plane's homography (a camera passing a wall) may still map the supports
                turn = homography_background(s_uv, s_vis)
            if turn is not None:
                still, geo, hs = turn
                self.homography_windows += 1
        if still is None:
            return self._estimate(q_uv, q_vis, s_uv, s_vis, height, width).astype(np.float32)
        self.background_windows += 1
        res = np.zeros((n, w), np.float32)
        rest = np.arange(n)
        if self.background_queries:
            # the queries that are background themselves take the geometry's ratio, undecoded
            bg, bg_lr = background_queries(q_uv, q_vis, s_uv, s_vis, hs)
            res[bg] = bg_lr
            self.background_query_count += int(bg.sum())
            rest = np.flatnonzero(~bg)
        if rest.size == 0:
            return res
        # K background supports, then each remaining query not visible in every frame as the
        # background would move it (held at its frame-0 position; under a turning camera carried by
        # the homographies), same visibility, ride along as more queries of the same window
        # (queries are independent)
        r_uv, r_vis = q_uv[rest], q_vis[rest]
        gaps = np.flatnonzero(~r_vis.all(axis=1))                                      # (G,) of rest
        if hs is None:
            held = np.ascontiguousarray(np.broadcast_to(r_uv[gaps, :1], (gaps.size, w, 2)))
            geo = held_geo = np.float32(0.0)
        else:
            held, held_geo = map_through(hs, r_uv[gaps, 0].astype(np.float64))
            held = held.astype(np.float32)
        k, m = still.size, rest.size
        out = self._estimate(np.concatenate([r_uv, s_uv[still], held]),
                             np.concatenate([r_vis, s_vis[still], r_vis[gaps]]), s_uv, s_vis, height, width)
        # the network's error on the background: its answer less the geometry's (0 under a still camera)
        ref = background_offsets(r_uv[:, 0], s_uv[still, 0], out[m:m + k] - geo)       # (R, W)
        ref[gaps] = out[m + k:] - held_geo
        res[rest] = out[:m] - ref
        return res

    def _estimate(self, q_uv: np.ndarray, q_vis: np.ndarray, s_uv: np.ndarray, s_vis: np.ndarray,
                  height: int, width: int) -> np.ndarray:
        """(N, W) log ratios to frame 0 of the window (time-symmetric with `symmetric`)."""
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
        return out - out[:, :1]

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
