"""The causal fusion of chained ratios with a depth source (seurat_ros.model.lifting.fusion), the depth
sources (seurat_ros.model.depth_sources) and the lifter's /points invariants."""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from seurat_ros.model.depth_sources import DepthCameraModel, depth_camera, scene_with_depth, to_16uc1
from seurat_ros.model.lifting.fusion import (
    FAULT_END,
    FUSION_FILE,
    CausalFusion,
    FusionParams,
    fuse_tracks,
    load_presets,
    lookahead_init,
)
from seurat_ros.model.lifting.fusion_fitting import (FitSample, failure_mixture, fit_fusion_params, load_fit_samples,
                                                    save_fit_samples, tune_fusion_params)

def scalar_filter(**kw) -> FusionParams:
    """The scalar filter these tests were written for: no publish-ahead, no adaptive noise, the
    published level at rate 0.1, whatever the shipped defaults are (`kw` override)."""
    return FusionParams(**{"publish_ahead": False, "adaptive": False, "depth_noise_z2": 4.2e-6, "smoothing": 0.1,
                           **kw})


MONO = scalar_filter(ratio_noise=4e-5, ratio_noise_occluded=7e-4, depth_noise=8e-3, flicker=3.6e-3,
                    common_drift=2.5e-5, smoothing=1.0)


def world(seed=0, t=40, n=300, flicker=0.06, noise=0.09, ratio_noise=0.0, holes=0.0):
    """True log depth (T, N), exact or noisy chained ratios, a source with per-frame flicker and
    white per-sample noise, visibility all True."""
    rng = np.random.default_rng(seed)
    ld0 = rng.uniform(np.log(2.0), np.log(10.0), n)
    steps = rng.normal(0.0, 0.02, (t, n))
    steps[0] = 0
    ld = ld0[None] + np.cumsum(steps, axis=0)
    lr = ld - ld[:1] + np.cumsum(rng.normal(0.0, ratio_noise, (t, n)), axis=0) * (ratio_noise > 0)
    f = rng.normal(0.0, flicker, t)
    src = np.exp(ld + f[:, None] + rng.normal(0.0, noise, (t, n)))
    if holes:
        src[rng.random((t, n)) < holes] = np.nan
    return np.exp(ld), np.exp(lr), np.ones((t, n), bool), src


def log_err(z, d):
    return np.log(z) - np.log(d)


def test_fusion_beats_the_source_and_removes_the_frame_flicker():
    d, r, vis, src = world()
    z = fuse_tracks(r, vis, src, MONO)
    assert np.isfinite(z).all()
    e_src, e_fu = log_err(src, d), log_err(z, d)
    # per-track level error after the global scale (what per-trajectory / median scaling keep)
    e_src -= np.median(e_src)
    e_fu -= np.median(e_fu)
    assert np.std(e_fu[10:]) < 0.3 * np.std(e_src[10:])
    # frame-to-frame jitter
    assert np.std(np.diff(e_fu[10:], axis=0)) < 0.1 * np.std(np.diff(e_src[10:], axis=0))
    # the flicker common to a frame does not reach the fused depth: the frame's median error
    # hardly moves from frame to frame, much less than when the filter ignores the flicker
    common = lambda e: np.std(np.diff(np.median(e[10:], axis=1)))  # noqa: E731
    no_flicker_model = log_err(fuse_tracks(r, vis, src, replace(MONO, flicker=0.0)), d)
    assert common(e_fu) < 0.03 * common(e_src)
    assert common(e_fu) < 0.3 * common(no_flicker_model)


def test_depth_camera_kind_fused_is_smoother_and_not_worse():
    d, r, vis, src = world(seed=1, flicker=0.0, noise=0.01, ratio_noise=0.003)
    p = scalar_filter(ratio_noise=1e-5, ratio_noise_occluded=1e-4, depth_noise=1e-4, flicker=0.0)
    z = fuse_tracks(r, vis, src, p)
    e_src, e_fu = np.abs(log_err(src, d)), np.abs(log_err(z, d))
    assert np.mean(e_fu[5:]) <= np.mean(e_src[5:])
    acc = lambda e: np.mean(np.abs(np.diff(e, 2, axis=0)))  # noqa: E731
    assert acc(log_err(z, d)) < 0.5 * acc(log_err(src, d))


