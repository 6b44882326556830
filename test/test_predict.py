"""model/predict.py and WindowPredictor: offline prediction through the streaming lifter."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from seurat_ros.model.predict import frame_tracks, predict_scene, register_seurat_methods, scene_frames
from seurat_ros.model.scene import Scene, Tracks
from seurat_ros.model.lifting.chaining import chain_windows
from seurat_ros.model.lifting.offline import known_mask, window_log_ratios
from seurat_ros.model.lifting.predictor import WindowPredictor

torch.set_num_threads(1)

H, W_IMG = 96, 128
K_CAM = np.array([[100.0, 0, 63.5], [0, 100.0, 47.5], [0, 0, 1]])


def true_depth(uv):
    uv = np.asarray(uv, dtype=np.float64)
    return 2.0 + 0.02 * uv[..., 0] + 0.01 * uv[..., 1]


class OraclePredictor:
    def predict(self, q_uv, q_vis, s_uv, s_vis, height, width, K=None):
        g = np.log(true_depth(q_uv))
        return (g - g[:, :1]).astype(np.float32)


def _tracks(rng, t, n, start, occlude):
    uv0 = np.stack([rng.uniform(10, W_IMG - 10, n), rng.uniform(10, H - 10, n)], -1)
    uv = np.clip(uv0[None] + np.cumsum(rng.normal(0, 1.0, (t, n, 2)), 0), 1, [W_IMG - 2, H - 2]).astype(np.float32)
    alive = np.arange(t)[:, None] >= start[None]
    vis = alive & (rng.random((t, n)) >= occlude)
    vis[start, np.arange(n)] = True
    uv = np.where(alive[..., None], uv, np.nan).astype(np.float32)
    return Tracks(uv=uv, vis=vis, alive=alive, ids=(np.arange(n) * 3 + 1).astype(np.uint32))


def hand_scene(t=26, n=30, m=80, seed=0, with_mono=True) -> Scene:
    rng = np.random.default_rng(seed)
    start = rng.integers(0, t - 2, n)
    start[:5] = 0
    q = _tracks(rng, t, n, start, occlude=0.2)
    s = _tracks(rng, t, m, np.zeros(m, np.int64), occlude=0.1)
    d = true_depth(np.nan_to_num(q.uv)).astype(np.float32)
    yy, xx = np.mgrid[0:H, 0:W_IMG].astype(np.float64)
    mono = np.repeat((1.5 * true_depth(np.stack([xx, yy], -1)))[None].astype(np.float32), t, 0) if with_mono else None
    return Scene(seed=seed, family="static", K=K_CAM, height=H, width=W_IMG, query=q, query_gt=q, query_first=start,
                 query_depth=d, query_xyz=np.zeros((t, n, 3), np.float32), support=s, support_gt=s,
                 support_depth=np.ones((t, m), np.float32), mono_depth=mono)


@pytest.mark.parametrize("metric", ["offline", "causal"])
def test_predict_scene_with_oracle_recovers_metric_depth(metric):
    scene = hand_scene()
    res = predict_scene(scene, OraclePredictor(), window=8, stride=4, metric=metric)
    t_all, n = scene.query.vis.shape
    assert res["ratio"].shape == (t_all, n) and res["depth"].shape == (t_all, n)
    first = scene.query_first
    started = np.arange(t_all)[:, None] >= first[None]
    np.testing.assert_array_equal(np.isfinite(res["ratio"]), started)
    np.testing.assert_allclose(res["ratio"][first, np.arange(n)], 1.0)
    vis = scene.query.vis
    truth = true_depth(np.nan_to_num(scene.query.uv))
    np.testing.assert_allclose(res["ratio"][vis], (truth / truth[first, np.arange(n)])[vis], rtol=1e-5)
    # mono depth is 1.5 x the truth: the scale-matched depth is exactly that at visible frames
    np.testing.assert_allclose(res["depth"][vis], 1.5 * truth[vis], rtol=1e-4)
    # the same as the offline reference path (dense windows + chain_windows)
    present = scene.query.alive
    lrs = window_log_ratios(OraclePredictor(), np.nan_to_num(scene.query.uv), vis, present, H, W_IMG, 8, 4)
    ref = chain_windows(lrs, first, known_mask(present, 10_000), 8, 4)
    np.testing.assert_array_equal(res["ratio"], ref)


def test_the_lifter_hands_the_predictor_the_cameras_intrinsics():
    seen = []

    class Spy(OraclePredictor):
        def predict(self, *a, K=None):
            seen.append(K)
            return super().predict(*a)

    scene = hand_scene(t=12)
    predict_scene(scene, Spy(), window=8, stride=4, metric="none")
    assert len(seen) == 2 and all(np.array_equal(k, scene.K) for k in seen)
    # and so does the offline reference path, and a cached predictor, whose cache tells them apart
    from seurat_ros.model.predict import CachedPredictor

    seen.clear()
    present = scene.query.alive
    window_log_ratios(Spy(), np.nan_to_num(scene.query.uv), scene.query.vis, present, H, W_IMG, 8, 4, K=scene.K)
    assert len(seen) == 2 and all(np.array_equal(k, scene.K) for k in seen)
    cached, win = CachedPredictor(Spy()), (np.zeros((2, 8, 2), np.float32), np.ones((2, 8), bool),
                                           np.zeros((3, 8, 2), np.float32), np.ones((3, 8), bool), H, W_IMG)
    for k in (scene.K, scene.K, None, 2 * scene.K):
        cached.predict(*win, K=k)
    assert (cached.hits, cached.misses) == (1, 3)


def test_predict_scene_whole_sequence_and_none():
    scene = hand_scene(t=12)
    res = predict_scene(scene, OraclePredictor(), window=0, metric="none")
    assert np.isnan(res["depth"]).all()
    vis = scene.query.vis
    truth = true_depth(np.nan_to_num(scene.query.uv))
    first = scene.query_first
    np.testing.assert_allclose(res["ratio"][vis], (truth / truth[first, np.arange(first.size)])[vis], rtol=1e-5)


def test_scene_frames_follow_the_bag_rule_and_need_mono():
    scene = hand_scene(with_mono=False)
    with pytest.raises(ValueError, match="mono_depth"):
        predict_scene(scene, OraclePredictor(), metric="offline")
    frames = list(scene_frames(scene, with_depth=False))
    assert len(frames) == scene.num_frames
    scene.query.uv[3, 0] = [W_IMG + 5.0, 3.0]  # outside the image: not in the frame
    ids, _, _ = frame_tracks(scene.query, 3, H, W_IMG)
    assert scene.query.ids[0] not in ids and ids.size == scene.query.alive[3].sum() - 1


# ----------------------------------------------------------------------------------------
# WindowPredictor on a real (tiny, untrained) SeuratNet
# ----------------------------------------------------------------------------------------
def _tiny_net():
    from seurat_ros.model.network import ModelConfig, SeuratNet

    torch.manual_seed(0)
    net = SeuratNet(ModelConfig(hidden=32, layers=1, heads=2, mlp_ratio=2.0, iters=2)).eval()
    with torch.no_grad():  # the heads start at zero: give the untrained net non-trivial outputs
        for p in net.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    return net


def _window_inputs(rng, n=7, m=16, w=8):
    q_uv = rng.uniform(0, 90, (n, w, 2)).astype(np.float32)
    s_uv = rng.uniform(0, 90, (m, w, 2)).astype(np.float32)
    return q_uv, rng.random((n, w)) > 0.2, s_uv, rng.random((m, w)) > 0.2


def test_window_predictor_shapes_chunking_and_errors():
    rng = np.random.default_rng(0)
    net = _tiny_net()
    q_uv, q_vis, s_uv, s_vis = _window_inputs(rng)
    full = WindowPredictor(net, chunk=1024).predict(q_uv, q_vis, s_uv, s_vis, H, W_IMG)
    assert full.shape == (7, 8) and full.dtype == np.float32 and np.isfinite(full).all()
    assert np.all(full[:, 0] == 0) and np.abs(full).max() > 0
    chunked = WindowPredictor(net, chunk=3).predict(q_uv, q_vis, s_uv, s_vis, H, W_IMG)
    np.testing.assert_allclose(chunked, full, atol=1e-5)  # queries are independent
    bf = WindowPredictor(net, bf16=True).predict(q_uv, q_vis, s_uv, s_vis, H, W_IMG)
    assert bf.shape == full.shape and np.isfinite(bf).all()
    assert WindowPredictor(net).predict(q_uv[:0], q_vis[:0], s_uv, s_vis, H, W_IMG).shape == (0, 8)
    with pytest.raises(ValueError):
        WindowPredictor(net).predict(q_uv[..., :1], q_vis, s_uv, s_vis, H, W_IMG)
    with pytest.raises(ValueError):
        WindowPredictor(net).predict(q_uv, q_vis, s_uv[:, :5], s_vis[:, :5], H, W_IMG)


def test_window_predictor_precision_names_and_time_symmetric_average():
    rng = np.random.default_rng(1)
    net = _tiny_net()
    q_uv, q_vis, s_uv, s_vis = _window_inputs(rng)
    full = WindowPredictor(net).predict(q_uv, q_vis, s_uv, s_vis, H, W_IMG)
    for name, flags in (("fp32", (False, False)), ("bf16", (True, False)), ("bf16_weights", (False, True))):
        p = WindowPredictor(net, precision=name)
        assert p.precision == name and (p.bf16, p.pure_bf16) == flags
        out = p.predict(q_uv, q_vis, s_uv, s_vis, H, W_IMG)
        assert np.abs(out - full).max() < (1e-6 if name == "fp32" else 0.05)
    with pytest.raises(ValueError, match="precision"):
        WindowPredictor(net, precision="fp16")
    # symmetric = mean of the forward estimate and the time-reversed window mapped back to
    # log d(t)/d(0): r'_{W-1-t} - r'_{W-1}
    sym = WindowPredictor(net, symmetric=True)
    got = sym.predict(q_uv, q_vis, s_uv, s_vis, H, W_IMG)
    rev = WindowPredictor(net).predict(q_uv[:, ::-1], q_vis[:, ::-1], s_uv[:, ::-1], s_vis[:, ::-1], H, W_IMG)
    rev = rev[:, ::-1]
    both = q_vis[:, 0] & q_vis[:, -1]        # only queries visible at both ends are averaged
    assert both.any() and not both.all()
    want = full.copy()
    want[both] = 0.5 * (full + rev - rev[:, :1])[both]
    np.testing.assert_allclose(got, want, atol=1e-6)
    assert np.all(got[:, 0] == 0) and sym.calls == 1
    # reversing the input reverses the symmetric estimate exactly (no direction is preferred)
    got_r = sym.predict(q_uv[:, ::-1], q_vis[:, ::-1], s_uv[:, ::-1], s_vis[:, ::-1], H, W_IMG)[:, ::-1]
    np.testing.assert_allclose((got_r - got_r[:, :1])[both], got[both], atol=1e-5)


def test_window_predictor_still_reference_subtracts_the_window_held_still():
    import dataclasses

    from seurat_ros.model.network import SeuratNet

    rng = np.random.default_rng(2)
    net = _tiny_net()
    q_uv, q_vis, s_uv, s_vis = _window_inputs(rng)
    hold = lambda a: np.repeat(a[:, :1], a.shape[1], axis=1)  # noqa: E731
    plain = WindowPredictor(net)
    want = plain.predict(q_uv, q_vis, s_uv, s_vis, H, W_IMG) - plain.predict(hold(q_uv), q_vis, hold(s_uv), s_vis,
                                                                            H, W_IMG)
    assert not plain.still_reference                     # the checkpoint's setting: trained without
    for fast in (True, False):
        p = WindowPredictor(net, still_reference=True, fast=fast, chunk=3)
        np.testing.assert_allclose(p.predict(q_uv, q_vis, s_uv, s_vis, H, W_IMG), want, atol=1e-6)
        assert np.all(p.predict(hold(q_uv), q_vis, hold(s_uv), s_vis, H, W_IMG) == 0)   # nothing moves
    trained = SeuratNet(dataclasses.replace(net.cfg, still_reference=True)).eval()
    trained.load_state_dict(net.state_dict())
    p = WindowPredictor(trained)                         # a checkpoint trained with it runs with it
    assert p.still_reference
    np.testing.assert_allclose(p.predict(q_uv, q_vis, s_uv, s_vis, H, W_IMG), want, atol=1e-6)
    p.set_still_reference(False)
    np.testing.assert_allclose(p.predict(q_uv, q_vis, s_uv, s_vis, H, W_IMG),
                               plain.predict(q_uv, q_vis, s_uv, s_vis, H, W_IMG), atol=1e-6)
    p.set_still_reference(None)
    assert p.still_reference


def _still_camera_window(rng, n=6, m=64, w=8, jitter=0.5):
    """A still camera's window: supports on a grid with tracker jitter, visible throughout; queries
    likewise, the last two occluded in the middle frames."""
    g = np.stack(np.meshgrid(np.linspace(8, W_IMG - 8, 8), np.linspace(8, H - 8, m // 8)), -1).reshape(-1, 2)
    s_uv = (g[:, None] + rng.normal(0, jitter, (m, w, 2))).astype(np.float32)
    q0 = np.stack([rng.uniform(10, W_IMG - 10, n), rng.uniform(10, H - 10, n)], -1)
    q_uv = (q0[:, None] + rng.normal(0, jitter, (n, w, 2))).astype(np.float32)
    q_vis = np.ones((n, w), bool)
    q_vis[-2:, 3:6] = False
    return q_uv, q_vis, s_uv, np.ones((m, w), bool)


def test_still_background_finds_a_still_camera_only():
    from seurat_ros.model.lifting import predictor as P

    rng = np.random.default_rng(5)
    _q, _qv, s_uv, s_vis = _still_camera_window(rng, m=64)
    still = P.still_background(s_uv, s_vis, H, W_IMG)
    assert still is not None and still.size == 64 and np.all(np.diff(still) > 0)
    # a quarter of the supports moving by themselves (people walking by) leaves it a still camera
    walk = s_uv.copy()
    walk[::4] += np.linspace(0, 12, 8)[None, :, None].astype(np.float32)
    assert P.still_background(walk, s_vis, H, W_IMG).tolist() == [i for i in range(64) if i % 4]
    # the camera shakes: every support moves together by ~3 px (2.3 % of the image)
    shake = s_uv + np.array([0, 3, -2, 1, 3, -3, 0, 2], np.float32)[None, :, None]
    assert P.still_background(shake, s_vis, H, W_IMG) is None
    # the camera zooms by 1.5 % over the window: corners move ~1 px, every support under 3 px
    zoom = (s_uv - [W_IMG / 2, H / 2]) * np.linspace(1, 1.015, 8)[None, :, None] + [W_IMG / 2, H / 2]
    assert P.still_background(zoom.astype(np.float32), s_vis, H, W_IMG) is not None
    zoom = (s_uv - [W_IMG / 2, H / 2]) * np.linspace(1, 1.04, 8)[None, :, None] + [W_IMG / 2, H / 2]
    assert P.still_background(zoom.astype(np.float32), s_vis, H, W_IMG) is None
    # too few supports seen in every frame
    gaps = s_vis.copy()
    gaps[P.BACKGROUND_MIN - 1:, 4] = False
    assert P.still_background(s_uv, gaps, H, W_IMG) is None
    # at most BACKGROUND_MAX, evenly spaced
    many = np.repeat(s_uv, 3, axis=0)
    got = P.still_background(many, np.ones(many.shape[:2], bool), H, W_IMG)
    assert got.size == P.BACKGROUND_MAX and got[0] == 0 and got[-1] == many.shape[0] - 1


def test_still_tracks_allow_for_a_noisy_trackers_jitter():
    from seurat_ros.model.lifting import predictor as P

    rng = np.random.default_rng(6)
    for jitter in (0.3, 1.2):
        _q, _qv, s_uv, s_vis = _still_camera_window(rng, m=256, jitter=jitter)
        assert abs(P.jitter_px(s_uv) - jitter) < 0.15 * jitter        # second differences see the jitter
        walk = s_uv.copy()
        walk[::4] += np.linspace(0, 12, 8)[None, :, None].astype(np.float32)   # a quarter walks by
        assert abs(P.jitter_px(walk) - jitter) < 0.2 * jitter         # smooth motion does not inflate it
        still = P.still_tracks(walk, s_vis.all(1))
        assert not still[::4].any()                                    # walkers never still
        # at 1.2 px of jitter most still points stray more than 3 px from frame 0 in some frame; at
        # 4 x the jitter most of them are found
        fixed = np.abs(walk - walk[:, :1]).max(axis=(1, 2)) <= P.BACKGROUND_STILL_PX
        assert still.reshape(-1, 4)[:, 1:].mean() > (0.85 if jitter > 1 else 0.98)
        assert still.sum() >= fixed.sum() and (jitter < 1 or still.sum() > 1.5 * fixed.sum())
        assert P.still_background(s_uv, s_vis, H, W_IMG) is not None   # a still camera
    assert P.jitter_px(np.zeros((0, 8, 2), np.float32)) == 0.0


def test_background_offsets_are_the_median_of_the_nearest_still_supports():
    from seurat_ros.model.lifting.predictor import background_offsets

    b_uv0 = np.array([[0, 0], [1, 0], [2, 0], [10, 0], [11, 0], [12, 0]], np.float32)
    b_lr = np.array([[0, 1], [0, 2], [0, 9], [0, -1], [0, -2], [0, -7]], np.float32)
    got = background_offsets(np.array([[0.5, 0], [11.2, 0]], np.float32), b_uv0, b_lr, k=3)
    np.testing.assert_array_equal(got, [[0, 2], [0, -2]])
    assert background_offsets(np.zeros((1, 2), np.float32), b_uv0, b_lr, k=99)[0, 1] == 0  # k > K: all six


def test_window_predictor_background_reference():
    """Under a still camera each query has the depth change the network gives its still
    neighbours subtracted (an occluded one: its own answer held still); queries stay independent;
    a moving camera's window is untouched."""
    from seurat_ros.model.lifting.predictor import background_offsets, still_background

    rng = np.random.default_rng(3)
    net = _tiny_net()
    plain = WindowPredictor(net)
    p = WindowPredictor(net, background_reference=True, background_queries=False, chunk=4)
    q_uv, q_vis, s_uv, s_vis = _still_camera_window(rng)
    got = p.predict(q_uv, q_vis, s_uv, s_vis, H, W_IMG)
    assert p.background_windows == 1 and got.shape == (6, 8) and np.all(got[:, 0] == 0)
    raw = plain.predict(q_uv, q_vis, s_uv, s_vis, H, W_IMG)
    still = still_background(s_uv, s_vis, H, W_IMG)                 # the supports that stay put
    sup = plain.predict(s_uv[still], s_vis[still], s_uv, s_vis, H, W_IMG)
    want = raw[:4] - background_offsets(q_uv[:4, 0], s_uv[still, 0], sup)
    np.testing.assert_allclose(got[:4], want, atol=1e-5)
    held = np.repeat(q_uv[4:, :1], 8, axis=1)
    want_occ = raw[4:] - plain.predict(held, q_vis[4:], s_uv, s_vis, H, W_IMG)
    np.testing.assert_allclose(got[4:], want_occ, atol=1e-5)
    assert np.abs(p.predict(held, q_vis[4:], s_uv, s_vis, H, W_IMG)).max() < 1e-6   # an occluded point held still
    # queries are independent: each alone gets what it got among the others
    for i in (0, 5):
        np.testing.assert_allclose(p.predict(q_uv[i:i + 1], q_vis[i:i + 1], s_uv, s_vis, H, W_IMG), got[i:i + 1],
                                   atol=1e-5)
    # a moving camera (the supports drift by 2, 4 or 6 px/frame, by their depth): nothing changes
    speed = np.array([2.0, 4.0, 6.0], np.float32)[np.arange(s_uv.shape[0]) % 3]
    pan = s_uv + (speed[:, None] * np.arange(8, dtype=np.float32))[:, :, None]
    np.testing.assert_array_equal(p.predict(q_uv, q_vis, pan, s_vis, H, W_IMG),
                                  WindowPredictor(net, chunk=4).predict(q_uv, q_vis, pan, s_vis, H, W_IMG))
    assert p.background_windows == 4
    with_sym = WindowPredictor(net, background_reference=True, symmetric=True)
    assert np.isfinite(with_sym.predict(q_uv, q_vis, s_uv, s_vis, H, W_IMG)).all()


