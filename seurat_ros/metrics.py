"""TAPVid-3D metrics (APD, 3D-AJ, OA), temporal coherence (TC), AbsRel and delta1, scaling modes.

Pure numpy. Follows google-deepmind/tapnet `tapvid3d/evaluation/metrics.py`
(`compute_tapvid3d_metrics`) with these conventions of this package:

- arrays are time-major: xyz (T, N, 3), visibility (T, N) (tapnet uses (N, T));
- visibility flags are *visible* (tapnet passes *occluded*);
- a track is evaluated from its query frame on (frames t >= query_frame[n]); earlier frames are
  not part of the track (CONTRACT §2: /gt/points holds a track from its first frame);
- a non-finite prediction is never within any threshold and never "correct"; it does not crash
  anything. For depth metrics a missing depth counts as depth 0 (relative error 1, outside delta1).

Definitions (one video):
- depth-adaptive threshold for pixel threshold delta: delta * z_gt / sqrt(fx * fy)
  (a point is within when ||pred - gt||^2 < thr^2, strict);
- APD_delta = #(within & gt visible) / #(gt visible); APD = mean over delta in {1, 2, 4, 8, 16};
- Jaccard_delta = TP / (#gt visible + FP), TP = within & gt visible & pred visible,
  FP = pred visible & (gt occluded | not within); 3D-AJ = mean over delta;
- OA = fraction of evaluated points whose predicted visibility equals the truth;
- TC = mean over frame triples (t-1, t, t+1), all evaluated and gt visible, of
  || a_pred(t) - a_gt(t) ||_2 with a(t) = x(t+1) - 2 x(t) + x(t-1) (after scaling);
- AbsRel = mean |z_pred - z_gt| / z_gt, delta1 = fraction max(z_pred/z_gt, z_gt/z_pred) < 1.25,
  over evaluated gt-visible points (after scaling).

Scaling modes (the prediction is rescaled before any metric):
- "per_trajectory": each track multiplied by z_gt / z_pred at its query frame (tapnet);
- "median": one factor per video, nanmedian(||gt||) / nanmedian(||pred||) over points visible in
  both (tapnet);
- "scale_and_shift": least squares a, b minimising sum (a z_pred + b - z_gt)^2 over points visible
  in both (the Seurat paper's Table 2 protocol); every point is moved along its ray so that its
  depth becomes a z_pred + b;
- "none": the prediction as it is (metric predictions).
"""
from __future__ import annotations

from typing import Mapping

import numpy as np

from seurat_ros.model.geometry import unproject  # noqa: F401 - (..., 3) points from uv, z, K; part of this API

#: pixel thresholds of TAPVid-3D, back-projected with the true depth
THRESHOLDS: tuple[int, ...] = (1, 2, 4, 8, 16)
SCALINGS: tuple[str, ...] = ("per_trajectory", "median", "scale_and_shift", "none")
#: metric keys that `evaluate` returns, in table order
METRIC_KEYS: tuple[str, ...] = ("apd", "aj", "oa", "tc", "absrel", "delta1")
_EPS = 1e-12


# ----------------------------------------------------------------------------------------------
# validation