def test_publish_ahead_weighs_the_later_samples_and_keeps_the_state_causal():
    d, r, vis, src = world(seed=3, flicker=0.0, noise=0.05, ratio_noise=0.0)
    p = scalar_filter(ratio_noise=1e-5, ratio_noise_occluded=1e-4, depth_noise=0.05 ** 2, flicker=0.0, smoothing=1.0)
    plain = fuse_tracks(r, vis, src, p, window=8, stride=4)
    ahead = fuse_tracks(r, vis, src, replace(p, publish_ahead=True), window=8, stride=4)
    e_plain, e_ahead = np.abs(log_err(plain, d)), np.abs(log_err(ahead, d))
    # frames decided with 4..7 later frames in hand weigh their samples too (the start already did)
    assert np.mean(e_ahead[1:12]) < 0.9 * np.mean(e_plain[1:12])
    assert np.mean(e_ahead[12:]) < 0.95 * np.mean(e_plain[12:])
    # the last frame has no later sample: the same as without; the state is never corrected by them
    np.testing.assert_allclose(ahead[-1], plain[-1], rtol=1e-12)
    fu_a, fu_p = CausalFusion(replace(p, publish_ahead=True)), CausalFusion(p)
    n = r.shape[1]
    fu_a.ensure(n), fu_p.ensure(n)
    cols = np.arange(n)
    for t in range(6):
        later, lv = lookahead_init(r, vis, src, t, 8, p, after=True)
        a = fu_a.step(cols, r[t], vis[t], src[t], None, None, later, lv)
        b = fu_p.step(cols, r[t], vis[t], src[t])
        assert np.array_equal(fu_a._x, fu_p._x) and np.array_equal(fu_a._p, fu_p._p)
        assert t == 0 or not np.allclose(a, b)


def test_adaptive_ratio_noise_follows_how_good_the_ratios_are():
    p = scalar_filter(ratio_noise=1e-5, ratio_noise_occluded=1e-4, depth_noise=0.01 ** 2, depth_noise_z2=0.0,
                     flicker=0.0, smoothing=1.0)
    pa = replace(p, adaptive=True)

    def run(params, ratio_noise, seed):
        d, r, vis, src = world(seed=seed, flicker=0.0, noise=0.01, ratio_noise=ratio_noise)
        fu = CausalFusion(params)
        fu.ensure(r.shape[1])
        z = np.stack([fu.step(np.arange(r.shape[1]), r[t], vis[t], src[t]) for t in range(r.shape[0])])
        return float(np.mean(np.abs(log_err(z, d))[10:])), fu.ratio_scale

    # ratios far worse than the preset says (a scene unlike the training world): the factor
    # grows and the filter leans on the depth source
    e_fixed, k_fixed = run(p, 0.01, 4)
    e_adapt, k_adapt = run(pa, 0.01, 4)
    assert k_fixed == 1.0 and k_adapt > 5 and e_adapt < 0.8 * e_fixed
    # exact ratios: the factor falls, and the error is no worse
    e_fixed, _ = run(p, 0.0, 5)
    e_adapt, k_adapt = run(pa, 0.0, 5)
    assert k_adapt < 1 and e_adapt <= 1.05 * e_fixed


def failing_world(seed=0, t=30, n=200, noise=0.01, fail=20, rate=0.12):
    """Exact ratios, a precise source (a depth camera), except that the last `fail` tracks move
    away at `rate` per frame in log depth from frame 5 on while their ratios say they stand
    still (an overtaking car the ratios miss)."""
    rng = np.random.default_rng(seed)
    ld = np.repeat(rng.uniform(np.log(2.0), np.log(10.0), n)[None], t, axis=0)
    lr = np.zeros((t, n))
    ld[5:, n - fail:] += rate * np.arange(1, t - 4)[:, None]
    src = np.exp(ld + rng.normal(0.0, noise, (t, n)))
    return np.exp(ld), np.exp(lr), np.ones((t, n), bool), src