def _turning_camera_window(rng, m=256, n=6, w=8, jitter=0.3, yaw=0.01, move=(0.0, 0.0, 0.0)):
    """A camera that turns by `yaw` (and pitches by half that) rad per frame and moves by `move`
    m per frame, over a scene 2-10 m deep: (q_uv, q_vis, s_uv, s_vis) px, the supports' true log
    depth ratios (m, w); the last two queries occluded in the middle frames."""
    f = 100.0
    k = np.array([[f, 0, W_IMG / 2], [0, f, H / 2], [0, 0, 1]])
    uv0 = np.stack([rng.uniform(5, W_IMG - 5, m + n), rng.uniform(5, H - 5, m + n)], -1)
    z = rng.uniform(2.0, 10.0, m + n)
    xyz = (np.linalg.inv(k) @ np.c_[uv0, np.ones(m + n)].T).T * z[:, None]                  # (P, 3)
    uv, lr = [], []
    for t in range(w):
        a, b = yaw * t, 0.5 * yaw * t
        ry = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
        rx = np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]])
        c = (rx @ ry @ (xyz - t * np.asarray(move)).T).T
        p = (k @ c.T).T
        uv.append(p[:, :2] / p[:, 2:])
        lr.append(np.log(c[:, 2] / z))
    uv = (np.stack(uv, 1) + rng.normal(0, jitter, (m + n, w, 2))).astype(np.float32)
    q_vis = np.ones((n, w), bool)
    q_vis[-2:, 3:6] = False
    return uv[m:], q_vis, uv[:m], np.ones((m, w), bool), np.stack(lr, 1)[:m]


