"""Causal fusion of chained depth ratios with a metric depth source (the node's `/points`).

The chained ratios (Eq. 9) give each track's depth *change*: precise from frame to frame, but
drifting slowly. The depth source (a depth camera, a monocular depth network) gives its *level*:
unbiased over time, noisy per frame, with holes. `CausalFusion` combines the two, frame by
frame, in log depth:

1. **Prediction.** Each track's log depth x is a filtered state (a Kalman filter per track):
   x(t) = x(t-1) + [log r(t) - log r(t-1)], its variance grows by q, the variance of one frame's
   ratio increment error (`ratio_noise`; `ratio_noise_occluded` while the track is occluded:
   the network's guess there is worse). The depth source's error at a track is not white: a
   monocular network's smooth spatial error stays with the track for many frames. The filter's
   second state b is that slowly varying error, an AR(1) process of variance `depth_bias` and
   correlation `depth_bias_corr` per frame; a sample is log s = x + b + w, with w white of
   variance `depth_noise`. (With `depth_bias` 0 this is the scalar filter on x alone.) A new
   sample therefore corrects the level only as far as it brings new information: at the rate
   the source's error decorrelates, not at the rate samples arrive.
2. **Global scale of the frame.** A monocular network's error has a part common to the whole
   frame (scale flicker). Across all tracks of the frame that have a state and a valid sample,
   g(t) = median_i(log s_i(t) - x_i(t)) is the frame's common innovation: flicker plus the slow
   common offset c between the states and the source. c is a random walk (variance
   `common_drift` per frame) seen through g with noise `flicker` (+ the median's own
   variance); a scalar Kalman filter tracks it, and the frame's flicker f(t) = g(t) - c(t) is
   removed from every sample before it corrects any track: log s'_i = log s_i - f(t). A depth
   camera has no flicker (`flicker` 0): then f = 0.
3. **Correction.** Each visible track with a valid sample: innovation v = log s' - x - b,
   S = H P H' + R with H = [1, 1], gains K = P H' / S (the standard Kalman update of [x, b]).
   Samples further than `huber` standard deviations from the prediction count with a Huber
   weight (R inflated by |v| / (huber sqrt(S))): edges and holes give outliers. With
   `adaptive`, the ratio noise q is scaled by a factor of the stream (covariance matching):
   each frame moves it by the ratio of the median of v^2 / S over the frame's tracks to its
   expected value (the chi-square median), at rate `ADAPT_RATE` in log, within `ADAPT_RANGE`.
   Where the model's ratios are worse than on the training world (a scene unlike it), the filter
   leans on the depth source; where they are better, on the ratios.
   **Failing ratios** (`fault_noise` > 0). The gate assumes the prediction is right and the sample
   wrong; when a track's ratios miss its depth change (a car overtaking fast, which the model
   sees as standing still), that keeps the track on its wrong ratios however far the samples
   say it has gone. So each track also has a probability that its ratios fail, a two-state
   Markov chain (start `fault_prob` per frame, end `FAULT_END`): failing, the depth moves by
   `fault_noise` per frame more than the ratios say. Each innovation updates it by its
   likelihood in either state; not failing, a sample may still be an isolated outlier
   (`OUTLIER_PROB`), so one broken frame does not make a failure, a run of samples on one
   side does. The prediction's variance grows by that probability times `fault_noise` before
   the gate, and the published level's low-pass (`smoothing`) lets the filter's corrections
   through as far as the ratios fail.
   Both are measured on the training world: the tail of the ratio increments' errors
   (`fusion_fitting.failure_mixture`).
4. **Start.** A track's state starts at its first frame with a valid sample (global-scale
   corrected): x = log s', b = 0, with the covariance of that one sample (Var x =
   `depth_bias` + `depth_noise`, Cov(x, b) = -`depth_bias`). Until then it has no estimate:
   NaN (no point is published).
5. **Publish.** The streaming lifter decides frame t when the window holding it has run, so
   the samples of up to W-1-(t mod S) later frames have arrived. With `publish_ahead` they are
   carried back to t by the window's ratios (`lookahead_init(after=True)`) and combined with
   the state by inverse variance for what is published at t; the state is not corrected by
   them (it stays causal and no sample counts twice). No extra latency.

The noise levels are measured on the training world (`fusion_fitting.fit_fusion_params`, the command
`python -m seurat_ros.model.lifting.fusion_fit`) for each kind of depth source and shipped in `model/weights/fusion.json`;
`FusionParams.preset("mono" | "camera")` reads them.

Shapes: K tracks at a frame, C slots of state (`ensure` grows, `clear` frees).
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Mapping

import numpy as np

from seurat_ros.errors import ConfigError

#: fitted presets (written by `python -m seurat_ros.model.lifting.fusion_fit`)
FUSION_FILE = Path(__file__).resolve().parent.parent / "weights" / "fusion.json"
#: kinds of depth source with a fitted preset
DEPTH_KINDS = ("mono", "camera")
#: the switches among the fusion parameters
BOOL_PARAMS = ("lookahead", "publish_ahead", "adaptive")
#: variance of the median of n normal samples of variance V: MEDIAN_VAR V / n (large n)
MEDIAN_VAR = np.pi / 2
#: median of a chi-square variable of one degree of freedom: that of v^2 / S when S is right
CHI2_1_MEDIAN = 0.4549364
#: depth samples at or beyond this (metres) are invalid (their variance would overflow)
MAX_SAMPLE = 1e12
#: per-frame rate and range of the adaptive factor on the ratio noise
ADAPT_RATE, ADAPT_RANGE = 0.1, (0.1, 1000.0)
#: the ratio-failure state (`fault_noise`): probability per frame that a failure ends, and the
#: isolated outlier sample it is told apart from (prior probability, variance in log depth)
FAULT_END, OUTLIER_PROB, OUTLIER_VAR = 0.1, 0.05, 1.0


def log_normal(x2: np.ndarray, var) -> np.ndarray:
    """Log density of a zero-mean normal of variance var at values whose squares are x2."""
    return -0.5 * (np.log(2.0 * np.pi * var) + x2 / var)


@dataclass(frozen=True)
class FusionParams:
    """Noise levels of the fusion (variances in log depth, per frame)."""

    # defaults: a monocular-like filter; the fitted presets (`preset`) are in model/weights/fusion.json
    ratio_noise: float = 3.2e-5          # q: one frame's log-ratio increment error, visible track
    ratio_noise_occluded: float = 6.0e-4  # q while the track is occluded
    depth_noise: float = 6.5e-3          # R: a sample's log error (after the global scale) ...
    depth_noise_z2: float = 1.0e-6       # ... grows by this x (depth in m)^2 (a depth camera's noise ~ z^2)
    depth_bias: float = 0.0              # variance of a slowly varying part of the source's error (0: none)
    depth_bias_corr: float = 0.0         # its correlation from one frame to the next
    flicker: float = 3.7e-3              # variance of the frame's global log scale (0: none)
    common_drift: float = 1.6e-5         # per-frame variance of the slow common offset
    lookahead: bool = True               # every track starts from the look-ahead (False: only those
                                         # without a valid sample at their first frame)
    smoothing: float = 0.01              # a in (0, 1]: the published level follows the filter's at rate a
    publish_ahead: bool = True           # the published level also weighs the samples already received
                                         # after the frame (carried back by the ratios; the state stays causal)
    adaptive: bool = True                # scale the ratio noise by how the stream's innovations fit it
    huber: float = 2.5                   # outlier gate, in standard deviations of the innovation
    min_tracks: int = 8                  # tracks needed to estimate a frame's global scale
    fault_noise: float = 0.0             # per-frame variance of the depth change a track's ratios miss
                                         # while they fail (a fast independent motion; 0: no such state)
    fault_prob: float = 0.01             # prior probability per frame that a track's ratios start to fail

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool):
                continue
            if not (np.isfinite(v) and v >= 0):
                raise ConfigError(f"fusion parameter {f.name}={v} must be finite and >= 0")
        if self.depth_noise <= 0:
            raise ConfigError(f"depth_noise={self.depth_noise} must be > 0")
        if self.depth_bias_corr > 1:
            raise ConfigError(f"depth_bias_corr={self.depth_bias_corr} must be in [0, 1]")
        if not 0 < self.smoothing <= 1:
            raise ConfigError(f"smoothing={self.smoothing} must be in (0, 1]")
        if self.huber <= 0:
            raise ConfigError(f"huber={self.huber} must be > 0")
        if int(self.min_tracks) < 1:
            raise ConfigError(f"min_tracks={self.min_tracks} must be >= 1")
        if self.fault_prob > 1:
            raise ConfigError(f"fault_prob={self.fault_prob} must be in [0, 1]")

    @classmethod
    def preset(cls, kind: str = "mono", path: str | Path | None = None, **overrides) -> "FusionParams":
        """The fitted noise levels of a kind of depth source ("mono" or "camera") from
        `path` (default: the shipped `model/weights/fusion.json`), with `overrides` (a value of
        None or <= 0 keeps the preset's)."""
        if kind not in DEPTH_KINDS:
            raise ConfigError(f"depth source kind {kind!r} is not one of {', '.join(DEPTH_KINDS)}")
        presets = load_presets(path)
        base = cls(**presets[kind]) if kind in presets else cls()
        kw = {k: v for k, v in overrides.items() if v is not None and v > 0}
        return replace(base, **kw) if kw else base


def shipped_fusion_file() -> Path:
    """The fitted presets beside the shipped weights: the source tree's, else an install's
    (<prefix>/share/seurat_ros/weights, where `seurat_ros.model.shipped` finds the weights)."""
    if FUSION_FILE.is_file():
        return FUSION_FILE
    from seurat_ros.model.shipped import default_weights

    return default_weights().parent / "fusion.json"


def load_presets(path: str | Path | None = None) -> dict[str, dict]:
    """{kind: {parameter: value}} from a fusion JSON (missing file: {})."""
    p = Path(path) if path is not None else shipped_fusion_file()
    if not p.is_file():
        if path is not None:
            raise FileNotFoundError(f"no fusion parameters at {p}")
        return {}
    data = json.loads(p.read_text())
    names = {f.name for f in fields(FusionParams)}
    out = {}
    for kind, vals in data.get("presets", {}).items():
        out[kind] = {k: (int(v) if k == "min_tracks" else bool(v) if k in BOOL_PARAMS else float(v))
                     for k, v in vals.items() if k in names}
    return out


class CausalFusion:
    """Per-track Kalman filters on log depth, fed frame by frame (see the module docstring).

    State is indexed by slot (`ensure` grows it, `clear` resets slots); `step` is called once
    per frame with the tracks known at that frame, in frame order."""

    def __init__(self, params: FusionParams | None = None):
        self.params = params if params is not None else FusionParams()
        self._x = np.zeros(0)                 # (C,) log depth
        self._b = np.zeros(0)                 # (C,) the source's slowly varying log error at the track
        self._p = np.zeros((0, 3))            # (C, 3) covariance of (x, b): Pxx, Pxb, Pbb
        self._lr = np.zeros(0)                # (C,) log ratio at the last step
        self._has = np.zeros(0, bool)         # (C,) the track has a depth estimate
        self._y = np.zeros(0)                 # (C,) published log depth
        self._pf = np.zeros(0)                # (C,) probability that the track's ratios fail (`fault_noise`)
        self._c = 0.0                         # common offset source - states (log)
        self._pc = float(self.params.flicker)  # its variance
        self.ratio_scale = 1.0                # the adaptive factor on the ratio noise (1 unless `adaptive`)
        self.last_flicker = 0.0               # f(t) of the last frame (diagnostics, tests)
        self.outliers = 0                     # samples down-weighted by the Huber gate

    @property
    def capacity(self) -> int:
        return int(self._x.size)

    def ensure(self, capacity: int) -> None:
        extra = int(capacity) - self.capacity
        if extra <= 0:
            return
        self._x = np.concatenate([self._x, np.zeros(extra)])
        self._b = np.concatenate([self._b, np.zeros(extra)])
        self._p = np.concatenate([self._p, np.zeros((extra, 3))])
        self._lr = np.concatenate([self._lr, np.zeros(extra)])
        self._has = np.concatenate([self._has, np.zeros(extra, bool)])
        self._y = np.concatenate([self._y, np.zeros(extra)])
        self._pf = np.concatenate([self._pf, np.zeros(extra)])

    def clear(self, slots: np.ndarray) -> None:
        self._has[np.asarray(slots, dtype=np.int64)] = False

    def fault_probability(self, slots: np.ndarray) -> np.ndarray:
        """(K,) probability that the ratios of the tracks in `slots` fail (0 without `fault_noise`; a
        track is reset when it starts, so a cleared slot keeps its last value until reused)."""
        return self._pf[np.asarray(slots, dtype=np.int64)].copy()

    def has(self, slots: np.ndarray) -> np.ndarray:
        """(K,) bool: the tracks in `slots` have a depth estimate."""
        return self._has[np.asarray(slots, dtype=np.int64)].copy()

    def step(self, slots: np.ndarray, ratio: np.ndarray, vis: np.ndarray, samples: np.ndarray,
             init: np.ndarray | None = None, init_var: np.ndarray | None = None,
             ahead: np.ndarray | None = None, ahead_var: np.ndarray | None = None) -> np.ndarray:
        """One frame: slots (K,) unique, ratio (K,) chained ratio to the track's first frame,
        vis (K,) bool, samples (K,) depth source at the track in metres (NaN / <= 0 invalid)
        -> depth (K,) float64 metres, NaN where the track has no estimate yet.

        init (K,) metres, init_var (K,) its log variance: where finite, a track without a
        state starts from `init` (`lookahead_init`: the samples of this frame and of the frames
        already received after it, carried back to this frame by the window's ratios - the
        streaming lifter's look-ahead, no extra latency) instead of this frame's one sample.
        ahead (K,) metres, ahead_var (K,): with `publish_ahead`, the samples of the frames
        received after this one carried back to it (`lookahead_init` over those frames): the
        published depth of a track with a state is its filtered state combined with them by
        inverse variance (Huber-gated like a sample). The state itself is not corrected by them,
        so the filter stays causal and no sample counts twice."""
        prm = self.params
        slots = np.asarray(slots, dtype=np.int64)
        ratio = np.asarray(ratio, dtype=np.float64)
        samples = np.asarray(samples, dtype=np.float64)
        vis = np.asarray(vis, dtype=bool)
        with np.errstate(invalid="ignore", divide="ignore"):
            lr_ok = np.isfinite(ratio) & (ratio > 0)
            lr = np.where(lr_ok, np.log(np.where(lr_ok, ratio, 1.0)), 0.0)
            z_ok = vis & np.isfinite(samples) & (samples > 0) & (samples < MAX_SAMPLE)
            z = np.where(z_ok, np.log(np.where(z_ok, samples, 1.0)), 0.0)
        has = self._has[slots]
        rho, vb = prm.depth_bias_corr, prm.depth_bias
        r = prm.depth_noise + prm.depth_noise_z2 * np.where(z_ok, samples, 0.0) ** 2   # (K,) per sample
        # 1. prediction by the ratio increments; the source's error decorrelates
        dl = np.where(has & lr_ok, lr - self._lr[slots], 0.0)
        x = self._x[slots] + dl
        y = self._y[slots] + dl
        b_prev = self._b[slots]
        b = rho * b_prev
        pxx = self._p[slots, 0] + self.ratio_scale * np.where(vis, prm.ratio_noise, prm.ratio_noise_occluded)
        pxb = rho * self._p[slots, 1]
        pbb = rho * rho * self._p[slots, 2] + (1.0 - rho * rho) * vb
        self._lr[slots] = np.where(lr_ok, lr, self._lr[slots])
        # 2. the frame's global scale (flicker), from every track with a state and a sample
        meas = has & z_ok
        f = 0.0
        if prm.flicker > 0:
            self._pc += prm.common_drift
            if has.any():
                # the predicted samples x + b of the tracks moved by (rho - 1) b: the common
                # offset to the source moved the other way
                self._c += float(np.median((1.0 - rho) * b_prev[has]))
            n = int(meas.sum())
            if n >= prm.min_tracks:
                g = float(np.median(z[meas] - x[meas] - b[meas]))
                # variance of the median of n innovations of variance ~ S
                s_mean = float(np.mean(pxx[meas] + 2 * pxb[meas] + pbb[meas] + r[meas]))
                var_g = prm.flicker + MEDIAN_VAR * s_mean / n
                k = self._pc / (self._pc + var_g)
                self._c += k * (g - self._c)
                self._pc *= 1.0 - k
                f = g - self._c
        self.last_flicker = f
        zc = z - f
        # 3. correction of the tracks with a state: z = x + b + w
        v = zc - x - b
        s = pxx + 2.0 * pxb + pbb + r
        if prm.adaptive and int(meas.sum()) >= prm.min_tracks:
            # covariance matching: the median normalised innovation of the frame's tracks says
            # whether the ratios drift more (or less) than the fitted noise allows
            fit = float(np.median(v[meas] ** 2 / s[meas])) / CHI2_1_MEDIAN
            if np.isfinite(fit) and fit > 0:
                self.ratio_scale = float(np.clip(self.ratio_scale * fit ** ADAPT_RATE, *ADAPT_RANGE))
        pf = np.zeros_like(v)
        if prm.fault_noise > 0:
            pf = self._fault_posterior(self._pf[slots], v, s, meas)
            pxx = pxx + pf * prm.fault_noise
            s = s + pf * prm.fault_noise
        sd = np.sqrt(s)
        big = meas & (np.abs(v) > prm.huber * sd)
        w = np.ones_like(v)
        w[big] = prm.huber * sd[big] / np.abs(v[big])
        self.outliers += int(big.sum())
        s_eff = s + r * (1.0 / w - 1.0)
        kx = np.where(meas, (pxx + pxb) / s_eff, 0.0)
        kb = np.where(meas, (pxb + pbb) / s_eff, 0.0)
        x = x + kx * v
        b = b + kb * v
        pxx, pxb, pbb = pxx - kx * kx * s_eff, pxb - kx * kb * s_eff, pbb - kb * kb * s_eff
        if prm.flicker > 0 and meas.any():
            # the states absorbed part of the common offset
            self._c -= float(np.median(((kx + kb) * v)[meas]))
        # 4. start tracks with their first valid sample (or the look-ahead's median)
        x0, r0 = zc, r
        new = ~has & z_ok
        if init is not None:
            with np.errstate(invalid="ignore", divide="ignore"):
                hint = np.isfinite(init) & (np.asarray(init) > 0) & ~has
                if not prm.lookahead:
                    hint &= ~z_ok
                iv = np.asarray(init_var if init_var is not None else r, np.float64)
                x0 = np.where(hint, np.log(np.where(hint, init, 1.0)) - f, x0)
                r0 = np.where(hint, np.minimum(iv, r), r0)
            new = new | hint
        x = np.where(new, x0, x)
        b = np.where(new, 0.0, b)
        pxx = np.where(new, vb + r0, pxx)
        pxb = np.where(new, -vb, pxb)
        pbb = np.where(new, vb, pbb)
        has = has | new
        pf = np.where(new, 0.0, pf)
        # what is published: the state, with the look-ahead's samples when there are any
        xp = x
        if prm.publish_ahead and ahead is not None:
            with np.errstate(invalid="ignore", divide="ignore"):
                a_ok = has & ~new & np.isfinite(ahead) & (np.asarray(ahead) > 0) & np.isfinite(ahead_var)
                ya = np.log(np.where(a_ok, ahead, 1.0))
                va = np.where(a_ok, np.asarray(ahead_var, np.float64), np.inf)
                d = ya - x
                sd_a = np.sqrt(pxx + va)
                far = a_ok & (np.abs(d) > prm.huber * sd_a)
                va = np.where(far, (pxx + va) * np.abs(d) / (prm.huber * sd_a) - pxx, va)
                xp = np.where(a_ok, x + pxx / (pxx + va) * d, x)
        # the published level follows that through a first-order low-pass (ratio changes pass
        # at once): corrections become ramps instead of steps; as far as the track's ratios
        # fail, it follows the filter
        a = prm.smoothing + pf * (1.0 - prm.smoothing)
        y = np.where(new, x, y + a * (xp - y))
        self._x[slots], self._b[slots], self._has[slots], self._y[slots] = x, b, has, y
        self._pf[slots] = np.where(has, pf, 0.0)
        self._p[slots] = np.stack([pxx, pxb, pbb], axis=1)
        with np.errstate(over="ignore"):
            out = np.where(has, np.exp(np.clip(y, -30.0, 30.0)), np.nan)
        return out

    def _fault_posterior(self, prev: np.ndarray, v: np.ndarray, s: np.ndarray, meas: np.ndarray) -> np.ndarray:
        """(K,) probability that each track's ratios fail at this frame: a two-state Markov chain
        (start `fault_prob`, end `FAULT_END` per frame) updated by the innovation v (K,) of
        predicted variance s (K,) where `meas`. Failing, the depth moves by `fault_noise` more
        than the ratios say (v ~ N(0, s + fault_noise)); not failing, v ~ N(0, s), or with
        probability `OUTLIER_PROB` a sample is an isolated outlier (N(0, s + `OUTLIER_VAR`)). One
        outlier looks alike in both; a failure persists, so a run of them tells it apart."""
        prm = self.params
        prior = prev * (1.0 - FAULT_END) + (1.0 - prev) * prm.fault_prob

        v2 = v * v
        l_ok = np.logaddexp(np.log1p(-OUTLIER_PROB) + log_normal(v2, s),
                            np.log(OUTLIER_PROB) + log_normal(v2, s + OUTLIER_VAR))
        with np.errstate(divide="ignore"):
            l_fail = np.log(prior) + log_normal(v2, s + prm.fault_noise)
            l_ok = np.log1p(-prior) + l_ok
        post = np.exp(l_fail - np.logaddexp(l_fail, l_ok))
        return np.where(meas, post, prior)


def lookahead_init(ratio: np.ndarray, vis: np.ndarray, samples: np.ndarray, t: int, hi: int,
                   params: FusionParams | None = None, after: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(init (N,) metres, var (N,)): each track's depth at frame t from the valid samples of
    frames t..hi-1 carried back to frame t by the ratios, y(b) = log s(b) - log r(b) + log r(t),
    each of variance depth_noise (+ depth_noise_z2 s(b)^2) + ratio_noise (b - t): their inverse-variance weighted mean
    after those further than `huber` standard deviations from the median are dropped, and its
    variance (NaN, inf: no valid sample). ratio, vis, samples (L, N), frames 0..L-1 of a window.
    after: only the frames after t (t+1..hi-1; the `publish_ahead` measurement), each sample's
    variance also counting the frame's global scale (`flicker`), which is not removed from them."""
    prm = params if params is not None else FusionParams()
    r = np.asarray(ratio[t:hi], np.float64)
    s = np.asarray(samples[t:hi], np.float64)
    n = r.shape[1]
    init, var = np.full(n, np.nan), np.full(n, np.inf)
    if r.shape[0] == 0 or n == 0:
        return init, var
    with np.errstate(invalid="ignore", divide="ignore"):
        r0 = r[0]
        ok = (np.asarray(vis[t:hi], bool) & np.isfinite(s) & (s > 0) & np.isfinite(r) & (r > 0)
              & (np.isfinite(r0) & (r0 > 0))[None, :])
        if after:
            ok[0] = False
        y = np.where(ok, np.log(np.where(ok, s, 1.0)) - np.log(np.where(ok, r, 1.0))
                     + np.log(np.where(np.isfinite(r0) & (r0 > 0), r0, 1.0))[None, :], np.nan)
    cols = np.flatnonzero(ok.any(axis=0))
    if cols.size == 0:
        return init, var
    y, ok = y[:, cols], ok[:, cols]
    v = (prm.depth_noise + (prm.flicker if after else 0.0)
         + prm.depth_noise_z2 * np.where(ok, s[:, cols], 0.0) ** 2
         + prm.ratio_noise * np.arange(y.shape[0], dtype=np.float64)[:, None])                 # (L, n)
    med = np.nanmedian(y, axis=0)
    ok &= np.abs(np.nan_to_num(y - med[None, :])) <= prm.huber * np.sqrt(v)
    ok[np.nanargmin(np.where(np.isfinite(y), np.abs(y - med[None, :]), np.inf), axis=0), np.arange(cols.size)] = True
    w = np.where(ok, 1.0 / v, 0.0)
    sw = w.sum(axis=0)
    init[cols] = np.exp((w * np.nan_to_num(y)).sum(axis=0) / sw)
    var[cols] = 1.0 / sw
    return init, var


def fuse_tracks(ratio: np.ndarray, vis: np.ndarray, samples: np.ndarray, params: FusionParams | None = None,
                known: np.ndarray | None = None, window: int = 0, stride: int = 0) -> np.ndarray:
    """`CausalFusion` over whole arrays: ratio, vis, samples (T, N) -> depth (T, N) (NaN: no
    estimate; frames not `known`, default ratio finite, are NaN and skipped). window, stride
    > 0: the look-ahead of the streaming lifter (frame t is decided when frame
    (t // stride) * stride + window - 1 has arrived), with the final ratios."""
    ratio = np.asarray(ratio, dtype=np.float64)
    known = np.isfinite(ratio) if known is None else np.asarray(known, bool)
    t, n = ratio.shape
    fu = CausalFusion(params)
    fu.ensure(n)
    out = np.full((t, n), np.nan)
    vis, samples = np.asarray(vis), np.asarray(samples)
    for i in range(t):
        cols = np.flatnonzero(known[i])
        init = n0 = ahead = a_var = None
        if window > 0 and stride > 0:
            hi = min(t, (i // stride) * stride + window)
            init, n0 = lookahead_init(ratio[:, cols], vis[:, cols], samples[:, cols], i, hi, fu.params)
            if fu.params.publish_ahead:
                ahead, a_var = lookahead_init(ratio[:, cols], vis[:, cols], samples[:, cols], i, hi, fu.params,
                                              after=True)
        out[i, cols] = fu.step(cols, ratio[i, cols], vis[i, cols], samples[i, cols], init, n0, ahead, a_var)
    return out


def write_presets(path: str | Path, presets: Mapping[str, FusionParams], meta: Mapping | None = None) -> dict:
    """Write {kind: params} (and `meta`: how they were fitted) as a fusion JSON; returns the document
    written ({"meta": ..., "presets": {kind: {field: value}}})."""
    doc = {"meta": dict(meta or {}), "presets": {k: asdict(v) for k, v in presets.items()}}
    Path(path).write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")
    return doc