def test_failing_ratios_are_told_apart_from_outlier_samples():
    """A track whose samples keep disagreeing with its ratios on one side takes the failure state
    and follows its depth source within a few frames; one broken frame of samples does not make
    the others follow it; with `fault_noise` 0 the failing tracks keep their wrong ratios."""
    p = scalar_filter(ratio_noise=1e-5, ratio_noise_occluded=1e-4, depth_noise=0.01 ** 2, depth_noise_z2=0.0,
                     flicker=0.0, smoothing=1.0)
    d, r, vis, src = failing_world()
    off = fuse_tracks(r, vis, src, p)
    on = fuse_tracks(r, vis, src, replace(p, fault_noise=0.01, fault_prob=1e-3))
    err_off, err_on = np.abs(log_err(off, d)), np.abs(log_err(on, d))
    assert np.median(err_off[-1, -20:]) > 1.0                   # the gate kept rejecting the samples
    assert np.median(err_on[12:, -20:]) < 0.05                  # followed the source a few frames in
    # the tracks whose ratios hold keep them: as close as without the failure state
    assert np.median(err_on[:, :-20]) <= 1.2 * np.median(err_off[:, :-20]) + 1e-4
    # one broken frame (every sample 5x): an outlier, not a failure of the ratios
    bad = src.copy()
    bad[15, :-20] *= 5.0
    out = fuse_tracks(r, vis, bad, replace(p, fault_noise=0.01, fault_prob=1e-3))
    assert np.median(np.abs(log_err(out[15:18, :-20], d[15:18, :-20]))) < 0.05
    # without a sample (occluded) a track's probability follows the chain's prior alone
    q = replace(p, fault_noise=0.01, fault_prob=1e-3)
    fu = CausalFusion(q)
    fu.ensure(r.shape[1])
    cols = np.arange(r.shape[1])
    for t in range(15):
        fu.step(cols, r[t], vis[t], src[t])
    prev = fu.fault_probability(cols)
    assert prev[-20:].min() > 0.5 and prev[:-20].max() < 0.1
    hidden = vis[15].copy()
    hidden[-20:] = False
    fu.step(cols, r[15], hidden, src[15])
    np.testing.assert_allclose(fu.fault_probability(cols)[-20:], prev[-20:] * (1 - FAULT_END) + (1 - prev[-20:]) * 1e-3)
    # a failing track's published level (smoothing < 1) follows the filter, not the ratios
    sm = fuse_tracks(r, vis, src, replace(p, fault_noise=0.01, fault_prob=1e-3, smoothing=0.01))
    assert np.median(np.abs(log_err(sm[20:, -20:], d[20:, -20:]))) < 0.1


def test_failure_mixture_recovers_a_heavy_tail():
    rng = np.random.default_rng(1)
    n = 200_000
    tail = rng.random(n) < 0.03
    e = np.where(tail, rng.normal(0.0, 0.1, n), rng.normal(0.0, 0.005, n))
    p, v = failure_mixture(e, 0.005 ** 2)
    assert p == pytest.approx(0.03, rel=0.1) and v == pytest.approx(0.1 ** 2 - 0.005 ** 2, rel=0.05)
    # a tail close to the core: its variance is what it adds to the core
    e = np.where(tail, rng.normal(0.0, 0.012, n), rng.normal(0.0, 0.005, n))
    p, v = failure_mixture(e, 0.005 ** 2)
    assert v == pytest.approx(0.012 ** 2 - 0.005 ** 2, rel=0.15)
    assert failure_mixture(rng.normal(0.0, 0.005, n), 0.005 ** 2)[0] < 0.005      # no tail
    assert failure_mixture(np.zeros(3), 1e-4) == (0.0, 0.0)


def test_no_estimate_before_the_first_valid_sample_and_holes_keep_prediction():
    d, r, vis, src = world(seed=2, t=12, n=20, flicker=0.0, noise=0.0)
    src[:5, :10] = np.nan     # the first 10 tracks start in a hole
    src[7:9, 10:] = np.nan    # the others lose the source for two frames
    fu = CausalFusion(replace(MONO, flicker=0.0))
    fu.ensure(20)
    cols = np.arange(20)
    out = np.array([fu.step(cols, r[t], vis[t], src[t]) for t in range(12)])
    assert np.isnan(out[:5, :10]).all() and np.isfinite(out[5:, :10]).all()
    assert np.isfinite(out[:, 10:]).all()
    # exact ratios carry the exact depth through the hole
    np.testing.assert_allclose(out[7:9, 10:], d[7:9, 10:], rtol=1e-9)
    np.testing.assert_allclose(out[5:, :10], d[5:, :10], rtol=1e-9)