def test_homography_background_finds_a_turning_camera_and_its_depth_ratios():
    from seurat_ros.model.lifting import predictor as P

    rng = np.random.default_rng(8)
    _q, _qv, s_uv, s_vis, lr = _turning_camera_window(rng)
    assert P.still_background(s_uv, s_vis, H, W_IMG) is None                 # the camera moves the image
    got = P.homography_background(s_uv, s_vis)
    assert got is not None
    idx, geo, hs = got
    assert idx.size == P.BACKGROUND_MAX and hs.shape == (8, 3, 3) and geo.shape == (idx.size, 8)
    np.testing.assert_allclose(np.linalg.det(hs), 1.0, atol=1e-9)
    # the geometry's depth ratios are the true ones (a turn of 4 degrees changes them by up to 5 %):
    # exactly without tracker jitter, within the homographies' fit to 0.3 px of it with
    exact = P.homography_background(*_turning_camera_window(np.random.default_rng(8), jitter=0.0)[2:4])
    assert np.abs(exact[1] - lr[exact[0]]).max() < 1e-6
    err = np.abs(geo - lr[idx])
    assert np.abs(lr).max() > 0.03 and np.median(err) < 1e-3 and err.max() < 0.15 * np.abs(lr).max()
    # a quarter of the supports moving by themselves are left out
    walk = s_uv.copy()
    walk[::4] += np.linspace(0, 12, 8)[None, :, None].astype(np.float32)
    idx, _geo, _hs = P.homography_background(walk, s_vis)
    assert not np.isin(idx, np.arange(0, 256, 4)).any()
    # a camera that also moves, 5 cm a frame (forward, or sideways: parallax), is not a turning one
    for move in ((0.0, 0.0, 0.05), (0.05, 0.0, 0.0)):
        _q, _qv, s_uv, s_vis, _lr = _turning_camera_window(rng, move=move)
        assert P.homography_background(s_uv, s_vis) is None
    # too few supports seen in every frame, or with finite positions
    gaps = s_vis.copy()
    gaps[P.BACKGROUND_MIN - 1:, 4] = False
    assert P.homography_background(s_uv, gaps) is None
    _q, _qv, s_uv, s_vis, _lr = _turning_camera_window(rng)
    s_uv[P.BACKGROUND_MIN - 1:, 4] = np.nan
    assert P.homography_background(s_uv, s_vis) is None


