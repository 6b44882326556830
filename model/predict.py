"""Offline prediction on a whole `Scene` (for `seurat bench`), through the node's own
`StreamingLifter`, so that bench measures what the node does.

Frames are fed as a contract bag holds them (docs/design.md): at frame t, the query tracks
alive at t with a finite position inside the image (tracker visibility), the dense supporting
tracks likewise, and the scene's `mono_depth` as the metric depth source.
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterator

import numpy as np

from seurat_ros.config import DEFAULTS, PAPER_SUPPORT_GRID
from seurat_ros.model.geometry import frame_tracks
from seurat_ros.model.lifting.fusion import DEPTH_KINDS, FusionParams
from seurat_ros.model.scene import Scene
from seurat_ros.model.shipped import SOURCE_WEIGHTS, default_weights
from seurat_ros.model.lifting.predictor import Predictor, WindowPredictor, resolve_precision
from seurat_ros.model.lifting.streaming import FrameInput, StreamingLifter

#: the shipped weights (of a source checkout; `seurat_ros.model.shipped.default_weights()` also finds an install's)
SEURAT_WEIGHTS = SOURCE_WEIGHTS


def scene_frames(scene: Scene, with_depth: bool = True, with_support: bool = True,
                 lk_tracker=None) -> Iterator[FrameInput]:
    """The scene's frames as the lifter receives them from a contract bag (with `lk_tracker`, a
    `seurat_ros.lk_support.LKSupportTracker`: the supporting tracks are its grid on the scene's
    images, as the pipeline makes them from /image when no /support_tracks is published)."""
    if with_depth and scene.mono_depth is None:
        raise ValueError("metric prediction needs scene.mono_depth (render the scene with mono depth)")
    if lk_tracker is not None and scene.images is None:
        raise ValueError("LK supports need the scene's images (render the scene)")
    stamps = scene.frame_stamps()
    h, w = int(scene.height), int(scene.width)
    for t in range(scene.num_frames):
        ids, uv, vis = frame_tracks(scene.query, t, h, w)
        if lk_tracker is not None:
            from seurat_ros.lk_support import to_gray

            f = lk_tracker.step(to_gray(scene.images[t]))
            s = (f.ids, f.uv, f.vis)
        else:
            s = frame_tracks(scene.support, t, h, w) if with_support else (None, None, None)
        depth = np.asarray(scene.mono_depth[t], dtype=np.float32) if with_depth else None
        yield FrameInput(int(stamps[t]), np.asarray(scene.K, dtype=np.float64), h, w, ids, uv, vis,
                         s[0], s[1], s[2], depth)


def predict_scene(scene: Scene, predictor: Predictor, window: int = DEFAULTS.window, stride: int = DEFAULTS.stride,
                  metric: str = "offline", grid: int = PAPER_SUPPORT_GRID, max_missing: int | None = None,
                  with_support: bool = True, fusion: FusionParams | None = None,
                  supports: str = "scene", anchor: int = DEFAULTS.chain_anchor) -> dict[str, np.ndarray]:
    """Run the streaming lifter over `scene`.

    supports: "scene" (the scene's supporting tracks, a contract bag's /support_tracks) or "lk"
    (the pipeline's own Lucas-Kanade grid on the scene's images, as from /image).
    window / stride: the sliding windows (window <= 0: the whole sequence in one window);
    anchor: the window frame they are chained through (`StreamingLifter`).
    metric: "offline" (Eq. 10 on whole visible runs), "causal" (what the live node does) or
    "none". max_missing: frames a track may be missing before it is ended (default: never
    within the scene). fusion: the causal fusion's noise levels (default: the fitted preset of
    the scene's kind of depth source, `scene.meta["depth_kind"]`, "mono" if unset - as a user
    sets the node's `depth_source`). Returns {"ratio": (T, N) float32, "depth": (T, N) float32} in the
    scene's query columns; NaN where a track is not output (before its first frame) or has no
    metric scale (and everywhere for metric="none").
    """
    t_all, n = scene.num_frames, scene.query.num_tracks
    if window <= 0:
        window = stride = max(t_all, 2)
    max_missing = max(t_all, window) if max_missing is None else int(max_missing)
    if fusion is None:
        fusion = FusionParams.preset(str(scene.meta.get("depth_kind", "mono")))
    lifter = StreamingLifter(predictor, window=window, stride=stride, grid=grid, metric=metric,
                             max_missing=max_missing, fusion=fusion, anchor=anchor)
    outs = []
    if supports not in ("scene", "lk"):
        raise ValueError(f"supports must be 'scene' or 'lk', got {supports!r}")
    lk = None
    if supports == "lk":
        from seurat_ros.lk_support import LKSupportTracker

        lk = LKSupportTracker(grid, window, stride)
    for f in scene_frames(scene, with_depth=metric != "none", with_support=with_support, lk_tracker=lk):
        outs += lifter.push(f)
    outs += lifter.flush()
    if len(outs) != t_all:
        raise RuntimeError(f"lifter returned {len(outs)} frames for {t_all}")
    ratio = np.full((t_all, n), np.nan, np.float32)
    depth = np.full((t_all, n), np.nan, np.float32)
    col = {int(i): j for j, i in enumerate(np.asarray(scene.query.ids).tolist())}
    for t, o in enumerate(outs):
        c = np.array([col[int(i)] for i in o.ids], dtype=np.int64)
        ratio[t, c] = o.ratio
        if o.xyz is not None:
            depth[t, c] = o.xyz[:, 2]
    return {"ratio": ratio, "depth": depth}


#: options of a bench row that configure the `WindowPredictor` (the rest configure the lifter)
PREDICTOR_OPTIONS = ("precision", "iters", "symmetric", "still_reference", "background_reference",
                     "background_homography", "background_queries", "background_rotation")


class CachedPredictor:
    """A `Predictor` that remembers its latest outputs by the bytes of their inputs, so that bench
    rows differing only in the metric (or the depth source) run the network once per window.
    Bounded: the `size` latest windows."""

    def __init__(self, predictor: Predictor, size: int = 256):
        self.predictor = predictor
        self.size = int(size)
        self._cache: dict[bytes, np.ndarray] = {}
        self.hits = self.misses = 0

    def predict(self, q_uv, q_vis, s_uv, s_vis, height, width, K=None) -> np.ndarray:
        import hashlib

        h = hashlib.blake2b(digest_size=20)
        for a in (q_uv, q_vis, s_uv, s_vis) + (() if K is None else (np.asarray(K, np.float64),)):
            a = np.ascontiguousarray(a)
            h.update(str((a.dtype.str, a.shape)).encode())
            h.update(a.tobytes())
        h.update(f"{int(height)}x{int(width)}".encode())
        key = h.digest()
        if key in self._cache:
            self.hits += 1
            return self._cache[key].copy()
        self.misses += 1
        out = np.asarray(self.predictor.predict(q_uv, q_vis, s_uv, s_vis, height, width, K=K), dtype=np.float32)
        if len(self._cache) >= self.size:
            self._cache.pop(next(iter(self._cache)))
        self._cache[key] = out.copy()
        return out


#: shared predictors of the registered rows: {(checkpoint, device, precision, iters, symmetric, still_reference,
#: background_reference, background_homography, background_queries, background_rotation): predictor}
_PREDICTORS: dict[tuple, Predictor] = {}


def make_method(checkpoint: str | Path | None = None, window: int = DEFAULTS.window, stride: int = DEFAULTS.stride, device: str = "cpu",
                metric: str = "offline", grid: int = PAPER_SUPPORT_GRID, predictor: Predictor | None = None,
                precision: str = "fp32", iters: int | None = None, symmetric: bool = False,
                still_reference: bool | None = None, supports: str = "scene", anchor: int = DEFAULTS.chain_anchor,
                fusion: str | Path | None = None, background_reference: bool = False,
                background_homography: bool = True, background_queries: bool = True,
                background_rotation: bool = True):
    """A `seurat_ros.model.baselines` method (Scene -> (T, N) depth) running Seurat with the given weights.

    window <= 0: the whole sequence as one window (stride = window; Table 5's "no sliding
    window" ablation). anchor: the window frame the chain passes through. precision / iters /
    symmetric / still_reference (None: the checkpoint's) / background_reference /
    background_homography / background_queries / background_rotation configure the
    `WindowPredictor`. fusion:
    a fusion JSON whose preset for the scene's kind of depth source the causal metric uses
    (default: the shipped presets). The checkpoint is loaded on first use and kept."""
    cache: dict[str, Predictor] = {}
    if predictor is not None:
        cache["p"] = predictor
    precision = resolve_precision(precision, device)
    # the file's preset of every kind of depth source, read once (None: the shipped presets)
    presets = None if fusion is None else {kind: FusionParams.preset(kind, fusion) for kind in DEPTH_KINDS}

    def method(scene: Scene) -> np.ndarray:
        if "p" not in cache:
            still = None if still_reference is None else bool(still_reference)
            key = (str(checkpoint), device, precision, iters, bool(symmetric), still, bool(background_reference),
                   bool(background_homography), bool(background_queries), bool(background_rotation))
            if key not in _PREDICTORS:
                _PREDICTORS[key] = CachedPredictor(WindowPredictor.from_checkpoint(
                    checkpoint, device=device, precision=precision, iters=iters, symmetric=bool(symmetric),
                    still_reference=still, background_reference=bool(background_reference),
                    background_homography=bool(background_homography),
                    background_queries=bool(background_queries), background_rotation=bool(background_rotation)))
            cache["p"] = _PREDICTORS[key]
        params = None if presets is None else presets[str(scene.meta.get("depth_kind", "mono"))]
        return predict_scene(scene, cache["p"], window=window, stride=stride, metric=metric, grid=grid,
                             supports=supports, anchor=anchor, fusion=params)["depth"]

    return method


#: the node's defaults (seurat_ros.config)
NODE_ITERATIONS, NODE_GRID, NODE_BACKGROUND = DEFAULTS.iterations, DEFAULTS.support_grid, DEFAULTS.background_reference
#: bench rows of the node's configuration: {name: metric}. "seurat_node" is what the node
#: publishes on /points (the causal fusion); "_offline" the paper's piecewise median over whole
#: visible runs (Eq. 10); "_median" the median scale of the run so far (the earlier node's)
NODE_ROWS = {"seurat_node": "causal", "seurat_node_offline": "offline", "seurat_node_median": "causal_median"}


def register_seurat_methods(extra: dict[str, dict] | None = None, weights: str | Path | None = None,
                            device: str = "cpu") -> list[str]:
    """Register "seurat" (the shipped weights, when present) and named extra checkpoints in
    `seurat_ros.model.baselines.METHODS`, and the node's configuration with its metric estimators
    (`NODE_ROWS`). extra: {name: {"checkpoint": path, "window": 8, "stride": 4,
    "metric": "offline", "precision": "fp32", "iters": 4, "symmetric": 0}} (window <= 0: whole
    sequence). Depth is the ratio scale-matched to the scene's mono depth, so per-trajectory /
    median scaling in the metrics stays meaningful.
    Returns the registered names."""
    from seurat_ros.model.baselines import register_method

    names = []
    w = Path(weights) if weights is not None else default_weights()
    if w.is_file():
        register_method("seurat", make_method(w, device=device))
        names.append("seurat")
        # the node's configuration (1 iteration, 16x16 grid), its three metric estimators
        for name, metric in NODE_ROWS.items():
            register_method(name, make_method(w, device=device, metric=metric, grid=NODE_GRID, iters=NODE_ITERATIONS,
                                              precision="auto", background_reference=NODE_BACKGROUND))
            names.append(name)
        # what a user who publishes /image and no /support_tracks gets: the pipeline's LK grid
        register_method("seurat_node_lk", make_method(w, device=device, metric="causal", grid=NODE_GRID,
                                                      iters=NODE_ITERATIONS, precision="auto", supports="lk",
                                                      background_reference=NODE_BACKGROUND))
        names.append("seurat_node_lk")
    for name, spec in (extra or {}).items():
        spec = dict(spec)
        ckpt = spec.pop("checkpoint", None)
        if ckpt is None or not Path(ckpt).is_file():
            raise ValueError(f"method {name!r}: checkpoint {ckpt!r} not found")
        unknown = set(spec) - {"window", "stride", "anchor", "metric", "grid", "supports", "fusion", *PREDICTOR_OPTIONS}
        if unknown:
            raise ValueError(f"method {name!r}: unknown options {sorted(unknown)}")
        register_method(name, make_method(ckpt, device=device, **spec))
        names.append(name)
    return names