def test_lookahead_init_carries_later_samples_back_exactly():
    d, r, vis, src = world(seed=3, t=8, n=30, flicker=0.0, noise=0.0)
    src[0] = np.nan           # a hole at the track's first frame
    init, var = lookahead_init(r, vis, src, 0, 8, MONO)
    np.testing.assert_allclose(init, d[0], rtol=1e-9)
    assert np.all(var < MONO.depth_noise)
    none, v0 = lookahead_init(r, np.zeros_like(vis), src, 0, 8, MONO)
    assert np.isnan(none).all() and np.isinf(v0).all()
    # the fusion starts a track from it
    fu = CausalFusion(MONO)
    fu.ensure(30)
    out = fu.step(np.arange(30), r[0], vis[0], src[0], init, var)
    np.testing.assert_allclose(out, d[0], rtol=1e-9)
    # with lookahead off, only tracks without a sample take it
    fu = CausalFusion(replace(MONO, lookahead=False))
    fu.ensure(30)
    s0 = d[0] * 1.1
    s0[:5] = np.nan
    out = fu.step(np.arange(30), r[0], vis[0], s0, init, var)
    np.testing.assert_allclose(out[:5], d[0, :5], rtol=1e-9)
    np.testing.assert_allclose(out[5:], 1.1 * d[0, 5:], rtol=1e-9)


def test_outliers_are_down_weighted_and_nothing_non_finite_comes_out():
    d, r, vis, src = world(seed=4, t=30, n=50, flicker=0.0, noise=0.01)
    bad = src.copy()
    bad[15, :] *= 5.0                                # a broken frame
    bad[20, :3] = [np.inf, -1.0, 0.0]                # invalid samples
    bad[21, 3] = 1e300                               # a claimed depth whose variance would overflow
    p = replace(MONO, flicker=0.0, depth_noise=1e-4)
    fu = CausalFusion(p)
    z = fuse_tracks(r, vis, bad, p)
    assert np.isfinite(z).all() and (z > 0).all()
    assert np.median(np.abs(log_err(z[15], d[15]))) < 0.2 * np.log(5.0)
    del fu


def test_fit_recovers_known_noise_levels():
    data = []
    for s in range(6):
        d, r, vis, src = world(seed=10 + s, t=24, n=200, flicker=0.05, noise=0.1, ratio_noise=0.004)
        data.append(FitSample(r, vis, src, d))
    p, stats = fit_fusion_params(data, lag=1)
    assert p.ratio_noise == pytest.approx(0.004 ** 2, rel=0.15)
    assert p.depth_noise == pytest.approx(0.1 ** 2, rel=0.15)
    assert p.flicker == pytest.approx(0.05 ** 2, rel=0.35)
    assert stats["samples"] > 10_000
    # a white source: its error's semivariogram is flat at the variance (no slowly varying part)
    sv = stats["source_error"]["semivariogram"]
    assert sv[1] == pytest.approx(0.1 ** 2, rel=0.15) and sv[16] == pytest.approx(sv[1], rel=0.1)


