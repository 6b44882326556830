"""TAPVid-3D metrics, TC and depth metrics against hand-computed cases."""
import numpy as np
import pytest

from seurat_ros import metrics as M

F = 100.0
K = np.array([[F, 0, 32.0], [0, F, 24.0], [0, 0, 1]])


def _gt(T: int = 6, N: int = 4, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(T, N, 3) random points 2-6 m away, all visible, query frame 0."""
    rng = np.random.default_rng(seed)
    xyz = np.empty((T, N, 3))
    xyz[..., :2] = rng.uniform(-1, 1, (T, N, 2))
    xyz[..., 2] = rng.uniform(2, 6, (T, N))
    return xyz, np.ones((T, N), bool), np.zeros(N, int)


@pytest.mark.parametrize("scaling", ["per_trajectory", "median", "scale_and_shift"])
def test_perfect_prediction_scaled_by_k_is_perfect(scaling):
    gt, vis, q = _gt()
    m = M.evaluate(3.7 * gt, vis, gt, vis, q, K, scaling)
    assert m["apd"] == pytest.approx(1.0)
    assert m["aj"] == pytest.approx(1.0)
    assert m["oa"] == pytest.approx(1.0)
    assert m["tc"] == pytest.approx(0.0, abs=1e-9)
    assert m["absrel"] == pytest.approx(0.0, abs=1e-9)
    assert m["delta1"] == pytest.approx(1.0)


def test_unscaled_mode_sees_the_scale_error():
    gt, vis, q = _gt()
    assert M.evaluate(3.7 * gt, vis, gt, vis, q, K, "none")["apd"] == 0.0
    assert M.evaluate(gt, vis, gt, vis, q, K, "none")["apd"] == 1.0


def test_half_the_points_off_by_a_known_amount():
    # every point at depth 5 m: threshold for delta is delta * 5 / 100 = 0.05 delta metres.
    T, N = 4, 4
    gt = np.zeros((T, N, 3))
    gt[..., 2] = 5.0
    vis = np.ones((T, N), bool)
    q = np.zeros(N, int)
    pred = gt.copy()
    # tracks 2, 3 off by 0.3 m in x at frames 1..3 (query frame exact, so per-trajectory scale is 1):
    # 0.3 m < 0.05 * 8 and 16, >= 0.05 * 1, 2, 4 -> correct at delta 8, 16 only.
    pred[1:, 2:, 0] += 0.3
    m = M.evaluate(pred, vis, gt, vis, q, K, "per_trajectory")
    frac_bad = 6 / 16  # 2 tracks x 3 frames of 16 points
    for d in (1, 2, 4):
        assert m[f"apd_{d}"] == pytest.approx(1 - frac_bad)
    for d in (8, 16):
        assert m[f"apd_{d}"] == pytest.approx(1.0)
    assert m["apd"] == pytest.approx((3 * (1 - frac_bad) + 2) / 5)
    # all predicted visible: Jaccard = TP / (16 + FP) with FP = the 6 far points at delta 1, 2, 4
    assert m["aj_1"] == pytest.approx(10 / 22)
    assert m["aj"] == pytest.approx((3 * 10 / 22 + 2) / 5)
    # x error leaves depth exact
    assert m["absrel"] == pytest.approx(0.0)


def test_threshold_is_strict_and_depth_adaptive():
    gt = np.zeros((1, 2, 3))
    gt[0, :, 2] = [1.0, 10.0]
    vis = np.ones((1, 2), bool)
    pred = gt.copy()
    pred[0, :, 0] = 0.05  # threshold at delta 1: 0.01 m (near point) and 0.1 m (far point)
    w = M.within_threshold(pred, gt, K, 1)
    assert w.tolist() == [[False, True]]
    pred[0, 1, 0] = 0.1  # exactly on the threshold: not within
    assert not M.within_threshold(pred, gt, K, 1)[0, 1]


def test_predicted_visible_where_gt_occluded_lowers_oa_and_aj():
    gt, vis, q = _gt(T=5, N=4)
    gt_vis = vis.copy()
    gt_vis[3:, 0] = False  # 2 of 20 points occluded in the truth
    pred_vis = np.ones_like(vis)  # prediction: always visible
    m = M.evaluate(gt, pred_vis, gt, gt_vis, q, K, "per_trajectory")
    assert m["oa"] == pytest.approx(18 / 20)
    assert m["apd"] == pytest.approx(1.0)  # APD ignores predicted visibility and gt-occluded points
    assert m["aj"] == pytest.approx(18 / (18 + 2))  # TP 18 / (18 gt visible + 2 FP)


def test_predicted_occluded_where_gt_visible_is_a_false_negative():
    gt, vis, q = _gt(T=5, N=4)
    pred_vis = vis.copy()
    pred_vis[1, :2] = False
    m = M.evaluate(gt, pred_vis, gt, vis, q, K, "median")
    assert m["oa"] == pytest.approx(18 / 20)
    assert m["aj"] == pytest.approx(18 / 20)
    assert m["apd"] == pytest.approx(1.0)


def test_frames_before_the_query_frame_are_not_scored():
    gt, vis, q = _gt(T=6, N=3)
    q = np.array([0, 2, 5])
    gt_vis = vis & (np.arange(6)[:, None] >= q[None, :])
    pred = gt.copy()
    pred[:2, 1] = np.nan  # before track 1 starts: irrelevant
    pred[:5, 2] = 1e6
    m = M.evaluate(pred, gt_vis, gt, gt_vis, q, K, "per_trajectory")
    assert m["apd"] == pytest.approx(1.0)
    assert m["oa"] == pytest.approx(1.0)
    assert m["num_points"] == 6 + 4 + 1


def test_nan_prediction_counts_as_wrong_and_does_not_crash():
    gt, vis, q = _gt(T=4, N=2)
    pred = gt.copy()
    pred[2, 1] = np.nan
    for s in ("per_trajectory", "median", "scale_and_shift", "none"):
        m = M.evaluate(pred, vis, gt, vis, q, K, s)
        assert m["apd"] == pytest.approx(7 / 8)
        assert m["pred_finite"] == pytest.approx(7 / 8)
        assert m["absrel"] == pytest.approx(1 / 8)  # NaN depth = depth 0: relative error 1
        assert m["delta1"] == pytest.approx(7 / 8)
    # a NaN at the query frame ruins the whole track under per-trajectory scaling
    pred = gt.copy()
    pred[0, 0] = np.nan
    m = M.evaluate(pred, vis, gt, vis, q, K, "per_trajectory")
    assert m["apd"] == pytest.approx(0.5)
    # all NaN
    m = M.evaluate(np.full_like(gt, np.nan), vis, gt, vis, q, K, "median")
    assert m["apd"] == 0.0 and m["aj"] == 0.0


def test_tc_of_a_constant_velocity_error_is_zero():
    gt, vis, q = _gt(T=8, N=3)
    t = np.arange(8)[:, None, None]
    pred = gt + 0.02 * t * np.array([1.0, -0.5, 0.3]) + 0.1  # offset + linear drift
    m = M.evaluate(pred, vis, gt, vis, q, K, "none")
    assert m["tc"] == pytest.approx(0.0, abs=1e-12)
    assert m["tc_triples"] == 6 * 3


def test_tc_of_a_known_bump():
    T, N = 7, 2
    gt = np.zeros((T, N, 3))
    gt[..., 2] = 4.0
    vis = np.ones((T, N), bool)
    q = np.zeros(N, int)
    pred = gt.copy()
    pred[3, 0, 2] += 0.5  # a single-frame bump of h = 0.5 m on track 0
    # acceleration errors: h at the triples centred at 2 and 4, -2h at 3 -> |.| = 0.5, 1.0, 0.5
    tc, used, trip = M.temporal_coherence(pred, gt, vis, M.evaluated_mask(T, q))
    assert trip == used == 5 * 2
    assert tc == pytest.approx((0.5 + 1.0 + 0.5) / 10)
    # triples touching a gt-occluded frame are skipped
    vis[4, 0] = False
    tc, used, trip = M.temporal_coherence(pred, gt, vis, M.evaluated_mask(T, q))
    assert trip == 10 - 3
    assert tc == pytest.approx(0.5 / 7)


def test_scale_and_shift_recovers_an_affine_depth_error():
    gt, vis, q = _gt(T=6, N=5)
    z = gt[..., 2]
    pred_z = (z - 1.0) / 2.0  # gt = 2 pred + 1
    pred = gt * (pred_z / z)[..., None]  # same rays
    a, b = M.fit_scale_and_shift(pred_z, z, vis)
    assert (a, b) == (pytest.approx(2.0), pytest.approx(1.0))
    assert M.evaluate(pred, vis, gt, vis, q, K, "scale_and_shift")["apd"] == pytest.approx(1.0)
    assert M.evaluate(pred, vis, gt, vis, q, K, "median")["apd"] < 1.0


def test_median_scale_uses_points_visible_in_both():
    gt, vis, q = _gt(T=4, N=4)
    pred = 2.0 * gt
    pred_vis = vis.copy()
    pred[:, 3] *= 50.0  # garbage, but predicted occluded: excluded from the median
    pred_vis[:, 3] = False
    s = M.median_scale(pred, gt, vis & pred_vis)
    assert s == pytest.approx(0.5)


def test_depth_metrics_by_hand():
    zg = np.array([[2.0, 4.0, 5.0, 10.0]])
    zp = np.array([[2.2, 4.0, 7.0, 5.0]])
    m = M.depth_metrics(zp, zg, np.ones_like(zg, bool))
    assert m["absrel"] == pytest.approx((0.1 + 0 + 0.4 + 0.5) / 4)
    assert m["delta1"] == pytest.approx(2 / 4)  # 1.1 and 1.0 pass; 1.4 and 2.0 fail


def test_bad_shapes_and_arguments_raise_value_error():
    gt, vis, q = _gt()
    with pytest.raises(ValueError):
        M.evaluate(gt[:, :2], vis, gt, vis, q, K)
    with pytest.raises(ValueError):
        M.evaluate(gt, vis, gt, vis, q + 100, K)
    with pytest.raises(ValueError):
        M.evaluate(gt, vis, gt, vis, q, K, "banana")
    with pytest.raises(ValueError):
        M.evaluate(gt, vis, gt, vis, q, np.zeros((3, 3)))


def test_unproject_inverts_projection():
    gt, _, _ = _gt()
    uv = np.stack([gt[..., 0] / gt[..., 2] * F + 32.0, gt[..., 1] / gt[..., 2] * F + 24.0], -1)
    np.testing.assert_allclose(M.unproject(uv, gt[..., 2], K), gt, atol=1e-12)


def test_mean_metrics_ignores_nan():
    out = M.mean_metrics([{"apd": 0.5, "tc": np.nan}, {"apd": 1.0, "tc": 0.2}])
    assert out == {"apd": 0.75, "tc": pytest.approx(0.2)}


from hypothesis import given, settings, strategies as st  # noqa: E402


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), k=st.floats(0.05, 20.0), T=st.integers(1, 6), N=st.integers(1, 5))
def test_scalings_are_invariant_to_the_scales_they_remove(seed, k, T, N):
    rng = np.random.default_rng(seed)
    gt, vis, _ = _gt(T, N, seed)
    q = rng.integers(0, T, N)
    gt_vis = vis & (rng.random((T, N)) < 0.8)
    gt_vis[q, np.arange(N)] = True
    pred = gt + rng.normal(0, 0.05, gt.shape)
    pred_vis = rng.random((T, N)) < 0.8
    base = {s: M.evaluate(pred, pred_vis, gt, gt_vis, q, K, s) for s in ("per_trajectory", "median", "scale_and_shift")}
    per_track = rng.uniform(0.2, 5.0, (1, N, 1))
    a = M.evaluate(pred * per_track, pred_vis, gt, gt_vis, q, K, "per_trajectory")
    b = M.evaluate(pred * k, pred_vis, gt, gt_vis, q, K, "median")
    c = M.evaluate(pred * k, pred_vis, gt, gt_vis, q, K, "scale_and_shift")
    for key in ("apd", "aj", "oa"):
        assert a[key] == pytest.approx(base["per_trajectory"][key])
        assert b[key] == pytest.approx(base["median"][key])
        assert c[key] == pytest.approx(base["scale_and_shift"][key])
    for m in (a, b, c):
        assert 0.0 <= m["apd"] <= 1.0 and 0.0 <= m["aj"] <= m["apd"] + 1e-12 or np.isnan(m["aj"])