def test_window_predictor_background_reference_under_a_turning_camera():
    """Each query has subtracted the network's error on the background (its answer for the
    supports the homographies map less their geometric depth ratio); an occluded query its own
    answer as the background would carry it, less that one's geometry; queries stay independent."""
    from seurat_ros.model.lifting.predictor import background_offsets, homography_background, map_through

    rng = np.random.default_rng(9)
    net = _tiny_net()
    plain = WindowPredictor(net)
    p = WindowPredictor(net, background_reference=True, background_queries=False, chunk=4)
    q_uv, q_vis, s_uv, s_vis, _lr = _turning_camera_window(rng, m=64)
    got = p.predict(q_uv, q_vis, s_uv, s_vis, H, W_IMG)
    assert p.background_windows == p.homography_windows == 1 and np.all(got[:, 0] == 0)
    raw = plain.predict(q_uv, q_vis, s_uv, s_vis, H, W_IMG)
    idx, geo, hs = homography_background(s_uv, s_vis)
    sup = plain.predict(s_uv[idx], s_vis[idx], s_uv, s_vis, H, W_IMG)
    np.testing.assert_allclose(got[:4], raw[:4] - background_offsets(q_uv[:4, 0], s_uv[idx, 0], sup - geo), atol=1e-5)
    carried, carried_lr = map_through(hs, q_uv[4:, 0].astype(np.float64))
    held = plain.predict(carried.astype(np.float32), q_vis[4:], s_uv, s_vis, H, W_IMG)
    np.testing.assert_allclose(got[4:], raw[4:] - (held - carried_lr), atol=1e-5)
    for i in (0, 5):
        np.testing.assert_allclose(p.predict(q_uv[i:i + 1], q_vis[i:i + 1], s_uv, s_vis, H, W_IMG), got[i:i + 1],
                                   atol=1e-5)
    # its turning-camera part off: the window is a moving camera's, untouched
    off = WindowPredictor(net, background_reference=True, background_homography=False, background_queries=False,
                          chunk=4)
    np.testing.assert_array_equal(off.predict(q_uv, q_vis, s_uv, s_vis, H, W_IMG),
                                  WindowPredictor(net, chunk=4).predict(q_uv, q_vis, s_uv, s_vis, H, W_IMG))
    assert off.background_windows == 0