def _check_inputs(
    pred_xyz: np.ndarray,
    pred_vis: np.ndarray,
    gt_xyz: np.ndarray,
    gt_vis: np.ndarray,
    query_frame: np.ndarray,
    K: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    pred_xyz = np.asarray(pred_xyz, dtype=np.float64)
    gt_xyz = np.asarray(gt_xyz, dtype=np.float64)
    pred_vis = np.asarray(pred_vis).astype(bool)
    gt_vis = np.asarray(gt_vis).astype(bool)
    query_frame = np.asarray(query_frame)
    K = np.asarray(K, dtype=np.float64)
    if gt_xyz.ndim != 3 or gt_xyz.shape[-1] != 3:
        raise ValueError(f"gt_xyz must be (T, N, 3), got {gt_xyz.shape}")
    T, N = gt_xyz.shape[:2]
    if pred_xyz.shape != (T, N, 3):
        raise ValueError(f"pred_xyz must be {(T, N, 3)} like gt_xyz, got {pred_xyz.shape}")
    if gt_vis.shape != (T, N) or pred_vis.shape != (T, N):
        raise ValueError(f"visibility must be {(T, N)}, got gt {gt_vis.shape} pred {pred_vis.shape}")
    if query_frame.shape != (N,):
        raise ValueError(f"query_frame must be ({N},), got {query_frame.shape}")
    if not np.issubdtype(query_frame.dtype, np.integer):
        if not np.all(np.isfinite(query_frame)):
            raise ValueError("query_frame must be finite")
        query_frame = np.round(query_frame)
    query_frame = query_frame.astype(np.int64)
    if N and (query_frame.min() < 0 or query_frame.max() >= T):
        raise ValueError(f"query_frame must lie in [0, {T}), got [{query_frame.min()}, {query_frame.max()}]")
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError("K must be a finite (3, 3) intrinsics matrix with fx, fy > 0")
    return pred_xyz, pred_vis, gt_xyz, gt_vis, query_frame, K


def evaluated_mask(num_frames: int, query_frame: np.ndarray) -> np.ndarray:
    """(T, N) bool: frames of each track that are scored (t >= its query frame)."""
    t = np.arange(num_frames)[:, None]  # (T, 1)
    return t >= np.asarray(query_frame)[None, :]


# ----------------------------------------------------------------------------------------------
# scaling


def per_trajectory_scale(pred_xyz: np.ndarray, gt_xyz: np.ndarray, query_frame: np.ndarray) -> np.ndarray:
    """(1, N, 1) factors z_gt / z_pred at each track's query frame (tapnet: both clamped to >= 1e-12)."""
    n = np.arange(gt_xyz.shape[1])
    z_gt = np.maximum(gt_xyz[query_frame, n, 2], _EPS)  # (N,)
    z_pr = pred_xyz[query_frame, n, 2]
    with np.errstate(invalid="ignore"):
        z_pr = np.where(np.isfinite(z_pr), np.maximum(z_pr, _EPS), np.nan)
    return (z_gt / z_pr)[None, :, None]


def median_scale(pred_xyz: np.ndarray, gt_xyz: np.ndarray, both_vis: np.ndarray) -> float:
    """Global factor nanmedian(||gt||) / nanmedian(||pred||) over points visible in both (tapnet)."""
    pred_n = np.sqrt(np.maximum(_EPS, np.sum(np.square(pred_xyz), axis=-1)))  # (T, N), NaN stays NaN
    gt_n = np.sqrt(np.maximum(_EPS, np.sum(np.square(gt_xyz), axis=-1)))
    sel = both_vis & np.isfinite(pred_n) & np.isfinite(gt_n)
    if not np.any(sel):
        return float("nan")
    return float(np.median(gt_n[sel]) / np.median(pred_n[sel]))


def fit_scale_and_shift(z_pred: np.ndarray, z_gt: np.ndarray, mask: np.ndarray) -> tuple[float, float]:
    """Least squares (a, b) minimising sum (a z_pred + b - z_gt)^2 over `mask` (finite values only).

    With a single distinct predicted depth the fit is degenerate: then a = mean(z_gt)/mean(z_pred)
    and b = 0 (a pure scale). No usable point gives (nan, nan).
    """
    sel = mask & np.isfinite(z_pred) & np.isfinite(z_gt)
    x = z_pred[sel].astype(np.float64)
    y = z_gt[sel].astype(np.float64)
    if x.size == 0:
        return float("nan"), float("nan")
    xm, ym = x.mean(), y.mean()
    var = np.mean(np.square(x - xm))
    if x.size < 2 or var <= 1e-12 * max(xm * xm, _EPS):
        a = ym / xm if abs(xm) > _EPS else float("nan")
        return float(a), 0.0
    a = np.mean((x - xm) * (y - ym)) / var
    return float(a), float(ym - a * xm)


def apply_depth_affine(pred_xyz: np.ndarray, a: float, b: float) -> np.ndarray:
    """Move each point along its ray so that its depth z becomes a z + b; z <= 0 gives NaN."""
    z = pred_xyz[..., 2:3]
    with np.errstate(invalid="ignore", divide="ignore"):
        factor = np.where(z > _EPS, (a * z + b) / z, np.nan)
    return pred_xyz * factor


def rescale(
    pred_xyz: np.ndarray,
    pred_vis: np.ndarray,
    gt_xyz: np.ndarray,
    gt_vis: np.ndarray,
    query_frame: np.ndarray,
    scaling: str,
) -> np.ndarray:
    """The prediction (T, N, 3) rescaled to the truth by `scaling` (see the module docstring)."""
    both = gt_vis & pred_vis & evaluated_mask(gt_xyz.shape[0], query_frame)
    if scaling == "per_trajectory":
        return pred_xyz * per_trajectory_scale(pred_xyz, gt_xyz, query_frame)
    if scaling == "median":
        return pred_xyz * median_scale(pred_xyz, gt_xyz, both)
    if scaling == "scale_and_shift":
        a, b = fit_scale_and_shift(pred_xyz[..., 2], gt_xyz[..., 2], both)
        return apply_depth_affine(pred_xyz, a, b)
    if scaling == "none":
        return pred_xyz.copy()
    raise ValueError(f"unknown scaling {scaling!r}; expected one of {', '.join(SCALINGS)}")


# ----------------------------------------------------------------------------------------------
# metrics on scaled predictions


def within_threshold(pred_xyz: np.ndarray, gt_xyz: np.ndarray, K: np.ndarray, delta: float) -> np.ndarray:
    """(T, N) bool: ||pred - gt||^2 < (delta * z_gt / sqrt(fx fy))^2; NaN predictions are False."""
    thr = delta * gt_xyz[..., 2] / np.sqrt(K[0, 0] * K[1, 1])  # (T, N)
    with np.errstate(invalid="ignore"):
        return np.sum(np.square(pred_xyz - gt_xyz), axis=-1) < np.square(thr)


def position_metrics(
    pred_xyz: np.ndarray,
    pred_vis: np.ndarray,
    gt_xyz: np.ndarray,
    gt_vis: np.ndarray,
    evaluated: np.ndarray,
    K: np.ndarray,
) -> dict[str, float]:
    """APD, 3D-AJ (and per-threshold values) and OA over the `evaluated` (T, N) points."""
    w = evaluated.astype(np.float64)
    n_eval = w.sum()
    vis = gt_vis & evaluated
    n_vis = float(vis.sum())
    out: dict[str, float] = {}
    out["oa"] = float(np.sum((pred_vis == gt_vis) * w) / n_eval) if n_eval else float("nan")
    apds, ajs = [], []
    for d in THRESHOLDS:
        within = within_threshold(pred_xyz, gt_xyz, K, d)
        correct = within & vis
        tp = float(np.sum(correct & pred_vis))
        fp = float(np.sum(((~gt_vis) | (~within)) & pred_vis & evaluated))
        apd = float(correct.sum()) / n_vis if n_vis else float("nan")
        denom = n_vis + fp
        aj = tp / denom if denom else float("nan")
        out[f"apd_{d}"] = apd
        out[f"aj_{d}"] = aj
        apds.append(apd)
        ajs.append(aj)
    out["apd"] = float(np.mean(apds))
    out["aj"] = float(np.mean(ajs))
    return out


def temporal_coherence(pred_xyz: np.ndarray, gt_xyz: np.ndarray, gt_vis: np.ndarray, evaluated: np.ndarray) -> tuple[float, int, int]:
    """TC: mean ||a_pred - a_gt|| over triples evaluated and gt-visible at all three frames.

    Returns (tc, n_used, n_triples): triples whose prediction is not finite are counted in
    n_triples but left out of the mean (n_used < n_triples shows it).
    """
    if gt_xyz.shape[0] < 3:
        return float("nan"), 0, 0
    ok = gt_vis & evaluated  # (T, N)
    trip = ok[:-2] & ok[1:-1] & ok[2:]  # (T-2, N)
    acc_p = pred_xyz[2:] - 2.0 * pred_xyz[1:-1] + pred_xyz[:-2]  # (T-2, N, 3)
    acc_g = gt_xyz[2:] - 2.0 * gt_xyz[1:-1] + gt_xyz[:-2]
    err = np.linalg.norm(acc_p - acc_g, axis=-1)  # (T-2, N)
    use = trip & np.isfinite(err)
    n_trip, n_used = int(trip.sum()), int(use.sum())
    return (float(err[use].mean()) if n_used else float("nan")), n_used, n_trip


def depth_metrics(z_pred: np.ndarray, z_gt: np.ndarray, mask: np.ndarray) -> dict[str, float]:
    """AbsRel and delta1 over `mask` (gt depth must be > 0); a non-finite prediction counts as z = 0."""
    sel = mask & np.isfinite(z_gt) & (z_gt > _EPS)
    if not np.any(sel):
        return {"absrel": float("nan"), "delta1": float("nan")}
    zp = z_pred[sel].astype(np.float64)
    zg = z_gt[sel].astype(np.float64)
    zp = np.where(np.isfinite(zp), zp, 0.0)
    absrel = np.abs(zp - zg) / zg
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.maximum(zp / zg, np.where(zp > _EPS, zg / np.maximum(zp, _EPS), np.inf))
    return {"absrel": float(absrel.mean()), "delta1": float(np.mean(ratio < 1.25))}


def evaluate(
    pred_xyz: np.ndarray,
    pred_vis: np.ndarray,
    gt_xyz: np.ndarray,
    gt_vis: np.ndarray,
    query_frame: np.ndarray,
    K: np.ndarray,
    scaling: str = "per_trajectory",
) -> dict[str, float]:
    """All metrics of one video after `scaling`.

    pred_xyz, gt_xyz (T, N, 3) metres in the optical frame; pred_vis, gt_vis (T, N) bool visible;
    query_frame (N,) int; K (3, 3). Returns apd, aj, oa, tc, absrel, delta1 (fractions, TC in
    metres), apd_{d} and aj_{d} per threshold, tc_triples / tc_used, num_points (evaluated gt
    visible points) and pred_finite (fraction of those with a finite prediction).
    """
    if scaling not in SCALINGS:
        raise ValueError(f"unknown scaling {scaling!r}; expected one of {', '.join(SCALINGS)}")
    pred_xyz, pred_vis, gt_xyz, gt_vis, query_frame, K = _check_inputs(pred_xyz, pred_vis, gt_xyz, gt_vis, query_frame, K)
    T = gt_xyz.shape[0]
    evaluated = evaluated_mask(T, query_frame)  # (T, N)
    scaled = rescale(pred_xyz, pred_vis, gt_xyz, gt_vis, query_frame, scaling)
    out = position_metrics(scaled, pred_vis, gt_xyz, gt_vis, evaluated, K)
    tc, used, trip = temporal_coherence(scaled, gt_xyz, gt_vis, evaluated)
    out.update({"tc": tc, "tc_used": float(used), "tc_triples": float(trip)})
    vis = gt_vis & evaluated
    out.update(depth_metrics(scaled[..., 2], gt_xyz[..., 2], vis))
    n_vis = int(vis.sum())
    out["num_points"] = float(n_vis)
    out["pred_finite"] = float(np.all(np.isfinite(pred_xyz), axis=-1)[vis].mean()) if n_vis else float("nan")
    return out


def evaluate_all(
    pred_xyz: np.ndarray,
    pred_vis: np.ndarray,
    gt_xyz: np.ndarray,
    gt_vis: np.ndarray,
    query_frame: np.ndarray,
    K: np.ndarray,
    scalings: tuple[str, ...] = ("per_trajectory", "median", "scale_and_shift"),
) -> dict[str, dict[str, float]]:
    """`evaluate` under each scaling mode: {scaling: metrics}."""
    return {s: evaluate(pred_xyz, pred_vis, gt_xyz, gt_vis, query_frame, K, s) for s in scalings}


def ratios_to_xyz(uv: np.ndarray, ratio: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Depth ratios as up-to-scale 3D tracks (depth = ratio) for per-trajectory scoring."""
    return unproject(uv, ratio, K)


def mean_metrics(rows: list[Mapping[str, float]]) -> dict[str, float]:
    """Mean of each key over videos (the TAPVid-3D benchmark average), ignoring NaN entries."""
    keys = [k for k in rows[0]] if rows else []
    out: dict[str, float] = {}
    for k in keys:
        vals = np.array([r.get(k, np.nan) for r in rows], dtype=np.float64)
        out[k] = float(np.nanmean(vals)) if np.any(np.isfinite(vals)) else float("nan")
    return out
