"""The synthetic world (model/synth.py): geometry, tracks, noise, rendering."""
from __future__ import annotations


import numpy as np
import pytest

from seurat_ros.model.scene import Scene
from seurat_ros.model.synth import (CAMERA_FAMILIES, SPLITS, SceneConfig, TrackerNoise, make_scene, scene_seeds,
                         split_of)

FAST = SceneConfig(render=False)


@pytest.fixture(scope="module")
def fast_scenes() -> dict[str, Scene]:
    """One tracks-only scene per camera family."""
    return {fam: make_scene(11 + k, SceneConfig(render=False, family=fam)) for k, fam in enumerate(CAMERA_FAMILIES)}


def _tracks_equal(a, b) -> bool:
    return (np.array_equal(a.uv, b.uv, equal_nan=True) and np.array_equal(a.vis, b.vis)
            and np.array_equal(a.alive, b.alive) and np.array_equal(a.ids, b.ids))


def test_deterministic_per_seed():
    a, b = make_scene(5, FAST), make_scene(5, FAST)
    assert a.family == b.family
    for name in ("query", "query_gt", "support", "support_gt"):
        assert _tracks_equal(getattr(a, name), getattr(b, name)), name
    np.testing.assert_array_equal(a.query_xyz, b.query_xyz)
    np.testing.assert_array_equal(a.K, b.K)


def test_different_seeds_differ():
    a, b = make_scene(1, FAST), make_scene(2, FAST)
    assert not np.array_equal(a.K, b.K)
    n = min(a.query_xyz.shape[1], b.query_xyz.shape[1])
    assert not np.allclose(a.query_xyz[:, :n], b.query_xyz[:, :n])