def test_tune_keeps_to_the_tc_bound_and_the_fit_samples_round_trip(tmp_path):
    """With `max_tc_ratio` the pick is the best of the candidates at most that smooth relative to
    the source alone, and the smoothest one when no candidate is; the samples cache is exact."""
    data = []
    for s in range(3):
        d, r, vis, src = world(seed=30 + s, t=24, n=120, flicker=0.0, noise=0.03, ratio_noise=0.01, holes=0.05)
        data.append(FitSample(r, vis, src, d))
    path = tmp_path / "fit.npz"
    save_fit_samples(path, {"camera": data})
    back = load_fit_samples(path)["camera"]
    assert len(back) == 3 and all(np.array_equal(a.samples, b.samples, equal_nan=True) and
                                  np.array_equal(a.vis, b.vis) for a, b in zip(data, back))
    measured, _ = fit_fusion_params(back)
    grid = dict(smoothing=(1.0, 0.25), ratio_scale=(1.0, 4.0), lookahead=(False,), publish_ahead=(False,),
                adaptive=False)
    free, rows = tune_fusion_params(back, measured, **grid)
    score = lambda r: (r["apd_traj"] + r["apd_median"]) / 2  # noqa: E731
    best = max(rows, key=score)
    choice = lambda p: (p.smoothing, round(p.ratio_noise / measured.ratio_noise, 6))  # noqa: E731
    assert choice(free) == (best["smoothing"], best["ratio_scale"])
    bound = sorted(r["tc_ratio"] for r in rows)[1]      # two candidates meet it
    assert best["tc_ratio"] > bound, "the test needs the unbounded pick to be rougher than the bound"
    held, rows = tune_fusion_params(back, measured, max_tc_ratio=bound, **grid)
    ok = [r for r in rows if r["tc_ratio"] <= bound]
    pick = max(ok, key=score)
    assert len(ok) == 2 and choice(held) == (pick["smoothing"], pick["ratio_scale"])
    none, rows = tune_fusion_params(back, measured, max_tc_ratio=0.0, **grid)
    smooth = min(rows, key=lambda r: r["tc_log"])
    assert choice(none) == (smooth["smoothing"], smooth["ratio_scale"])
    # without a depth model every candidate has one sample variance at every depth; with one, the
    # candidates that grow with depth are offered beside them
    assert all(r["depth_noise_z2"] == 0.0 and free.depth_noise_z2 == 0.0 for r in rows)
    _p, rows = tune_fusion_params(back, measured, depth_model={"at_0m": 1e-3, "per_m2": 2e-5}, **grid)
    assert {(r["depth_noise"], r["depth_noise_z2"]) for r in rows} == {(1e-3, 2e-5), (measured.depth_noise, 0.0)}


def test_each_kind_is_fitted_on_the_first_frames_of_the_clips():
    """`fusion_fit.first_frames`: a kind's fit reads the clips' first FIT_FRAMES[kind] frames (the
    ratios are chained from each track's first frame, so that is a shorter clip), and the monocular
    source's the longer ones."""
    from seurat_ros.model.lifting.fusion_fit import FIT_FRAMES, first_frames

    d, r, vis, src = world(seed=5, t=30, n=20, flicker=0.0, noise=0.03, ratio_noise=0.01, holes=0.05)
    whole = FitSample(r, vis, src, d)
    head = first_frames(whole, 12)
    for f in ("ratio", "vis", "samples", "depth"):
        np.testing.assert_array_equal(getattr(head, f), getattr(whole, f)[:12])
    assert first_frames(whole, 40) is whole and first_frames(whole, None) is whole
    assert FIT_FRAMES["mono"] > FIT_FRAMES["camera"]


def test_readme_preset_table_is_the_shipped_presets():
    """The README's table of the fusion presets is what `fusion_fit` prints for model/weights/fusion.json."""
    from seurat_ros.model.lifting.fusion_fit import preset_table_rows

    presets = json.loads(FUSION_FILE.read_text())["presets"]
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text().splitlines()
    for row in preset_table_rows(presets):
        assert row in readme, f"README's preset table lacks {row!r}: paste what fusion_fit printed"


def test_fit_finds_no_flicker_where_the_frame_median_only_has_its_own_noise():
    """A source without flicker (a depth camera): the frames' medians still vary by pi/2 Var / n.
    That is not flicker; fitted as flicker, the global-scale step would take a drift that all
    tracks' ratios share (a model that underestimates a fast approach) for flicker and remove it
    from the samples that should correct it."""
    data = []
    for s in range(6):
        d, r, vis, src = world(seed=20 + s, t=24, n=60, flicker=0.0, noise=0.05, ratio_noise=0.004)
        data.append(FitSample(r, vis, src, d))
    p, _ = fit_fusion_params(data, lag=1)
    naive = np.pi / 2 * 0.05 ** 2 / 60                     # what the medians' spread alone gives
    assert p.flicker < 0.2 * naive
    data = []
    for s in range(6):                                     # a real flicker is still found
        d, r, vis, src = world(seed=30 + s, t=24, n=60, flicker=0.02, noise=0.05, ratio_noise=0.004)
        data.append(FitSample(r, vis, src, d))
    assert fit_fusion_params(data, lag=1)[0].flicker == pytest.approx(0.02 ** 2, rel=0.4)


