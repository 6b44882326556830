"""Baselines on a hand-built scene: a fronto-parallel plane receding from a static camera."""
import numpy as np
import pytest

from seurat_ros.model import baselines as B
from seurat_ros.model.geometry import sample_depth
from seurat_ros.model.scene import Scene, Tracks

F, W, H = 80.0, 64, 48
K = np.array([[F, 0, (W - 1) / 2], [0, F, (H - 1) / 2], [0, 0, 1]])


def _tracks(XY: np.ndarray, z: np.ndarray, ids_from: int = 0) -> Tracks:
    """Points at plane coordinates XY (P, 2) seen at depth z (T,): uv = f X / z + c."""
    uv = np.empty((len(z), len(XY), 2), np.float32)
    uv[..., 0] = F * XY[None, :, 0] / z[:, None] + K[0, 2]
    uv[..., 1] = F * XY[None, :, 1] / z[:, None] + K[1, 2]
    ones = np.ones(uv.shape[:2], bool)
    return Tracks(uv=uv, vis=ones.copy(), alive=ones.copy(), ids=np.arange(ids_from, ids_from + len(XY), dtype=np.uint32))


def plane_scene(T: int = 20, speed: float = 0.1, mono_noise: float = 0.0, seed: int = 0) -> Scene:
    rng = np.random.default_rng(seed)
    z = 4.0 + speed * np.arange(T)  # (T,) depth of the plane
    q_xy = rng.uniform(-0.8, 0.8, (6, 2))
    gx, gy = np.meshgrid(np.linspace(-1.5, 1.5, 16), np.linspace(-1.1, 1.1, 12))
    s_xy = np.stack([gx.ravel(), gy.ravel()], -1)
    query = _tracks(q_xy, z)
    support = _tracks(s_xy, z, 1000)
    noise = 1.0 + mono_noise * rng.standard_normal(T)
    mono = (z * noise)[:, None, None] * np.ones((T, H, W), np.float32)
    qd = np.repeat(z[:, None], len(q_xy), 1).astype(np.float32)
    qxyz = np.stack([q_xy[None, :, 0] * np.ones((T, 1)), q_xy[None, :, 1] * np.ones((T, 1)), qd], -1).astype(np.float32)
    return Scene(
        seed=seed, family="dolly", K=K, height=H, width=W,
        query=query, query_gt=query, query_first=np.zeros(len(q_xy), int),
        query_depth=qd, query_xyz=qxyz, support=support, support_gt=support,
        support_depth=np.repeat(z[:, None], len(s_xy), 1).astype(np.float32),
        mono_depth=mono.astype(np.float32),
    )


def test_registry_has_the_baselines_and_accepts_new_methods():
    assert {"constant", "per_frame", "per_frame_smooth", "density", "oracle"} <= set(B.METHODS)
    fn = B.register_method("test_twice_oracle", lambda s: 2 * B.oracle_depth(s))
    try:
        assert B.METHODS["test_twice_oracle"] is fn
        with pytest.raises(ValueError):
            B.register_method("test_twice_oracle", fn, replace=False)
    finally:
        del B.METHODS["test_twice_oracle"]


def test_strict_sampling_is_exact_on_a_linear_ramp_and_flags_outside():
    img = (np.arange(W)[None, :] * 0.5 + np.arange(H)[:, None] * 0.25 + 1.0).astype(np.float32)
    uv = np.array([[3.25, 7.5], [0.0, 0.0], [W - 1, H - 1], [-0.4, 2.0], [W + 1.0, 2.0], [np.nan, 1.0]])
    val, ok = sample_depth(img, uv, holes="strict")
    assert ok.tolist() == [True, True, True, True, False, False]
    np.testing.assert_allclose(val[:3], [1 + 3.25 * 0.5 + 7.5 * 0.25, 1.0, 1 + (W - 1) * 0.5 + (H - 1) * 0.25])
    assert val[3] == pytest.approx(1.0 + 0.5)  # clamped to the first pixel column
    bad = img.copy()
    bad[7, 3] = np.nan
    assert not sample_depth(bad, uv[:1], holes="strict")[1][0]


def test_hold_last_valid_by_hand():
    v = np.array([[1.0], [2.0], [3.0], [4.0], [5.0]])
    ok = np.array([[False], [True], [False], [False], [True]])
    out = B.hold_last_valid(v, ok, np.array([0]))
    assert out[:, 0].tolist() == [2.0, 2.0, 2.0, 2.0, 5.0]
    out = B.hold_last_valid(v, ok, np.array([2]))
    assert np.isnan(out[:2, 0]).all() and out[2:, 0].tolist() == [2.0, 2.0, 5.0]
    # causal: nothing before the first valid value
    out = B.hold_last_valid(v, ok, np.array([0]), backward=False)
    assert np.isnan(out[0, 0]) and out[1:, 0].tolist() == [2.0, 2.0, 2.0, 5.0]