def _turning_k() -> np.ndarray:
    """The intrinsics of `_turning_camera_window`."""
    return np.array([[100.0, 0, W_IMG / 2], [0, 100.0, H / 2], [0, 0, 1]])


def test_kabsch_and_plane_translation_recover_the_motion():
    from seurat_ros.model.lifting import rotation as R

    rng = np.random.default_rng(20)
    a, b = 0.07, -0.03
    r = (np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
         @ np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]]))
    b0 = rng.normal(size=(40, 3))
    b0 /= np.linalg.norm(b0, axis=1, keepdims=True)
    np.testing.assert_allclose(R.kabsch(b0, b0 @ r.T), r, atol=1e-12)
    # a plane facing the camera at depth 5 m, the camera moved by t: the parallax says t / 5
    k = _turning_k()
    uv0 = np.stack([rng.uniform(5, W_IMG - 5, 200), rng.uniform(5, H - 5, 200)], -1)
    xyz = np.c_[uv0, np.ones(200)] @ np.linalg.inv(k).T * 5.0
    t = np.array([0.01, -0.005, 0.02])
    p1 = R.project(xyz + t, k)
    np.testing.assert_allclose(R.plane_translation(uv0, p1, k), t / 5.0, rtol=0.05, atol=2e-5)


def test_rotation_background_fits_a_turning_camera_with_its_intrinsics():
    """With the intrinsics, one rotation per frame: the depth ratios are exact without tracker
    jitter and closer to the truth than the homographies' with it; a camera that travels is not a
    turning one, one that moves by millimetres is; things that move by themselves are left out."""
    from seurat_ros.model.lifting import predictor as P
    from seurat_ros.model.lifting.rotation import rotation_background

    k = _turning_k()
    _q, _qv, s_uv, s_vis, lr = _turning_camera_window(np.random.default_rng(8), jitter=0.0)
    idx, geo, hs = rotation_background(s_uv, s_vis, k)
    assert idx.size == P.BACKGROUND_MAX and hs.shape == (8, 3, 3) and geo.shape == (idx.size, 8)
    assert np.abs(geo - lr[idx]).max() < 1e-6
    np.testing.assert_allclose(np.linalg.det(hs), 1.0, atol=1e-9)
    # 0.6 px of jitter: a tenth of the homographies' error; at 1 px their eigenvalue test fails
    for seed in range(3):
        _q, _qv, s_uv, s_vis, lr = _turning_camera_window(np.random.default_rng(30 + seed), jitter=0.6)
        err = [np.median(np.abs(got[1] - lr[got[0]])) for got in (rotation_background(s_uv, s_vis, k),
                                                                    P.homography_background(s_uv, s_vis))]
        assert err[0] < 0.3 * err[1], err
        assert rotation_background(s_uv, s_vis, k)[1].tobytes() == rotation_background(s_uv, s_vis, k)[1].tobytes()
        _q, _qv, s_uv, s_vis, lr = _turning_camera_window(np.random.default_rng(30 + seed), jitter=1.0)
        idx, geo, _hs = rotation_background(s_uv, s_vis, k)
        assert np.median(np.abs(geo - lr[idx])) < 5e-4 and P.homography_background(s_uv, s_vis) is None
    # 5 cm a frame forward is a travelling camera; 1 mm a frame at 2-10 m is not
    rng = np.random.default_rng(9)
    _q, _qv, s_uv, s_vis, _lr = _turning_camera_window(rng, move=(0.0, 0.0, 0.05))
    assert rotation_background(s_uv, s_vis, k) is None
    _q, _qv, s_uv, s_vis, lr = _turning_camera_window(rng, move=(0.0, 0.0, 0.001))
    idx, geo, _hs = rotation_background(s_uv, s_vis, k)
    assert np.median(np.abs(geo - lr[idx])) < 2e-3
    # sideways, a translation looks like a turn: only the supports whose parallax stays within the
    # still-track limit are background, so the error it leaves stays that small
    for move in (0.01, 0.05):
        _q, _qv, s_uv, s_vis, lr = _turning_camera_window(rng, move=(move, 0.0, 0.0))
        got = rotation_background(s_uv, s_vis, k)
        assert got is None or np.median(np.abs(got[1] - lr[got[0]])) < 0.15 * move
    # intrinsics that are not the camera's (half or twice its focal length) do not explain a turn of 8
    # degrees: no rotation background (the predictor falls back to the homographies)
    _q, _qv, s_uv2, s_vis2, _lr = _turning_camera_window(np.random.default_rng(1), jitter=0.6, yaw=0.02)
    assert rotation_background(s_uv2, s_vis2, k) is not None
    for scale in (0.5, 2.0):
        wrong = k.copy()
        wrong[0, 0] *= scale
        wrong[1, 1] *= scale
        assert rotation_background(s_uv2, s_vis2, wrong) is None
    # a quarter of the supports moving by themselves are left out
    walk = s_uv.copy()
    walk[::4] += np.linspace(0, 12, 8)[None, :, None].astype(np.float32)
    idx, _geo, _hs = rotation_background(walk, s_vis, k)
    assert not np.isin(idx, np.arange(0, 256, 4)).any()
    # too few supports seen in every frame, or with finite positions
    gaps = s_vis.copy()
    gaps[P.BACKGROUND_MIN - 1:, 4] = False
    assert rotation_background(s_uv, gaps, k) is None
    s_uv = s_uv.copy()
    s_uv[P.BACKGROUND_MIN - 1:, 4] = np.nan
    assert rotation_background(s_uv, s_vis, k) is None


