"""Fitting the causal fusion's noise levels on scenes with known true depth (the training world).

`fit_fusion_params` measures the noise levels of `fusion.FusionParams` from chained ratios, depth
source samples and true depth (`FitSample`, one scene each); `tune_fusion_params` picks the
choices they do not settle by APD-like scores of `fuse_tracks` on the same scenes. The command
`python -m seurat_ros.model.lifting.fusion_fit` runs both on the training world.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Iterable

import numpy as np

from seurat_ros.config import DEFAULTS
from seurat_ros.model.lifting.fusion import FAULT_END, MEDIAN_VAR, FusionParams, fuse_tracks, log_normal


def _robust_var(x: np.ndarray) -> float:
    """Variance of the Gaussian core of x (MAD-based; the Huber gate handles the tails)."""
    x = np.asarray(x, dtype=np.float64)
    x = x[np.isfinite(x)]
    if x.size < 2:
        return float("nan")
    mad = np.median(np.abs(x - np.median(x)))
    return float((1.4826 * mad) ** 2)


def failure_mixture(e: np.ndarray, core: float, iters: int = 200) -> tuple[float, float]:
    """(fraction, variance) of the tail of the one-frame ratio increment errors e: e ~ (1 - p)
    N(0, core) + p N(0, core + v) with the core variance fixed (the robust one), fitted by EM.
    The tail stands for the frames where a track's ratios miss its depth change (a fast
    independent motion, the fusion's `fault_noise`), though any heavier-than-normal tail shows as
    one. (0, 0) when there is no tail: EM leaves none wider than the core (normal errors)."""
    e = np.asarray(e, np.float64)
    e = e[np.isfinite(e)]
    if e.size < 10 or not core > 0:
        return 0.0, 0.0
    e2 = e * e
    p, v = 0.05, 100.0 * core
    for _ in range(iters):
        la = log_normal(e2, core) + np.log1p(-p)
        lb = log_normal(e2, core + v) + np.log(p)
        w = np.exp(lb - np.logaddexp(la, lb))            # responsibility of the tail
        p_new = float(np.clip(w.mean(), 1e-6, 0.5))
        v_new = max(float((w * e2).sum() / max(w.sum(), 1e-12)) - core, 0.0)
        done = abs(p_new - p) < 1e-7 and abs(v_new - v) <= 1e-6 * v
        p, v = p_new, v_new
        if done or v <= 0.0:
            break
    return (p, v) if v > core else (0.0, 0.0)


@dataclass
class FitSample:
    """One scene's inputs to the fit: chained ratios, visibility, source samples and true depth (T, N)."""

    ratio: np.ndarray
    vis: np.ndarray
    samples: np.ndarray
    depth: np.ndarray


def save_fit_samples(path, data: dict[str, list[FitSample]]) -> None:
    """Write {kind: [FitSample]} to one .npz (the model's pass over the fit scenes, kept so that
    the choices can be refitted without it)."""
    arrays = {f"{kind}/{i}/{f}": np.asarray(getattr(d, f)) for kind, ds in data.items() for i, d in enumerate(ds)
              for f in ("ratio", "vis", "samples", "depth")}
    np.savez_compressed(path, **arrays)


def load_fit_samples(path) -> dict[str, list[FitSample]]:
    """The {kind: [FitSample]} that `save_fit_samples` wrote (plain arrays, no pickles)."""
    out: dict[str, dict[int, dict[str, np.ndarray]]] = {}
    with np.load(path, allow_pickle=False) as z:
        for key in z.files:
            kind, i, f = key.split("/")
            out.setdefault(kind, {}).setdefault(int(i), {})[f] = z[key]
    return {kind: [FitSample(**ds[i]) for i in sorted(ds)] for kind, ds in out.items()}


def semivariogram_fit(lags: np.ndarray, gamma: np.ndarray) -> tuple[float, float, float]:
    """(white, bias, corr) with gamma(k) ~= white + bias (1 - corr^k): least squares over a grid
    of corr, non-negative variances."""
    lags = np.asarray(lags, np.float64)
    gamma = np.asarray(gamma, np.float64)
    best = (float("inf"), float(np.mean(gamma)), 0.0, 0.0)
    for rho in np.linspace(0.0, 0.995, 200):
        a = np.stack([np.ones_like(lags), 1.0 - rho ** lags], axis=1)
        coef, *_ = np.linalg.lstsq(a, gamma, rcond=None)
        coef = np.maximum(coef, 0.0)
        err = float(np.sum((a @ coef - gamma) ** 2))
        if err < best[0]:
            best = (err, float(coef[0]), float(coef[1]), float(rho))
    return best[1], best[2], best[3]