def test_depth_noise_vs_depth_recovers_a_camera_like_model():
    from seurat_ros.model.lifting.fusion_fitting import depth_noise_vs_depth

    rng = np.random.default_rng(5)
    d = rng.uniform(1.0, 20.0, 200_000)
    e = rng.normal(0.0, np.sqrt(2e-5 + 1e-6 * d * d))
    c0, c1, bins = depth_noise_vs_depth(e, d)
    assert c0 == pytest.approx(2e-5, rel=0.3) and c1 == pytest.approx(1e-6, rel=0.1) and len(bins) == 8
    c0, c1, _ = depth_noise_vs_depth(rng.normal(0.0, 0.1, d.size), d)   # no depth dependence
    assert c0 == pytest.approx(0.01, rel=0.1) and c1 * 400 < 0.1 * c0
    # the fusion weighs far samples less: a far track follows the ratios more than a near one
    p = scalar_filter(ratio_noise=1e-5, ratio_noise_occluded=1e-5, depth_noise=1e-5, depth_noise_z2=1e-5, flicker=0.0)
    fu = CausalFusion(p)
    fu.ensure(2)
    for _ in range(30):  # to the steady state
        fu.step(np.arange(2), np.ones(2), np.ones(2, bool), np.array([2.0, 20.0]))
    out = fu.step(np.arange(2), np.ones(2), np.ones(2, bool), np.array([2.0, 20.0]) * 1.01)
    moved = np.log(out / np.array([2.0, 20.0]))
    assert moved[0] > 1.5 * moved[1] > 0


def test_params_validation_and_the_shipped_presets(tmp_path):
    with pytest.raises(ValueError):
        FusionParams(depth_noise=0.0)
    with pytest.raises(ValueError):
        FusionParams(ratio_noise=float("nan"))
    with pytest.raises(ValueError):
        FusionParams(smoothing=0.0)
    with pytest.raises(ValueError):
        FusionParams.preset("lidar")
    presets = load_presets()
    assert set(presets) == {"mono", "camera"}, f"{FUSION_FILE} must hold both fitted presets"
    mono, cam = FusionParams.preset("mono"), FusionParams.preset("camera")
    assert mono.flicker > 10 * cam.flicker          # a depth camera does not flicker
    assert mono.depth_noise > 10 * cam.depth_noise  # and is far less noisy
    meta = json.loads(FUSION_FILE.read_text())["meta"]
    assert meta["split"] == "train" and meta["scenes"] >= 5
    assert FusionParams.preset("mono", depth_noise=0.5).depth_noise == 0.5
    assert FusionParams.preset("mono", depth_noise=0.0).depth_noise == mono.depth_noise
    with pytest.raises(FileNotFoundError):
        FusionParams.preset("mono", path=tmp_path / "none.json")


# ----------------------------------------------------------------------------------------------
# depth sources


def test_depth_camera_noise_holes_and_16uc1():
    rng = np.random.default_rng(0)
    d = np.full((3, 40, 50), 4.0, np.float32)
    d[:, :, 25:] = 8.0                     # a step: the far side's edge is a hole
    d[:, :5, :5] = 30.0                    # beyond the range
    m = DepthCameraModel(speckle=0.0)
    cam = depth_camera(d, rng, m)
    assert cam.dtype == np.float32 and cam.shape == d.shape
    assert np.isnan(cam[:, :5, :5]).all()
    assert np.isnan(cam[:, 10:, 25]).all() and np.isfinite(cam[:, 10:, 24]).all()  # the far side's shadow
    ok = np.isfinite(cam)
    rel = (cam[ok] - d[ok]) / d[ok]
    assert 0.001 < np.std(rel) < 0.02
    mm = to_16uc1(cam)
    assert mm.dtype == np.uint16 and (mm[~ok] == 0).all()
    np.testing.assert_allclose(mm[ok] / 1000.0, cam[ok], atol=6e-4)
    # the same scene and seed give the same camera maps
    import seurat_ros.msg_adapters as ma

    img = ma.make_image(ma.ROSBAGS, ma.ROSBAGS.header(1, "f"), mm[0], "16UC1")
    back = ma.depth_image_to_metres(img)
    assert np.isnan(back[~ok[0]]).all()
    np.testing.assert_allclose(back[ok[0]], mm[0][ok[0]] / 1000.0, rtol=1e-6)