def test_window_predictor_fits_rotations_where_it_has_the_intrinsics():
    """K given: the turning camera's background is the rotations'; without K, with
    background_rotation off, or where no rotation maps the supports, the homographies'; a
    malformed K is refused."""
    from seurat_ros.model.lifting.predictor import background_queries, homography_background
    from seurat_ros.model.lifting.rotation import rotation_background

    net = _tiny_net()
    k = _turning_k()
    q_uv, q_vis, s_uv, s_vis, _lr = _turning_camera_window(np.random.default_rng(12), m=64, jitter=0.6)
    for p, kk, fit in ((WindowPredictor(net, background_reference=True), k, rotation_background(s_uv, s_vis, k)),
                       (WindowPredictor(net, background_reference=True), None, homography_background(s_uv, s_vis)),
                       (WindowPredictor(net, background_reference=True, background_rotation=False), k,
                        homography_background(s_uv, s_vis))):
        got = p.predict(q_uv, q_vis, s_uv, s_vis, H, W_IMG, K=kk)
        assert p.homography_windows == 1
        bg, bg_lr = background_queries(q_uv, q_vis, s_uv, s_vis, fit[2])
        assert bg.any()
        np.testing.assert_allclose(got[bg], bg_lr, atol=1e-6)
    for bad in (np.eye(2), np.full((3, 3), np.nan), np.zeros((3, 3))):
        with pytest.raises(ValueError, match="intrinsics"):
            WindowPredictor(net, background_reference=True).predict(q_uv, q_vis, s_uv, s_vis, H, W_IMG, K=bad)
    # a camera passing a wall (2 cm a frame along a plane at 30 degrees) is no rotation's, but the
    # plane's homography maps it, exactly: the predictor falls back to it
    from seurat_ros.model.lifting.rotation import project

    rng = np.random.default_rng(5)
    uv0 = np.stack([rng.uniform(5, W_IMG - 5, 262), rng.uniform(5, H - 5, 262)], -1)
    b = np.c_[uv0, np.ones(262)] @ np.linalg.inv(k).T
    n = np.array([np.sin(np.pi / 6), 0.0, np.cos(np.pi / 6)])
    xyz = b * (5.0 / (b @ n))[:, None]                                  # on the plane n . X = 5 m
    step = 0.02 * np.array([np.cos(np.pi / 6), 0.0, -np.sin(np.pi / 6)])
    uv = np.stack([project(xyz - t * step, k) for t in range(8)], 1) + rng.normal(0, 0.3, (262, 8, 2))
    s_uv, q_uv = uv[:256].astype(np.float32), uv[256:].astype(np.float32)
    s_vis, q_vis = np.ones((256, 8), bool), np.ones((6, 8), bool)
    assert rotation_background(s_uv, s_vis, k) is None
    p = WindowPredictor(net, background_reference=True)
    got = p.predict(q_uv, q_vis, s_uv, s_vis, H, W_IMG, K=k)
    bg, bg_lr = background_queries(q_uv, q_vis, s_uv, s_vis, homography_background(s_uv, s_vis)[2])
    assert p.homography_windows == 1 and bg.all()
    np.testing.assert_allclose(got, bg_lr, atol=1e-6)
    true_lr = np.log((xyz[256:, None] - np.arange(8)[None, :, None] * step)[..., 2] / xyz[256:, None, 2])
    assert np.abs(got - true_lr).max() < 0.2 * np.abs(true_lr).max()


