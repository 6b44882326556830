"""The varied synthetic world (families, bodies, street, image shapes, frame rates, tracker-noise
family) and the chained-window training data (drift control): what the model learns from."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from seurat_ros.model import synth_bodies as bodies
from seurat_ros.model.data import DataConfig, make_chain, make_window, reverse_scene, tracked_own
from seurat_ros.model.synth import (CAMERA_FAMILIES, FAMILY_GROUPS, FAMILY_WEIGHTS, IMAGE_SIZES, SceneConfig, TrackerNoise,
                         draw_family, make_scene)
from seurat_ros.model.synth_noise import apply_tracker_noise, stick_to_neighbours
from seurat_ros.model.losses import chain_log_ratios
from seurat_ros.model.lifting.chaining import chain_windows

FRAMES = 24


def _scene(seed: int, family: str, **kw):
    return make_scene(seed, SceneConfig.varied(render=False, num_frames=FRAMES, num_queries=96, family=family, **kw))


def _log_ratio(sc) -> np.ndarray:
    d = np.where(sc.query_gt.alive, sc.query_depth, np.nan)
    return np.log(d / d[sc.query_first, np.arange(d.shape[1])][None])


def test_families_groups_and_weights_agree():
    assert sorted(f for g in FAMILY_GROUPS.values() for f in g) == sorted(CAMERA_FAMILIES)
    assert set(FAMILY_WEIGHTS) == set(CAMERA_FAMILIES)
    static = sum(FAMILY_WEIGHTS[f] for f in FAMILY_GROUPS["static camera"]) / sum(FAMILY_WEIGHTS.values())
    assert static >= 0.25, "static cameras watching moving things in at least a quarter of the scenes"
    rng = np.random.default_rng(0)
    drawn = [draw_family(rng, ("studio", "driving")) for _ in range(50)]
    assert set(drawn) == {"studio", "driving"}


def test_studio_is_a_static_camera_watching_articulated_people():
    sc = _scene(3, "studio")
    Twc = sc.meta["T_world_cam"]
    assert np.all(Twc == Twc[:1]), "the studio camera does not move"
    kinds = [o["kind"] for o in sc.meta["objects"]]
    assert "person" in kinds
    on_people = np.isin(sc.meta["query_obj"], [i for i, k in enumerate(kinds) if k in ("person", "animal")])
    assert on_people.sum() > 5
    lr = _log_ratio(sc)
    background = sc.meta["query_obj"] == -1
    assert np.nanmax(np.abs(lr[:, background])) < 1e-6, "static points keep their depth"
    assert np.nanmax(np.abs(lr[:, on_people])) > 0.01, "the people move"


def test_humanoid_limbs_move_relative_to_the_torso():
    tt = np.arange(30, dtype=float)
    parts, info = bodies.humanoid(np.random.default_rng(1), np.array([0.0, 1.5, 5.0]), tt, 1.8, "walk", 0.0)
    assert info["kind"] == "person" and len(parts) == 10          # torso, head, 2 x (arm, forearm, thigh, shin)
    torso, thigh = parts[0], parts[2]
    rel = np.einsum("tji,tj->ti", torso[1], thigh[2] - torso[2])   # thigh centre in the torso frame
    assert np.ptp(rel[:, 2]) > 0.05, "the leg swings forward and back"
    floor_gap = 1.5 - max(p[2][:, 1].max() for p in parts)
    assert -0.05 < floor_gap < 0.3, "standing on the floor"


def test_driving_street_is_large_scale_with_forward_ego_motion():
    depths, travel = [], []
    for seed in range(3):
        sc = _scene(10 + seed, "driving")
        c = sc.meta["T_world_cam"][:, :3, 3]
        fwd = sc.meta["T_world_cam"][0, :3, 2]
        travel.append(float((c[-1] - c[0]) @ fwd))
        depths.append(np.nanmax(np.where(sc.support_gt.alive, sc.support_depth, np.nan)))
        assert {"pole", "building"} & {o["kind"] for o in sc.meta["objects"]}
    assert max(depths) > 80.0, depths
    assert max(travel) > 3.0, travel


def test_varied_world_draws_shapes_frame_rates_and_tracker_noise():
    shapes, rates, jitters = set(), set(), set()
    for seed in range(12):
        sc = make_scene(seed, SceneConfig.varied(render=False, num_frames=8, num_queries=32, family="shake"))
        shapes.add((sc.height, sc.width))
        rates.add(sc.meta["fps"])
        jitters.add(round(sc.meta["tracker_noise"]["jitter_px"], 6))
        assert sc.K[0, 2] == pytest.approx((sc.width - 1) / 2) and sc.K[1, 2] == pytest.approx((sc.height - 1) / 2)
        dt = np.diff(sc.frame_stamps())
        assert np.allclose(dt, 1e9 / sc.meta["fps"], atol=1)
    assert len(shapes) >= 4 and shapes <= set(IMAGE_SIZES)
    assert any(w > h for h, w in shapes) and any(h > w for h, w in shapes)
    assert len(rates) >= 3 and len(jitters) == 12


def test_tracker_noise_family_effects():
    rng = np.random.default_rng(0)
    T, M = 20, 400
    uv = np.tile(rng.uniform(0, 200, size=(1, M, 2)), (T, 1, 1)).astype(np.float32)
    vis = np.ones((T, M), bool)
    vis[5:9, :200] = False                                              # occluded, then back
    alive = np.ones((T, M), bool)
    first = np.zeros(M, np.int64)
    base = TrackerNoise(jitter_px=0, drift_px_per_frame=0, vis_flip_prob=0, lost_prob_per_frame=0)
    jump = TrackerNoise(**{**base.strengths(), "occlusion_jump_px": 3.0})
    out, _, _ = apply_tracker_noise(uv, vis, alive, first, jump, np.random.default_rng(1), (200, 200))
    moved = np.linalg.norm(out[-1] - uv[-1], axis=-1)
    assert np.all(moved[200:] == 0) and np.median(moved[:200]) > 1.0, "jumps only after an occlusion"
    region = TrackerNoise(**{**base.strengths(), "region_drift_px_per_frame": 0.5})
    out, _, _ = apply_tracker_noise(uv, vis, alive, first, region, np.random.default_rng(2), (200, 200))
    err = out[-1] - uv[-1]
    cell = (np.floor((uv[0, :, 0] + 0.5) * 3 / 200) + 3 * np.floor((uv[0, :, 1] + 0.5) * 3 / 200)).astype(int)
    same = [err[cell == c] for c in np.unique(cell)]
    assert all(np.allclose(e, e[0], atol=1e-4) for e in same), "drift shared by a region"
    assert np.std([e[0, 0] for e in same]) > 0.1, "regions drift apart"


def test_stick_to_neighbours_follows_the_occluder_and_is_not_scored():
    T = 10
    uv = np.zeros((T, 1, 2), np.float32) + 50
    vis = np.ones((T, 1), bool)
    vis[4:] = False                                                     # occluded from frame 4
    other = np.stack([50 + np.arange(T, dtype=np.float32) * 2, np.full(T, 51.0, np.float32)], -1)[:, None]
    o_vis = np.ones((T, 1), bool)
    rep, rvis, swap = stick_to_neighbours(uv, vis, np.ones((T, 1), bool), np.zeros(1, np.int64), other, o_vis,
                                          1.0, np.random.default_rng(0))
    assert swap[0] == 4 and rvis[4:, 0].all()
    np.testing.assert_allclose(rep[4:, 0, 0], 50 + 2 * np.arange(T - 4))
    sc = _scene(5, "static")
    own = tracked_own(sc)
    swapped = sc.meta["query_swap_frame"] >= 0
    assert swapped.any() and not own[-1, swapped].any() and own[:, ~swapped].all()
    np.testing.assert_array_equal(tracked_own(reverse_scene(sc)), own[::-1])


@pytest.mark.parametrize("anchor", [0, 1, 2, 3])
def test_chained_training_ratio_equals_the_inference_chain(anchor):
    """Train / inference parity of Eq. 9: the torch chain of the loss is `chain_windows`, for
    every window frame the chain can pass through."""
    rng = np.random.default_rng(0)
    K, S, W, N = 3, 4, 8, 6
    lr = rng.normal(size=(K, N, W)).astype(np.float32)
    lr[..., 0] = 0
    span = W + (K - 1) * S
    first = np.array([0, 0, 3, 4, 9, 15])
    ref = chain_windows([lr[k] for k in range(K)], first, np.ones((span, N), bool), W, S, anchor=anchor)
    got = chain_log_ratios(torch.from_numpy(lr)[None], torch.from_numpy(first)[None], S, anchor)[0].numpy()
    known = np.isfinite(ref.T)
    np.testing.assert_allclose(got[known], np.log(ref.T[known]), atol=1e-5)
    if anchor:   # a different link frame gives a different chain (the test can fail)
        other = chain_windows([lr[k] for k in range(K)], first, np.ones((span, N), bool), W, S, anchor=0)
        assert not np.allclose(other[known.T], ref[known.T], atol=1e-3)
    with pytest.raises(ValueError, match="anchor"):
        chain_log_ratios(torch.from_numpy(lr)[None], torch.from_numpy(first)[None], S, W - S)


def test_make_chain_windows_share_queries_and_targets_chain():
    cfg = DataConfig(num_frames=FRAMES, num_queries=32, grid=8, chain=3, stride=4, p_tracker=0.0)
    sc = _scene(2, "dolly")
    s = 4
    b = make_chain(sc, s, cfg, np.random.default_rng(0))
    assert b["q_uv"].shape == (3, 32, 8, 2) and b["s_uv"].shape == (3, 64, 8, 2)
    assert b["c_lr"].shape == (32, 16) and b["c_mask"].dtype == torch.bool
    # window 0's targets and the chained targets agree on its frames (same reference)
    w0 = make_window(sc, s, cfg, np.random.default_rng(0), use_tracker=False, grid=8)
    assert w0["q_lr"].shape == (32, 8)
    m = b["c_mask"][:, :8] & b["q_mask"][0]
    ref0 = b["q_ref"][0]
    q0 = b["q_lr"][0] - torch.gather(b["q_lr"][0], 1, ref0[:, None])
    np.testing.assert_allclose(b["c_lr"][:, :8][m].numpy(), q0[m].numpy(), atol=1e-5)
    # the true chained targets are what chaining the true window targets gives
    true = b["q_lr"].unsqueeze(0)                                       # (1, K, N, W)
    chained = chain_log_ratios(true, b["c_ref"][None], 4)[0]
    full = b["q_mask"].all(-1).all(0) & b["c_mask"].all(-1) & (b["c_ref"] == 0)   # scored everywhere
    assert full.sum() > 3
    np.testing.assert_allclose(chained[full].numpy(), b["c_lr"][full].numpy(), atol=1e-4)


def test_stream_draws_one_grid_per_batch_so_batches_stack():
    from seurat_ros.model.data import WindowStream, collate, scene_factory, split_seeds

    cfg = DataConfig(num_frames=16, num_queries=16, grid=4, grid_max=8, chain=2, stride=4, pool=2, scene_queries=48)
    make = scene_factory(cfg)
    it = iter(WindowStream(cfg, split_seeds("train", 8), make, rng_seed=3, batch=2))
    sides = []
    for _ in range(4):
        pair = [next(it), next(it)]
        b = collate(pair)                                              # same M within a batch
        assert b["s_uv"].shape[:3] == (2, 2, pair[0]["s_uv"].shape[1]) and b["c_lr"].shape == (2, 16, 12)
        sides.append(int(round(pair[0]["s_uv"].shape[1] ** 0.5)))
    assert all(4 <= g <= 8 for g in sides)