def test_shapes_and_dtypes(fast_scenes):
    cfg = SceneConfig()
    for sc in fast_scenes.values():
        T, N = cfg.num_frames, cfg.num_queries
        M = sc.support.num_tracks
        assert M >= (256 // 8) ** 2
        assert sc.K.shape == (3, 3) and sc.K.dtype == np.float64
        assert (sc.height, sc.width) == (cfg.height, cfg.width)
        for tr, n in ((sc.query, N), (sc.query_gt, N), (sc.support, M), (sc.support_gt, M)):
            assert tr.uv.shape == (T, n, 2) and tr.uv.dtype == np.float32
            assert tr.vis.shape == (T, n) and tr.vis.dtype == bool
            assert tr.alive.shape == (T, n) and tr.alive.dtype == bool
            assert tr.ids.shape == (n,) and tr.ids.dtype == np.uint32
            assert np.all(tr.alive | ~tr.vis), "visible implies alive"
            assert np.all(np.isfinite(tr.uv) == tr.alive[..., None]), "finite exactly where alive"
        assert sc.query_first.shape == (N,)
        assert sc.query_depth.shape == (T, N) and sc.query_depth.dtype == np.float32
        assert sc.query_xyz.shape == (T, N, 3) and sc.query_xyz.dtype == np.float32
        assert sc.support_depth.shape == (T, M)
        assert sc.images is None and sc.depth is None and sc.mono_depth is None
        assert sc.meta["family"] == sc.family and sc.meta["split"] == "train"


def test_depth_is_z_and_projection_matches(fast_scenes):
    for sc in fast_scenes.values():
        np.testing.assert_array_equal(sc.query_depth, sc.query_xyz[..., 2])
        alive = sc.query_gt.alive
        xyz = sc.query_xyz.astype(np.float64)[alive]
        uvw = xyz @ sc.K.T
        uv = uvw[:, :2] / uvw[:, 2:3]
        np.testing.assert_allclose(uv, sc.query_gt.uv[alive], atol=2e-3)
        assert np.all(xyz[:, 2] > 0)


def test_query_first_is_first_visible(fast_scenes):
    for sc in fast_scenes.values():
        gt = sc.query_gt
        idx = np.arange(gt.num_tracks)
        assert np.all(gt.vis[sc.query_first, idx])
        before = np.arange(sc.num_frames)[:, None] < sc.query_first[None]
        assert not np.any(gt.alive & before) and not np.any(sc.query.alive & before)
        # the tracker is given the query point: exact at its query frame
        np.testing.assert_array_equal(sc.query.uv[sc.query_first, idx], gt.uv[sc.query_first, idx])


def test_queries_mix_objects_and_background():
    n_nonrigid = 0
    for seed in range(6):
        sc = make_scene(seed, FAST)
        obj = sc.meta["query_obj"]
        assert np.any(obj == -1), "some queries on the background"
        if sc.meta["num_objects"]:
            assert np.any(obj >= 0), "some queries on objects"
            rigid = np.asarray(sc.meta["object_rigid"])
            n_nonrigid += int(np.sum(~rigid[obj[obj >= 0]]))
    assert n_nonrigid > 0, "queries on the non-rigid objects"


def test_camera_motion_families(fast_scenes):
    for fam, sc in fast_scenes.items():
        Twc = sc.meta["T_world_cam"]
        c, R = Twc[:, :3, 3], Twc[:, :3, :3]
        travel = np.linalg.norm(c - c[0], axis=1).max()
        rot = max(np.arccos(np.clip((np.trace(R[0].T @ R[t]) - 1) / 2, -1, 1)) for t in range(len(R)))
        if fam == "static":
            assert travel == 0.0 and rot == 0.0
        elif fam == "rotation":
            assert travel == 0.0 and rot > np.deg2rad(5)
        elif fam == "dolly":
            fwd = (c[-1] - c[0]) / np.linalg.norm(c[-1] - c[0])
            assert travel > 2.0 and fwd @ R[0][:, 2] > 0.8      # moves forward along the view
        elif fam == "orbit":
            tgt = np.asarray(sc.meta["camera"]["orbit_target"])
            dist = np.linalg.norm(c - tgt, axis=1)
            assert np.ptp(dist) < 0.1 * dist.mean() + 0.05 and rot > np.deg2rad(10)
        elif fam == "shake":
            assert 0.0 < travel < 0.3 and 0.0 < rot < np.deg2rad(5)


def test_dolly_gives_large_depth_ratios():
    best = []
    for seed in range(3):
        sc = make_scene(100 + seed, SceneConfig(render=False, family="dolly"))
        d = np.where(sc.query_gt.alive, sc.query_depth, np.nan)
        first = d[sc.query_first, np.arange(d.shape[1])]
        r = d / first[None]
        best.append(np.nanmax(np.maximum(r, 1 / r)))
    print("dolly max depth ratio per scene:", np.round(best, 2))
    assert max(best) > 3.0


@pytest.mark.slow
def test_support_covers_image_at_any_window_start(fast_scenes):
    g = 24
    for fam, sc in fast_scenes.items():
        H, W = sc.height, sc.width
        cs = np.stack(np.meshgrid((np.arange(g) + 0.5) * W / g - 0.5, (np.arange(g) + 0.5) * H / g - 0.5), -1)
        cs = cs.reshape(-1, 2)
        fracs = []
        for t in range(sc.num_frames):
            vis = sc.support_gt.vis[t]
            pts = sc.support_gt.uv[t, vis]                                   # (V, 2)
            d = np.abs(cs[:, None, :] - pts[None]).max(-1).min(1)            # Chebyshev distance
            fracs.append(np.mean(d <= 0.5 * W / g + 1.0))
        print(fam, "24x24 coverage min over window starts:", round(min(fracs), 3))
        assert min(fracs) > 0.9, (fam, fracs)


def test_visibility_false_outside_image(fast_scenes):
    for sc in fast_scenes.values():
        for tr in (sc.query_gt, sc.support_gt):
            uv = np.where(tr.vis[..., None], tr.uv, 0.0)
            assert np.all(uv[..., 0] >= -0.5) and np.all(uv[..., 0] < sc.width - 0.5)
            assert np.all(uv[..., 1] >= -0.5) and np.all(uv[..., 1] < sc.height - 0.5)
        # support tracks appear over time and some get occluded
        assert np.any(sc.support_gt.alive[-1] & ~sc.support_gt.alive[0])


def test_oracle_noise_is_truth():
    sc = make_scene(3, SceneConfig(render=False, tracker_noise=TrackerNoise.oracle()))
    assert _tracks_equal(sc.query, sc.query_gt)
    assert _tracks_equal(sc.support, sc.support_gt)


def test_tracker_noise_model():
    noisy = make_scene(4, SceneConfig(render=False, tracker_noise=TrackerNoise(lost_prob_per_frame=0.02)))
    clean = make_scene(4, SceneConfig(render=False, tracker_noise=TrackerNoise.oracle()))
    assert _tracks_equal(noisy.query_gt, clean.query_gt), "noise never changes the truth"
    q, g = noisy.support, noisy.support_gt
    both = q.alive & g.alive
    err = np.linalg.norm(q.uv[both] - g.uv[both], axis=-1)
    assert 0.1 < np.median(err) < 3.0
    assert np.all(g.alive | ~q.alive), "noise only removes"
    lost = g.alive & ~q.alive
    assert lost.any()
    # once lost, a track stays lost
    first_lost = np.argmax(lost, axis=0)
    for m in np.nonzero(lost.any(0))[0][:50]:
        assert not q.alive[first_lost[m]:, m].any()
    flips = (q.vis != g.vis) & both
    assert 0.005 < flips.sum() / both.sum() < 0.1


def test_splits_disjoint_and_seeds():
    names = list(SPLITS)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            ra, rb = SPLITS[a], SPLITS[b]
            assert ra.stop <= rb.start or rb.stop <= ra.start
    assert scene_seeds("val", 3) == [1_000_000, 1_000_001, 1_000_002]
    assert split_of(scene_seeds("test", 1)[0]) == "test"
    assert make_scene(scene_seeds("test", 1)[0], FAST).meta["split"] == "test"
    with pytest.raises(ValueError):
        scene_seeds("nope", 1)


@pytest.mark.parametrize("bad", [dict(num_frames=1), dict(height=4), dict(num_queries=0),
                                 dict(family="teleport"), dict(num_objects=(5, 2)),
                                 dict(support_spacing_px=0.1), dict(mono_depth_strength=-1.0),
                                 dict(height=100_000, width=100_000)])
def test_bad_config_is_a_clear_error(bad):
    with pytest.raises(ValueError):
        make_scene(0, SceneConfig(render=False, **bad))


def test_other_sizes_and_no_objects():
    sc = make_scene(7, SceneConfig(render=False, num_frames=10, height=120, width=200, num_queries=50,
                                   num_objects=(0, 0)))
    assert sc.query.uv.shape == (10, 50, 2) and sc.width == 200 and sc.height == 120
    assert np.all(sc.meta["query_obj"] == -1)
    np.testing.assert_allclose(sc.K[0, 2], (200 - 1) / 2) 


def test_bench_command_prints_its_figures(capsys):
    # the speed target (< 50 ms CPU per tracks-only scene) is checked by `python -m seurat_ros.model.synth
    # --bench`, not by a timed test: this checks that the command measures and prints
    from seurat_ros.model.synth import main

    assert main(["--bench", "-n", "3", "--render-n", "0"]) == 0
    out = capsys.readouterr().out
    fast = out.splitlines()[0]
    assert fast.startswith("make_scene(render=False): CPU median ") and "supporting tracks median" in fast
    ms = float(fast.split("CPU median ")[1].split(" ms")[0])
    assert np.isfinite(ms) and ms > 0, fast


# ----------------------------------------------------------------------------------- rendering
RENDER = SceneConfig(num_frames=8, num_queries=64, family="orbit")


@pytest.fixture(scope="module")
def rendered() -> Scene:
    return make_scene(21, RENDER)


@pytest.mark.slow
def test_render_shapes_and_same_tracks_as_fast_path(rendered):
    sc = rendered
    T, H, W = 8, 256, 256
    assert sc.images.shape == (T, H, W, 3) and sc.images.dtype == np.uint8
    assert sc.depth.shape == (T, H, W) and sc.depth.dtype == np.float32
    assert sc.mono_depth.shape == (T, H, W) and sc.mono_depth.dtype == np.float32
    assert np.all(np.isfinite(sc.depth)) and np.all(sc.depth > 0)
    assert np.all(np.isfinite(sc.mono_depth)) and np.all(sc.mono_depth > 0)
    assert sc.images.std() > 20, "textured, not flat"
    fast = make_scene(21, SceneConfig(num_frames=8, num_queries=64, family="orbit", render=False))
    for name in ("query", "query_gt", "support", "support_gt"):
        assert _tracks_equal(getattr(sc, name), getattr(fast, name)), name
    np.testing.assert_array_equal(sc.query_xyz, fast.query_xyz)


def test_visibility_matches_rendered_depth(rendered):
    sc = rendered
    for tr, depth in ((sc.support_gt, sc.support_depth), (sc.query_gt, sc.query_depth)):
        t, m = np.nonzero(tr.alive)
        uv = tr.uv[t, m]
        inside = (uv[:, 0] >= -0.5) & (uv[:, 0] < sc.width - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < sc.height - 0.5)
        t, m, uv = t[inside], m[inside], uv[inside]
        px = np.clip(np.rint(uv).astype(int), 0, [sc.width - 1, sc.height - 1])
        dmap = sc.depth[t, px[:, 1], px[:, 0]]
        d = depth[t, m]
        vis = tr.vis[t, m]
        rel = np.abs(d - dmap) / d
        # pixel rounding moves a few samples across depth edges; the rest agree exactly
        assert np.mean(rel[vis] < 0.01) > 0.93
        if (~vis).sum() > 20:
            assert np.mean(d[~vis] > dmap[~vis] * 1.01) > 0.9, "occluded points lie behind the depth map"


def test_lucas_kanade_tracks_the_texture(rendered):
    import cv2
    sc = rendered
    tr = sc.support_gt
    meds = []
    for t in range(sc.num_frames - 1):
        m = tr.vis[t] & tr.vis[t + 1]
        g0 = cv2.cvtColor(sc.images[t], cv2.COLOR_RGB2GRAY)
        g1 = cv2.cvtColor(sc.images[t + 1], cv2.COLOR_RGB2GRAY)
        p0 = tr.uv[t, m].astype(np.float32).reshape(-1, 1, 2)
        p1, st, _ = cv2.calcOpticalFlowPyrLK(g0, g1, p0, None, winSize=(15, 15), maxLevel=3)
        ok = st[:, 0] == 1
        assert ok.mean() > 0.9
        err = np.linalg.norm(p1[ok, 0] - tr.uv[t + 1, m][ok], axis=1)
        flow = np.linalg.norm(tr.uv[t + 1, m] - tr.uv[t, m], axis=1)
        assert np.median(flow) > 0.3, "the scene moves"
        meds.append(float(np.median(err)))
    print("LK median error per frame pair (px):", np.round(meds, 3))
    assert max(meds) < 1.0


def test_mono_depth_errs_like_a_per_frame_estimator(rendered):
    sc = rendered
    ratio = np.median((sc.mono_depth / sc.depth).reshape(sc.num_frames, -1), axis=1)   # per-frame scale
    rel = np.abs(sc.mono_depth - sc.depth) / sc.depth
    assert np.std(np.log(ratio)) > 0.01, "per-frame scale flicker"
    assert 0.02 < np.median(rel) < 0.6, "wrong, but informative"
    # spatial order is mostly kept
    a, b = sc.depth[0].ravel()[::97], sc.mono_depth[0].ravel()[::97]
    assert np.corrcoef(np.argsort(np.argsort(a)), np.argsort(np.argsort(b)))[0, 1] > 0.8
    exact = make_scene(21, SceneConfig(num_frames=2, num_queries=8, family="orbit", mono_depth_strength=0.0))
    np.testing.assert_array_equal(exact.mono_depth, exact.depth)


def test_render_is_deterministic():
    cfg = SceneConfig(num_frames=2, height=48, width=64, num_queries=16)
    a, b = make_scene(9, cfg), make_scene(9, cfg)
    np.testing.assert_array_equal(a.images, b.images)
    np.testing.assert_array_equal(a.mono_depth, b.mono_depth)