def test_background_queries_take_the_backgrounds_depth_ratio():
    """A query that passes the background's own test (within the still-track limit of where the
    background takes it in every frame it is seen, at least two) gets the geometry's depth ratio:
    none under a still camera, the homographies' under a turning one; a query that moves by
    itself, jumps while hidden or is seen once keeps the network's answer less the reference;
    queries stay independent."""
    from seurat_ros.model.lifting.predictor import background_queries, homography_background, map_through

    rng = np.random.default_rng(11)
    net = _tiny_net()
    q_uv, q_vis, s_uv, s_vis = _still_camera_window(rng, n=8)              # the last two hidden in frames 3-5
    q_uv[1] += np.linspace(0, 10, 8)[:, None].astype(np.float32)          # query 1 walks 10 px
    q_uv[6, 6:] += 6.0                                                     # query 6 jumps 6 px after it is hidden
    q_vis[5, 1:] = False                                                   # query 5 is seen in frame 0 only
    q_vis[4, :2] = False                                                   # query 4 is hidden in frames 0-1 too
    q_uv[4, :2] = q_uv[4, 2]                                               # (filled with its first visible position)
    bg, lr = background_queries(q_uv, q_vis, s_uv, s_vis, None)
    assert bg.tolist() == [True, False, True, True, True, False, False, True]
    assert lr.shape == (5, 8) and not lr.any()
    nan = q_uv.copy()
    nan[0, 3] = np.nan
    assert not background_queries(nan, q_vis, s_uv, s_vis, None)[0][0]
    on = WindowPredictor(net, background_reference=True, chunk=4)
    off = WindowPredictor(net, background_reference=True, background_queries=False, chunk=4)
    got, ref = on.predict(q_uv, q_vis, s_uv, s_vis, H, W_IMG), off.predict(q_uv, q_vis, s_uv, s_vis, H, W_IMG)
    assert np.all(got[bg] == 0) and np.abs(ref[bg]).max() > 0 and on.background_query_count == 5
    np.testing.assert_allclose(got[~bg], ref[~bg], atol=1e-5)          # the others' answers stay
    for i in (0, 1, 4, 6):
        np.testing.assert_allclose(on.predict(q_uv[i:i + 1], q_vis[i:i + 1], s_uv, s_vis, H, W_IMG), got[i:i + 1],
                                   atol=1e-5)
    # background queries are not decoded: a window of them alone never runs the network
    def no_network(*_a, **_k):
        raise AssertionError("the network ran")

    alone = WindowPredictor(net, background_reference=True)
    alone._estimate = no_network
    assert not alone.predict(q_uv[bg], q_vis[bg], s_uv, s_vis, H, W_IMG).any()
    # a turning camera: the queries it carries get the homographies' ratios (true to the fit's error)
    q_uv, q_vis, s_uv, s_vis, _lr = _turning_camera_window(np.random.default_rng(12), m=256, n=6)
    _idx, _geo, hs = homography_background(s_uv, s_vis)
    q_uv[5, 4:] += 8.0                                                     # query 5, hidden in 3-5, reappears 8 px off
    bg, lr = background_queries(q_uv, q_vis, s_uv, s_vis, hs)
    assert bg.tolist() == [True] * 5 + [False]
    np.testing.assert_allclose(lr, map_through(hs, q_uv[:5, 0].astype(np.float64))[1], atol=1e-6)
    got = on.predict(q_uv, q_vis, s_uv, s_vis, H, W_IMG)
    np.testing.assert_allclose(got[:5], lr - lr[:, :1], atol=1e-6)
    assert np.abs(lr).max() > 0.01
    # no background: nothing is tested, the window is the network's alone
    qs = _still_camera_window(rng)
    speed = np.array([2.0, 4.0, 6.0], np.float32)[np.arange(qs[2].shape[0]) % 3]
    pan = qs[2] + (speed[:, None] * np.arange(8, dtype=np.float32))[:, :, None]
    np.testing.assert_array_equal(on.predict(qs[0], qs[1], pan, qs[3], H, W_IMG),
                                  WindowPredictor(net, chunk=4).predict(qs[0], qs[1], pan, qs[3], H, W_IMG))


REPO = __import__("pathlib").Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("name,rel", [("shipped", "model/weights/seurat.pt"),
                                      ("room_world", "model/ablations/room_world/seurat.pt"),
                                      ("varied_last", "model/checkpoints/varied/last.pt"),
                                      ("one_branch", "model/ablations/one_branch/seurat.pt")])
def test_window_predictor_equals_the_reference(name, rel):
    """The shipped checkpoints give what they gave when forward, the fast path and its fused
    kernels were three implementations (test/data/network_reference.pt, commit 76f78c7)."""
    fx = torch.load(REPO / "test" / "data" / "network_reference.pt", weights_only=True)
    win = [fx[k].numpy() for k in ("q_uv", "q_vis", "s_uv", "s_vis")]
    h, w = int(fx["height"]), int(fx["width"])
    pred = WindowPredictor.from_checkpoint(REPO / rel, chunk=16, fast=False)
    np.testing.assert_allclose(pred.predict(*win, h, w), fx[f"{name}/plain"].numpy(), atol=1e-6, rtol=0)
    if name == "one_branch":
        assert not WindowPredictor(pred.net).fast                     # the fast path needs two branches
        return
    fast = WindowPredictor(pred.net, chunk=16)
    assert fast.fast and fast.fused
    np.testing.assert_allclose(fast.predict(*win, h, w), fx[f"{name}/fast"].numpy(), atol=1e-6, rtol=0)
    np.testing.assert_allclose(WindowPredictor(pred.net, iters=2).predict(*win, h, w),
                               fx[f"{name}/fast_iters2"].numpy(), atol=1e-6, rtol=0)