def depth_noise_vs_depth(resid: np.ndarray, depth: np.ndarray, nbins: int = 8) -> tuple[float, float, list]:
    """(c0, c1, bins): robust variance of the log errors `resid` in `nbins` quantile bins of the
    sample depth, fitted by non-negative least squares as c0 + c1 depth^2 (weighted by counts).
    bins: [(median depth, variance, count)]."""
    ok = np.isfinite(resid) & np.isfinite(depth) & (depth > 0)
    resid, depth = resid[ok], depth[ok]
    if resid.size < 10 * nbins:
        return _robust_var(resid), 0.0, []
    edges = np.quantile(depth, np.linspace(0.0, 1.0, nbins + 1))
    idx = np.clip(np.searchsorted(edges, depth, side="right") - 1, 0, nbins - 1)
    bins = []
    for b in range(nbins):
        m = idx == b
        if m.sum() >= 10:
            bins.append((float(np.median(depth[m])), _robust_var(resid[m]), int(m.sum())))
    dz, var, cnt = (np.array(c, np.float64) for c in zip(*bins))
    a = np.stack([np.ones_like(dz), dz * dz], axis=1) * np.sqrt(cnt)[:, None]
    coef, *_ = np.linalg.lstsq(a, var * np.sqrt(cnt), rcond=None)
    if coef[1] < 0 or coef[0] < 0:  # non-negative: one of the two terms alone
        c0 = float(np.average(var, weights=cnt))
        c1 = float(np.sum(cnt * var * dz * dz) / np.sum(cnt * dz ** 4))
        e0 = float(np.sum(cnt * (var - c0) ** 2))
        e1 = float(np.sum(cnt * (var - c1 * dz * dz) ** 2))
        coef = np.array([c0, 0.0]) if e0 <= e1 else np.array([0.0, c1])
    return float(coef[0]), float(coef[1]), bins