def test_oracle_and_per_frame_are_exact_with_perfect_mono_depth():
    s = plane_scene()
    z = s.query_depth.astype(np.float64)
    np.testing.assert_allclose(B.oracle_depth(s), z)
    np.testing.assert_allclose(B.per_frame_depth(s), z, rtol=1e-6)
    np.testing.assert_allclose(B.per_frame_causal_depth(s), z, rtol=1e-6)
    const = B.constant_depth(s)
    np.testing.assert_allclose(const, np.broadcast_to(z[:1], z.shape), rtol=1e-6)


def test_per_frame_holds_the_last_value_while_occluded_or_outside():
    s = plane_scene()
    s.query.vis[5:9, 0] = False
    s.query.uv[12:14, 1, 0] = W + 20.0  # leaves the image
    d = B.per_frame_depth(s)
    z = s.query_depth
    assert np.allclose(d[5:9, 0], z[4, 0])
    assert np.allclose(d[9, 0], z[9, 0])
    assert np.allclose(d[12:14, 1], z[11, 1])


def test_tracks_that_start_late_are_nan_before_their_start():
    s = plane_scene()
    s.query_first = np.array([0, 3, 0, 0, 7, 0])
    for name in ("constant", "per_frame", "per_frame_smooth", "density", "oracle"):
        d = B.METHODS[name](s)
        assert d.shape == (20, 6)
        assert np.isnan(d[:3, 1]).all() and np.isnan(d[:7, 4]).all(), name
        assert np.isfinite(d[3:, 1]).all() and np.isfinite(d[7:, 4]).all(), name
    r = B.depth_to_ratio(B.per_frame_depth(s), s.query_first)
    assert r[3, 1] == pytest.approx(1.0) and r[7, 4] == pytest.approx(1.0)


def test_smoothing_keeps_a_linear_ramp_inside_and_reduces_jitter():
    s = plane_scene(mono_noise=0.05, seed=3)
    raw = B.per_frame_depth(s)
    smooth = B.per_frame_smooth_depth(s, sigma=2.0)
    z = s.query_depth
    assert np.mean(np.abs(smooth - z)) < 0.6 * np.mean(np.abs(raw - z))
    ramp = np.arange(30.0)[:, None] * np.ones((1, 2))
    sm = B.gaussian_smooth_tracks(ramp, np.zeros(2, int), sigma=2.0)
    np.testing.assert_allclose(sm[8:22], ramp[8:22], atol=1e-9)  # symmetric kernel: linear preserved
    np.testing.assert_allclose(B.gaussian_smooth_tracks(np.ones((10, 1)), np.zeros(1, int), 3.0, iters=3), 1.0)


def test_window_starts_cover_the_video():
    assert B.window_starts(20, 8, 4) == [0, 4, 8, 12]
    assert B.window_starts(21, 8, 4) == [0, 4, 8, 12, 16]
    assert B.window_starts(5, 8, 4) == [0]
    with pytest.raises(ValueError):
        B.window_starts(20, 8, 8)


def test_density_baseline_follows_a_receding_plane():
    s = plane_scene(T=20, speed=0.1)
    d = B.density_depth(s)
    z = s.query_depth.astype(np.float64)
    assert np.allclose(d[0], z[0], rtol=1e-6)
    log_err = np.abs(np.log(d / z))
    true_change = np.log(z[-1, 0] / z[0, 0])  # about 0.39
    # first-order accurate density ratio (chained over 4 windows): error ~ 10 % of the change
    assert np.max(log_err) < 0.15 * true_change
    assert np.all(np.diff(d, axis=0) > 0)  # receding: depth grows every frame
    # a static plane gives exactly ratio 1
    s0 = plane_scene(T=12, speed=0.0)
    np.testing.assert_allclose(B.density_depth(s0), s0.query_depth, rtol=1e-9)


def test_calibrated_bandwidth_by_hand():
    # neighbours at equal distance r: d log rho / d log c = -r^2 / h^2 = -2  ->  h^2 = r^2 / 2
    assert B.calibrated_bandwidth2(np.full(5, 9.0)) == pytest.approx(4.5, rel=1e-6)
    d2 = np.array([1.0, 4.0, 25.0])
    h2 = B.calibrated_bandwidth2(d2)
    w = np.exp(-d2 / (2 * h2))
    assert np.sum(w * d2) / (h2 * np.sum(w)) == pytest.approx(2.0, rel=1e-6)


def test_baselines_need_mono_depth():
    s = plane_scene()
    s.mono_depth = None
    with pytest.raises(ValueError, match="mono_depth"):
        B.per_frame_depth(s)
    assert np.isfinite(B.oracle_depth(s)).all()


def test_lift_matches_the_truth_with_true_depth():
    s = plane_scene()
    xyz = B.lift(s.query.uv, B.oracle_depth(s), s.K)
    np.testing.assert_allclose(xyz, s.query_xyz, atol=1e-4)
    with pytest.raises(ValueError):
        B.lift(s.query.uv[:, :2], B.oracle_depth(s), s.K)