def test_precision_is_one_enum_and_the_predictor_leaves_the_process_alone(monkeypatch):
    from seurat_ros.model.lifting import predictor as mw
    from seurat_ros.model.lifting.predictor import Precision, resolve_precision

    assert Precision("bf16_weights") is Precision.BF16_WEIGHTS and Precision.FP32 == "fp32"
    assert WindowPredictor.PRECISIONS == ("fp32", "bf16", "bf16_weights")
    assert resolve_precision("fp32") is Precision.FP32 and resolve_precision(Precision.BF16) is Precision.BF16
    monkeypatch.setattr(mw, "cpu_has_fast_bf16", lambda: True)
    assert resolve_precision("auto") is Precision.BF16_WEIGHTS and resolve_precision("auto", "cuda") is Precision.FP32
    with pytest.raises(ValueError, match="precision 'fp16'"):
        resolve_precision("fp16")
    net = _tiny_net()
    assert WindowPredictor(net, precision="auto").precision is Precision.BF16_WEIGHTS
    assert WindowPredictor(net, bf16=True).precision is Precision.BF16                 # the older spelling
    assert WindowPredictor(net, pure_bf16=True, fast=False).precision is Precision.FP32  # float32 off the fast path
    # constructing and running a predictor changes no process-wide state (entry points do)
    called = []
    monkeypatch.setattr(mw, "keep_freed_memory", lambda: called.append(1) or True)
    p = WindowPredictor(net)
    rng = np.random.default_rng(2)
    p.predict(*_window_inputs(rng), H, W_IMG)
    assert called == []


def test_entry_points_keep_freed_memory(monkeypatch):
    import argparse

    from seurat_ros.commands import replay
    from seurat_ros.model.lifting import predictor as mw

    called = []
    monkeypatch.setattr(mw, "keep_freed_memory", lambda: called.append(1) or True)
    with pytest.raises(Exception):  # a missing checkpoint fails after the process is tuned
        replay.build_lifter(argparse.Namespace(checkpoint="/nonexistent.pt", device="cpu", threads=0))
    assert called == [1]


def _save_ckpt(path, net):
    torch.save({"model": net.state_dict(), "config": net.cfg.to_dict()}, path)


def test_checkpoint_methods_on_a_synth_scene(tmp_path):
    from seurat_ros.model import baselines
    from seurat_ros.model.synth import SceneConfig, make_scene

    net = _tiny_net()
    ckpt = tmp_path / "tiny.pt"
    _save_ckpt(ckpt, net)
    pred = WindowPredictor.from_checkpoint(ckpt)
    scene = make_scene(5, SceneConfig(num_frames=14, height=H, width=W_IMG, num_queries=24, render=False))
    t_all = scene.num_frames
    scene.mono_depth = np.full((t_all, H, W_IMG), 4.0, np.float32)
    res = predict_scene(scene, pred, window=8, stride=4, metric="offline", grid=6)
    started = np.arange(t_all)[:, None] >= scene.query_first[None]
    fin = np.isfinite(res["ratio"])
    assert fin[started & scene.query.alive].all()
    assert (res["ratio"][fin] > 0).all()
    names = register_seurat_methods(extra={"tiny": {"checkpoint": ckpt, "window": 8, "stride": 4, "grid": 6},
                                           "tiny_whole": {"checkpoint": ckpt, "window": 0, "grid": 6}},
                                    weights=tmp_path / "absent.pt")
    assert names == ["tiny", "tiny_whole"]
    d = baselines.METHODS["tiny"](scene)
    np.testing.assert_allclose(d, res["depth"], rtol=1e-6, equal_nan=True)
    dw = baselines.METHODS["tiny_whole"](scene)
    assert dw.shape == (t_all, scene.query.num_tracks) and np.isfinite(dw[scene.query.vis]).all()
    with pytest.raises(ValueError):
        register_seurat_methods(extra={"bad": {"checkpoint": tmp_path / "nope.pt"}})
    with pytest.raises(ValueError):
        register_seurat_methods(extra={"bad": {"checkpoint": ckpt, "colour": 1}})
    names = register_seurat_methods(extra={"tiny_bf16": {"checkpoint": ckpt, "grid": 6, "precision": "bf16_weights",
                                                         "iters": 1, "symmetric": 1}},
                                    weights=tmp_path / "absent.pt")
    db = baselines.METHODS["tiny_bf16"](scene)
    assert names == ["tiny_bf16"] and db.shape == d.shape and np.isfinite(db[scene.query.vis]).all()
    assert not np.allclose(db, d, equal_nan=True)
    with pytest.raises(ValueError, match="precision"):
        register_seurat_methods(extra={"bad": {"checkpoint": ckpt, "precision": "int8"}})


_FAULTS_SCRIPT = """
import json, resource, sys
import numpy as np, torch
import seurat_ros.model.lifting.predictor as mw
if sys.argv[1] == "keep":
    assert mw.keep_freed_memory() and mw.keep_freed_memory()      # idempotent
else:
    mw._MALLOC_KEPT = False                                       # glibc's defaults stay
torch.set_num_threads(1)
p = mw.WindowPredictor.from_checkpoint(None, precision="fp32", iters=1)
rng = np.random.default_rng(0)
q, s = rng.uniform(0, 256, (1000, 8, 2)).astype(np.float32), rng.uniform(0, 256, (576, 8, 2)).astype(np.float32)
args = (q, np.ones((1000, 8), bool), s, np.ones((576, 8), bool), 256, 256)
p.predict(*args); p.predict(*args)
faults = []
for _ in range(8):
    f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    p.predict(*args)
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
print(json.dumps(faults))
"""


@pytest.mark.slow
@pytest.mark.skipif(not __import__("sys").platform.startswith("linux"), reason="glibc malloc, Linux rusage")
def test_keep_freed_memory_stops_page_faults_per_window():
    import json
    import subprocess
    import sys

    faults = {}
    for mode in ("keep", "default"):
        res = subprocess.run([sys.executable, "-c", _FAULTS_SCRIPT, mode], capture_output=True, text=True, timeout=300)
        assert res.returncode == 0, res.stderr[-2000:]
        faults[mode] = json.loads(res.stdout.strip().splitlines()[-1])
    # With memory kept, a warmed-up window reuses the pages of the last one: most windows fault
    # in nothing (an occasional arena growth is 500-1000 faults). glibc's defaults map fresh
    # pages for part of the activations (2 600-11 000 faults per window on the 2-core VMs seen;
    # fewer where its dynamic mmap threshold has grown), so they fault more overall.
    assert float(np.median(faults["keep"])) <= 256, faults
    assert sum(faults["keep"]) * 2 < sum(faults["default"]), faults
