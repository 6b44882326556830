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

from model.scene import Scene, Tracks
from model.shipped import SOURCE_WEIGHTS, default_weights
from model.windows import FrameInput, Predictor, StreamingLifter, WindowPredictor, resolve_precision

#: the shipped weights (of a source checkout; `model.shipped.default_weights()` also finds an install's)
SEURAT_WEIGHTS = SOURCE_WEIGHTS


def frame_tracks(tracks: Tracks, t: int, height: int, width: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ids (n,), uv (n, 2) float32, vis (n,)) of the tracks alive at frame t with a finite
    position inside [-0.5, W-0.5) x [-0.5, H-0.5) - the rule of the contract bag's /tracks."""
    uv = tracks.uv[t]  # (N, 2)
    with np.errstate(invalid="ignore"):
        inside = (np.isfinite(uv).all(axis=1) & (uv[:, 0] >= -0.5) & (uv[:, 0] < width - 0.5)
                  & (uv[:, 1] >= -0.5) & (uv[:, 1] < height - 0.5))
    keep = np.asarray(tracks.alive[t], dtype=bool) & inside
    return tracks.ids[keep], uv[keep].astype(np.float32), np.asarray(tracks.vis[t], dtype=bool)[keep]


def scene_frames(scene: Scene, with_depth: bool = True, with_support: bool = True) -> Iterator[FrameInput]:
    """The scene's frames as the lifter receives them from a contract bag."""
    if with_depth and scene.mono_depth is None:
        raise ValueError("metric prediction needs scene.mono_depth (render the scene with mono depth)")
    stamps = scene.frame_stamps()
    h, w = int(scene.height), int(scene.width)
    for t in range(scene.num_frames):
        ids, uv, vis = frame_tracks(scene.query, t, h, w)
        s = frame_tracks(scene.support, t, h, w) if with_support else (None, None, None)
        depth = np.asarray(scene.mono_depth[t], dtype=np.float32) if with_depth else None
        yield FrameInput(int(stamps[t]), np.asarray(scene.K, dtype=np.float64), h, w, ids, uv, vis,
                         s[0], s[1], s[2], depth)


def predict_scene(scene: Scene, predictor: Predictor, window: int = 8, stride: int = 4,
                  metric: str = "offline", grid: int = 24, max_missing: int | None = None,
                  with_support: bool = True) -> dict[str, np.ndarray]:
    """Run the streaming lifter over `scene`.

    window / stride: the sliding windows (window <= 0: the whole sequence in one window).
    metric: "offline" (Eq. 10 on whole visible runs), "causal" (what the live node does) or
    "none". max_missing: frames a track may be missing before it is ended (default: never
    within the scene). Returns {"ratio": (T, N) float32, "depth": (T, N) float32} in the
    scene's query columns; NaN where a track is not output (before its first frame) or has no
    metric scale (and everywhere for metric="none").
    """
    t_all, n = scene.num_frames, scene.query.num_tracks
    if window <= 0:
        window = stride = max(t_all, 2)
    max_missing = max(t_all, window) if max_missing is None else int(max_missing)
    lifter = StreamingLifter(predictor, window=window, stride=stride, grid=grid, metric=metric,
                             max_missing=max_missing)
    outs = []
    for f in scene_frames(scene, with_depth=metric != "none", with_support=with_support):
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
PREDICTOR_OPTIONS = ("precision", "iters", "symmetric")


def make_method(checkpoint: str | Path | None = None, window: int = 8, stride: int = 4, device: str = "cpu",
                metric: str = "offline", grid: int = 24, predictor: Predictor | None = None,
                precision: str = "fp32", iters: int | None = None, symmetric: bool = False):
    """A `model.baselines` method (Scene -> (T, N) depth) running Seurat with the given weights.

    window <= 0: the whole sequence as one window (stride = window; Table 5's "no sliding
    window" ablation). precision / iters / symmetric configure the `WindowPredictor`. The
    checkpoint is loaded on first use and kept."""
    cache: dict[str, Predictor] = {}
    if predictor is not None:
        cache["p"] = predictor
    precision = resolve_precision(precision, device)

    def method(scene: Scene) -> np.ndarray:
        if "p" not in cache:
            cache["p"] = WindowPredictor.from_checkpoint(checkpoint, device=device, precision=precision,
                                                         iters=iters, symmetric=bool(symmetric))
        return predict_scene(scene, cache["p"], window=window, stride=stride, metric=metric, grid=grid)["depth"]

    return method


def register_seurat_methods(extra: dict[str, dict] | None = None, weights: str | Path | None = None,
                            device: str = "cpu") -> list[str]:
    """Register "seurat" (the shipped weights, when present) and named extra checkpoints in
    `model.baselines.METHODS`. extra: {name: {"checkpoint": path, "window": 8, "stride": 4,
    "metric": "offline", "precision": "fp32", "iters": 4, "symmetric": 0}} (window <= 0: whole
    sequence). Depth is the ratio scale-matched to the scene's mono depth, so per-trajectory /
    median scaling in the metrics stays meaningful.
    Returns the registered names."""
    from model.baselines import register_method

    names = []
    w = Path(weights) if weights is not None else default_weights()
    if w.is_file():
        register_method("seurat", make_method(w, device=device))
        names.append("seurat")
    for name, spec in (extra or {}).items():
        spec = dict(spec)
        ckpt = spec.pop("checkpoint", None)
        if ckpt is None or not Path(ckpt).is_file():
            raise ValueError(f"method {name!r}: checkpoint {ckpt!r} not found")
        unknown = set(spec) - {"window", "stride", "metric", "grid", *PREDICTOR_OPTIONS}
        if unknown:
            raise ValueError(f"method {name!r}: unknown options {sorted(unknown)}")
        register_method(name, make_method(ckpt, device=device, **spec))
        names.append(name)
    return names