def test_scene_with_depth_is_deterministic_and_keeps_the_scene():
    from seurat_ros.model.scene import Scene, Tracks

    t, h, w = 2, 8, 8
    tr = Tracks(np.zeros((t, 1, 2), np.float32), np.ones((t, 1), bool), np.ones((t, 1), bool), np.array([1], np.uint32))
    sc = Scene(seed=5, family="static", K=np.eye(3), height=h, width=w, query=tr, query_gt=tr,
               query_first=np.zeros(1, int), query_depth=np.ones((t, 1), np.float32),
               query_xyz=np.zeros((t, 1, 3), np.float32), support=tr, support_gt=tr,
               support_depth=np.ones((t, 1), np.float32), depth=np.full((t, h, w), 3.0, np.float32),
               mono_depth=np.full((t, h, w), 2.0, np.float32))
    assert scene_with_depth(sc, "mono") is sc
    a, b = scene_with_depth(sc, "camera"), scene_with_depth(sc, "camera")
    np.testing.assert_array_equal(a.mono_depth, b.mono_depth)
    assert a.meta["depth_kind"] == "camera" and "depth_kind" not in sc.meta
    assert np.nanmean(a.mono_depth) == pytest.approx(3.0, rel=0.02)
    np.testing.assert_array_equal(sc.mono_depth, 2.0)


# ----------------------------------------------------------------------------------------------
# the streaming lifter: /points only for tracks with an estimate, never non-finite


class StaticPredictor:
    """No depth change in any window."""

    def predict(self, q_uv, q_vis, s_uv, s_vis, height, width, K=None):
        return np.zeros(q_uv.shape[:2], np.float32)


def test_lifter_points_only_with_an_estimate_and_always_finite():
    from seurat_ros.model.lifting.streaming import FrameInput, StreamingLifter

    h, w, n, t_all = 40, 60, 12, 24
    K = np.array([[50.0, 0, 29.5], [0, 50.0, 19.5], [0, 0, 1]])
    uv = np.stack([np.linspace(3, 56, n), np.full(n, 20.0)], -1).astype(np.float32)
    left = uv[:, 0] < 29.0
    for fusion in (MONO, replace(MONO, lookahead=False)):
        lifter = StreamingLifter(StaticPredictor(), 8, 4, grid=4, metric="causal", fusion=fusion)
        outs = []
        for t in range(t_all):
            depth = np.full((h, w), 5.0, np.float32)
            if t < 14:
                depth[:, :30] = np.nan if t % 2 else 0.0   # no depth for the left tracks (NaN or 0)
            depth[0, 0] = np.inf                            # junk pixels stay data
            outs += lifter.push(FrameInput(1000 + t, K, h, w, np.arange(n, dtype=np.uint32), uv, np.ones(n, bool),
                                           depth=depth))
        outs += lifter.flush()
        assert len(outs) == t_all
        for t, o in enumerate(outs):
            assert np.isnan(o.xyz[left]).all() == (t < 8)
            ids, xyz, vis = o.finite_points()
            assert np.isfinite(xyz).all() and xyz.dtype == np.float32
            # frames 8..11 are decided by the window of frames 8..15, which already holds frames
            # 14, 15 with depth: the look-ahead starts the left tracks at frame 8, not before
            want = set(range(n)) if t >= 8 else set(np.flatnonzero(~left).tolist())
            assert set(ids.tolist()) == want
            np.testing.assert_allclose(xyz[:, 2], 5.0, rtol=1e-5)