def fit_fusion_params(data: Iterable[FitSample], base: FusionParams | None = None, lag: int = 8,
                      max_lag: int = 16) -> tuple[FusionParams, dict]:
    """Noise levels measured on scenes with known true depth (robust, MAD-based variances: the
    Huber gate handles the tails).

    - ratio_noise: the chained ratios' error is correlated within a window, so it is measured
      over spans of `lag` frames: Var(Δ_lag log r - Δ_lag log d_true) / lag at visible frames;
      ratio_noise_occluded: the same, scaled by the one-frame variance at occluded frames over
      the one at visible ones;
    - common_drift: variance of the per-frame median of the one-frame increment error;
    - flicker: variance over frames of the source's per-frame median log error (minus the
      scene's mean: a constant scale is not flicker), less the variance that the median of the
      frame's samples has without any flicker (pi/2 Var / n); 0 when that explains it all (a
      depth camera: the global-scale step is then off and cannot take a common drift of the
      ratios for flicker);
    - fault_noise, fault_prob: the tail of the one-frame increment errors at visible frames
      (`failure_mixture`: fraction p, variance v beyond the core): fault_noise v, and the start
      probability that gives the failure state the stationary fraction p when it ends at
      `FAULT_END` per frame, p FAULT_END / (1 - p);
    - depth_noise: robust variance of a sample's log error after the frame's median is
      removed. The error's semivariogram along the track, gamma(k) = white + bias (1 - corr^k),
      k = 1..`max_lag`, is fitted too and returned in stats["source_error"]; the presets keep
      `depth_bias` 0 (the scalar filter): with the fitted bias state the gain stays near 0.3 (a
      monocular source's error changes by ~5 % from frame to frame), which shows as jitter
      (on the training world 2.4x the scalar filter's, 5.8x the offline piecewise median's).
    Returns (params, stats) with the number of values behind each figure in stats."""
    base = base if base is not None else FusionParams()
    inc1_v, inc1_o, incl, common, flick, resid, resid_d, med_var = [], [], [], [], [], [], [], []
    semi: dict[int, list[np.ndarray]] = {k: [] for k in range(1, max_lag + 1)}
    for d in data:
        ratio = np.asarray(d.ratio, np.float64)
        vis = np.asarray(d.vis, bool)
        with np.errstate(invalid="ignore", divide="ignore"):
            lr = np.log(ratio)
            ld = np.log(np.asarray(d.depth, np.float64))
            ls = np.log(np.asarray(d.samples, np.float64))
        e = np.diff(lr, axis=0) - np.diff(ld, axis=0)   # (T-1, N) one-frame increment errors
        ok = np.isfinite(e)
        inc1_v.append(e[ok & vis[1:]])
        inc1_o.append(e[ok & ~vis[1:]])
        for row, m in zip(e, ok & vis[1:]):
            if m.sum() >= base.min_tracks:
                common.append(np.median(row[m]))
        if lr.shape[0] > lag:
            el = (lr[lag:] - lr[:-lag]) - (ld[lag:] - ld[:-lag])
            incl.append(el[np.isfinite(el) & vis[lag:] & vis[:-lag]])
        err = ls - ld                                    # (T, N) source log error
        good = vis & np.isfinite(err)
        g = np.array([np.median(err[t][good[t]]) if good[t].sum() >= base.min_tracks else np.nan
                      for t in range(err.shape[0])])
        res = np.where(good & np.isfinite(g)[:, None], err - g[:, None], np.nan)
        if np.isfinite(g).sum() >= 2:
            flick.append(g[np.isfinite(g)] - np.mean(g[np.isfinite(g)]))
            # the frame's median of n samples varies by pi/2 Var / n without any flicker
            med_var.extend(MEDIAN_VAR * _robust_var(res[t]) / good[t].sum() for t in np.flatnonzero(np.isfinite(g)))
        resid.append(res[np.isfinite(res)])
        resid_d.append(np.asarray(d.samples, np.float64)[np.isfinite(res)])
        for k in semi:
            if res.shape[0] > k:
                dk = res[k:] - res[:-k]
                semi[k].append(dk[np.isfinite(dk)])
    cat = lambda xs: np.concatenate(xs) if xs else np.zeros(0)  # noqa: E731
    inc1_v, inc1_o, incl, flick, resid, resid_d = (cat(inc1_v), cat(inc1_o), cat(incl), cat(flick), cat(resid),
                                                   cat(resid_d))
    common = np.asarray(common)
    if inc1_v.size < 10 or resid.size < 10:
        raise ValueError("too few frames with ratios and samples to fit the fusion's noise levels")
    q1 = _robust_var(inc1_v)
    q = _robust_var(incl) / lag if incl.size >= 10 else q1
    q_occ = q * (_robust_var(inc1_o) / q1) if inc1_o.size >= 10 and q1 > 0 else 2.0 * q
    lags = np.array([k for k in semi if cat(semi[k]).size >= 10])
    gam = np.array([_robust_var(cat(semi[k])) / 2.0 for k in lags])
    if lags.size >= 3:
        white, bias, corr = semivariogram_fit(lags, gam)
    else:
        white, bias, corr = _robust_var(resid), 0.0, 0.0
    r0, r2, bins = depth_noise_vs_depth(resid, resid_d)
    tail, tail_var = failure_mixture(inc1_v, q1)
    params = replace(base, ratio_noise=max(q, 1e-8), ratio_noise_occluded=max(q_occ, q, 1e-8),
                     depth_noise=max(_robust_var(resid), 1e-8), depth_bias=0.0, depth_bias_corr=0.0,
                     flicker=max(float(np.var(flick)) - float(np.nanmean(med_var)), 0.0) if flick.size >= 2 else 0.0,
                     common_drift=float(np.var(common)) if common.size >= 2 else 0.0,
                     fault_noise=tail_var, fault_prob=tail * FAULT_END / (1.0 - tail) if tail_var > 0 else base.fault_prob)
    stats = {"increments_visible": int(inc1_v.size), "increments_occluded": int(inc1_o.size),
             "frames": int(flick.size), "samples": int(resid.size),
             "increment_tail": {"fraction": tail, "variance": tail_var, "core": q1},
             "depth_noise_vs_depth": {"at_0m": r0, "per_m2": r2, "bins": bins},
             "source_error": {"white": white, "bias": bias, "corr": corr,
                              "semivariogram": {int(k): float(v) for k, v in zip(lags, gam)}}}
    return params, stats


_PIXEL_THRESHOLDS = np.array([1, 2, 4, 8, 16]) / 256.0


def proxy_scores(depth: np.ndarray, d: FitSample) -> tuple[float, float, float]:
    """Quick stand-ins of the bench's depth metrics on one fit scene: (APD-like fraction of
    visible frames within the relative depth thresholds 1..16 / 256 after per-track anchoring
    at the track's first visible frame, the same after one median factor per scene, mean
    |second difference| of the log depth error). A missing depth is never within."""
    with np.errstate(invalid="ignore", divide="ignore"):
        ld = np.log(np.asarray(d.depth, np.float64))
        x = np.log(np.asarray(depth, np.float64))
    known = np.isfinite(np.asarray(d.ratio)) & np.asarray(d.vis, bool)
    if not known.any():
        return float("nan"), float("nan"), float("nan")
    first = np.argmax(known, axis=0)
    n = np.arange(x.shape[1])
    e_pt = np.nan_to_num((x - x[first, n]) - (ld - ld[first, n]), nan=9.0)
    off = np.nanmedian(np.where(known & np.isfinite(x), x - ld, np.nan))
    e_md = np.nan_to_num(x - ld - off, nan=9.0)
    within = lambda e: float(np.mean([(np.abs(e[known]) < th).mean() for th in _PIXEL_THRESHOLDS]))  # noqa: E731
    a = (x[2:] - 2 * x[1:-1] + x[:-2]) - (ld[2:] - 2 * ld[1:-1] + ld[:-2])
    m = known[2:] & known[1:-1] & known[:-2] & np.isfinite(a)
    return within(e_pt), within(e_md), float(np.mean(np.abs(a[m]))) if m.any() else float("nan")


