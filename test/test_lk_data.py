"""Training windows with the lifter's own Lucas-Kanade supports (`seurat_ros.model.lk_data`)."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from seurat_ros.model import lk_data as L
from seurat_ros.model.data import DataConfig, WindowStream, make_chain, make_window, reverse_scene, scene_factory

pytestmark = pytest.mark.slow    # renders scenes (a few seconds each)

FRAMES = 12


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    root = tmp_path_factory.mktemp("lk_cache")
    seeds = [5, 6]
    assert L.build_cache(root, seeds, FRAMES, progress=False, workers=2) == 2
    assert L.build_cache(root, seeds, FRAMES, progress=False) == 0   # kept, not rendered again
    return L.LKCache.open(root, FRAMES)


def _scene(cache, seed=5):
    cfg = DataConfig(num_frames=FRAMES)
    from seurat_ros.model.data import scene_config

    return L.lk_scene(cache, seed, scene_factory(cfg), scene_config(cfg))


def test_cache_holds_the_scene_images_and_checks_its_config(cache, tmp_path):
    import cv2

    from seurat_ros.model.synth import make_scene

    assert cache.seeds().tolist() == [5, 6]
    rgb = make_scene(5, dataclasses.replace(L.scene_config(FRAMES), render=True)).images
    np.testing.assert_array_equal(cache.load(5), np.stack([cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) for im in rgb]))
    with pytest.raises(ValueError, match="needs"):
        L.LKCache.open(cache.root, FRAMES + 1)
    with pytest.raises(ValueError, match="needs"):
        L.LKCache.open(cache.root, FRAMES, ("static",))
    with pytest.raises(ValueError, match="not an LK image cache"):
        L.LKCache.open(tmp_path, FRAMES)
    with pytest.raises(ValueError, match="another config"):
        L.build_cache(cache.root, [7], FRAMES + 1, progress=False)


def test_window_supports_are_the_lifters_lk_generation(cache):
    """The supports of window [s, s+W) equal the generation the node's tracker seeds at s when it
    runs over the whole stream (seeding every S frames, all generations tracked together)."""
    from seurat_ros.lk_support import LKSupportTracker

    sc = _scene(cache)
    w, stride, grid, s = 8, 4, 16, 4
    part = L.lk_support_part(sc, s, w, grid)
    trk = LKSupportTracker(grid=grid, window=w, stride=stride)
    g2 = grid * grid
    uv, vis = [], []
    for t in range(s + w):
        f = trk.step(sc.meta["lk_gray"][t])
        if t >= s:
            ids = (f.ids.astype(np.int64) // g2)
            sel = ids == 1                     # generation 1 is the one seeded at frame 4
            uv.append(f.uv[sel])
            vis.append(f.vis[sel])
    np.testing.assert_array_equal(part["s_uv"], np.stack(uv).transpose(1, 0, 2))
    np.testing.assert_array_equal(part["s_vis"], np.stack(vis).T)


def test_window_targets_are_the_true_surface_points(cache):
    from seurat_ros.model.synth import surface_tracks

    sc = _scene(cache)
    w, grid, s = 8, 16, 2
    part = L.lk_support_part(sc, s, w, grid)
    tr = surface_tracks(sc.meta["lk_world"], s, part["s_uv"][:, 0])
    z = tr.xyz[s:s + w, :, 2].T                                               # (M, W)
    m = part["s_mask"]
    assert m[:, 0].mean() > 0.9 and m.mean() > 0.5
    np.testing.assert_allclose(part["s_lr"][m], np.log(z / z[:, :1])[m], atol=1e-5)
    assert np.all(part["s_lr"][~m] == 0)
    # not scored from where the visible LK position left its true point by more than LK_DEVIATION_PX
    dev = np.linalg.norm(part["s_uv"] - part["s_gt_uv"], axis=-1) > L.LK_DEVIATION_PX
    left = np.cumsum(dev & part["s_vis"], axis=1) > 0
    assert not (m & left).any()


def test_make_window_and_chain_take_lk_supports_also_backwards(cache):
    cfg = DataConfig(num_frames=FRAMES, chain=2, stride=4, num_queries=16)
    sc = _scene(cache)
    rng = np.random.default_rng(0)
    win = make_window(sc, 3, cfg, rng, grid=12)
    assert win["s_uv"].shape == (144, 8, 2) and win["q_uv"].shape == (16, 8, 2)
    np.testing.assert_array_equal(win["s_uv"].numpy(), L.lk_support_part(sc, 3, 8, 12)["s_uv"])
    back = reverse_scene(sc)
    ch = make_chain(back, 0, cfg, rng, grid=12)
    assert ch["s_uv"].shape == (2, 144, 8, 2) and np.isfinite(ch["s_lr"].numpy()).all()
    assert ch["s_mask"].numpy()[:, :, 0].mean() > 0.9
    # backwards, window frame 0 is the scene's last frame: the supports are seeded on its image
    part = L.lk_support_part(back, 0, 8, 12)
    np.testing.assert_array_equal(part["s_uv"][:, 0], L.lk_window_tracks(sc.meta["lk_gray"][::-1][:8], 12)[0][0])


def test_stream_draws_lk_scenes_at_the_configured_share(cache):
    cfg = DataConfig(num_frames=FRAMES, num_queries=8, grid=8, pool=2, refresh=1, lk_cache=str(cache.root), p_lk=1.0)
    stream = WindowStream(cfg, np.array([5, 6]), scene_factory(cfg), rng_seed=3)
    it = iter(stream)
    for _ in range(3):
        win = next(it)
        assert win["s_uv"].shape == (64, 8, 2)
    with pytest.raises(ValueError, match="not an LK image cache"):
        WindowStream(DataConfig(num_frames=FRAMES, p_lk=0.5, lk_cache="/nonexistent"), np.array([5]),
                     scene_factory(cfg))


def test_train_cli_needs_both_lk_options(tmp_path, capsys):
    from seurat_ros.cli import main

    assert main(["train", "--out", str(tmp_path / "r"), "--lk-fraction", "0.5", "--steps", "1"]) == 1
    assert "--lk-cache" in capsys.readouterr().err
    assert main(["train", "--out", str(tmp_path / "r"), "--lk-cache", str(tmp_path), "--lk-fraction", "0.5",
                 "--steps", "1", "--frames", str(FRAMES)]) == 1
    assert "not an LK image cache" in capsys.readouterr().err


def test_a_run_trains_on_lk_windows_and_its_card_says_so(cache, tmp_path):
    from seurat_ros.cli import main

    run = tmp_path / "run"
    assert main(["train", "--out", str(run), "--config", "tiny", "--steps", "2", "--frames", str(FRAMES),
                 "--queries", "16", "--lk-cache", str(cache.root), "--lk-fraction", "1.0", "--val-every", "0",
                 "--threads", "1", "--no-progress"]) == 0
    assert main(["train", "--out", str(run), "--export", str(tmp_path / "w"), "--export-which", "last.pt"]) == 0
    card = (tmp_path / "w" / "MODEL_CARD.md").read_text()
    assert "for 100 % of the scenes, instead, the lifter's own Lucas-Kanade grid" in card