def tune_fusion_params(data: list[FitSample], params: FusionParams, window: int = DEFAULTS.window,
                       stride: int = DEFAULTS.stride,
                       smoothing=(1.0, 0.5, 0.25, 0.1, 0.05, 0.02, 0.01, 0.005, 0.002, 0.001), ratio_scale=(1.0, 2.0, 4.0),
                       lookahead=(True, False), publish_ahead=(False, True), adaptive: bool = True,
                       failure=(False, True), depth_model: dict | None = None,
                       max_tc_ratio: float | None = None) -> tuple[FusionParams, list[dict]]:
    """The choices that the noise levels do not settle, by the training scenes' `proxy_scores`:
    the published level's `smoothing`, a factor on the measured ratio noise (the increments'
    errors are heavy-tailed: their robust variance understates them), and whether every track
    starts from the look-ahead, whether the published level weighs the look-ahead's samples, whether
    the ratio noise adapts to the stream (`adaptive`, tried when `adaptive`), whether a track's
    ratios may fail (the measured `fault_noise`, or 0; tried when it is > 0); with `depth_model` {"at_0m": c0, "per_m2": c1} (the fit's
    `depth_noise_vs_depth`) also whether the sample noise grows with depth (depth_noise c0,
    depth_noise_z2 c1) or is one variance. Picks the highest mean of the two APD-like scores;
    with `max_tc_ratio`, among the candidates whose proxy TC is at most that fraction of the
    depth source's own (the samples published as they are; "tc_ratio" in the rows), and the
    smoothest candidate when none is.
    Returns (params, one row per candidate)."""
    tc_source = float(np.nanmean([proxy_scores(d.samples, d)[2] for d in data]))
    rows, best, best_score, feasible = [], params, -1.0, False
    noise_models = [(params.depth_noise, 0.0)]                          # one variance at every depth
    if depth_model is not None and depth_model.get("per_m2", 0.0) > 0:
        noise_models.append((max(float(depth_model["at_0m"]), 1e-8), float(depth_model["per_m2"])))
    # the adaptive filter finds its own factor on the ratio noise: it starts from the measured one
    noise = [(False, qs) for qs in ratio_scale] + [(True, 1.0)] * bool(adaptive)
    fails = [f for f in failure if not f or params.fault_noise > 0] or [False]
    grid = [(a, qs, ad, la, pa, nm, fl) for a in smoothing for ad, qs in noise for la in lookahead
            for pa in publish_ahead for nm in noise_models for fl in fails]
    cands = [replace(params, smoothing=float(a), ratio_noise=params.ratio_noise * qs,
                     ratio_noise_occluded=params.ratio_noise_occluded * qs, lookahead=bool(la),
                     publish_ahead=bool(pa), adaptive=bool(ad), depth_noise=r0, depth_noise_z2=r2,
                     fault_noise=params.fault_noise if fl else 0.0)
             for a, qs, ad, la, pa, (r0, r2), fl in grid]
    for p, (a, qs, ad, la, pa, (r0, r2), fl) in zip(cands, grid):
        sc = np.array([proxy_scores(fuse_tracks(d.ratio, d.vis, d.samples, p, window=window, stride=stride), d)
                       for d in data])
        pt, md, tc = np.nanmean(sc, axis=0)
        rows.append({"smoothing": float(a), "ratio_scale": float(qs), "adaptive": bool(ad), "lookahead": bool(la),
                     "publish_ahead": bool(pa), "depth_noise": r0, "depth_noise_z2": r2, "failure": bool(fl),
                     "apd_traj": float(pt), "apd_median": float(md), "tc_log": float(tc),
                     "tc_ratio": float(tc / tc_source)})
        ok = max_tc_ratio is None or tc / tc_source <= max_tc_ratio   # NaN (no triples) never is
        if ok and (not feasible or (pt + md) / 2 > best_score):
            best, best_score, feasible = p, (pt + md) / 2, True
    if not feasible:  # nothing meets the TC bound: the smoothest candidate
        best = cands[int(np.argmin([r["tc_log"] for r in rows]))]
    return best, rows
