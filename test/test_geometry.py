"""seurat_ros.model.geometry: the inside-image convention, pinhole (un)projection, the two hole
rules of depth sampling and the framing of tracks. numpy only: importable without torch or ROS."""
import subprocess
import sys

import numpy as np
import pytest

from seurat_ros.model import geometry as G
from seurat_ros.model.scene import Tracks

H, W = 4, 5
K = np.array([[80.0, 0.0, 2.0], [0.0, 90.0, 1.5], [0.0, 0.0, 1.0]])


# ------------------------------------------------------------------------------ inside the image
def test_inside_image_is_the_pixel_area_with_or_without_the_far_edge():
    uv = np.array([[-0.5, -0.5], [W - 0.5, 1.0], [1.0, H - 0.5], [-0.50001, 1.0], [W - 0.49999, 1.0],
                   [1.0, -0.6], [np.nan, 1.0], [1.0, np.inf], [0.0, 0.0], [W - 1.0, H - 1.0]])
    closed = [True, True, True, False, False, False, False, False, True, True]
    half_open = [True, False, False, False, False, False, False, False, True, True]
    assert G.inside_image(uv, H, W).tolist() == closed
    assert G.inside_image(uv, H, W, far_edge=False).tolist() == half_open
    assert G.inside_image(uv.astype(np.float32), H, W).tolist() == closed


def test_inside_image_keeps_leading_dimensions():
    uv = np.zeros((3, 2, 2))
    uv[1, 0] = [W, 0.0]
    got = G.inside_image(uv, H, W)
    assert got.shape == (3, 2) and got.sum() == 5 and not got[1, 0]


# ------------------------------------------------------------------------------ pinhole
def test_unproject_and_project_invert_each_other():
    rng = np.random.default_rng(1)
    xyz = np.stack([rng.uniform(-1, 1, (2, 7)), rng.uniform(-1, 1, (2, 7)), rng.uniform(0.5, 9, (2, 7))], -1)
    uv = G.project_points(xyz, K)
    assert uv.shape == (2, 7, 2)
    np.testing.assert_allclose(G.unproject(uv, xyz[..., 2], K), xyz, atol=1e-12)
    np.testing.assert_allclose(uv[..., 0], K[0, 0] * xyz[..., 0] / xyz[..., 2] + K[0, 2])


def test_unproject_float64_lift_points_float32_and_nan_propagates():
    uv = np.array([[2.0, 1.5], [10.0, 1.5], [3.0, 3.0]], np.float32)
    z = np.array([2.0, 4.0, np.nan])
    xyz = G.unproject(uv, z, K)
    assert xyz.dtype == np.float64
    np.testing.assert_allclose(xyz[:2], [[0.0, 0.0, 2.0], [8.0 / 80.0 * 4.0, 0.0, 4.0]])
    assert np.isnan(xyz[2]).all()
    lifted = G.lift_points(uv, z, K)
    assert lifted.dtype == np.float32
    np.testing.assert_array_equal(lifted, xyz.astype(np.float32))


def test_project_points_at_zero_depth_gives_non_finite_without_warning():
    with np.errstate(all="raise"):
        uv = G.project_points(np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]), K)
    assert not np.isfinite(uv).all(axis=1).any()


# ------------------------------------------------------------------------------ depth sampling
def _ramp() -> np.ndarray:
    return (1.0 + np.arange(W)[None, :] * 0.5 + np.arange(H)[:, None] * 0.25).astype(np.float32)


@pytest.mark.parametrize("holes", ["skip", "strict"])    # "surface": the ramp's steps are other surfaces
def test_both_rules_agree_without_holes_exact_on_a_ramp_clamped_at_borders(holes):
    img = _ramp()
    uv = np.array([[1.25, 2.5], [0.0, 0.0], [W - 1.0, H - 1.0], [-0.5, 1.0], [W - 0.5, H - 0.5],
                   [W - 0.4, 1.0], [1.0, -0.6], [np.nan, 1.0]])
    val, ok = G.sample_depth(img, uv, holes)
    assert val.dtype == np.float64 and ok.tolist() == [True] * 5 + [False] * 3
    np.testing.assert_allclose(val[:5], [1 + 1.25 * 0.5 + 2.5 * 0.25, 1.0, img[-1, -1], img[1, 0], img[-1, -1]])
    assert np.isnan(val[5:]).all()


def test_hole_rules_differ_only_next_to_holes():
    d = np.ones((4, 4), np.float32)
    d[1, 1] = np.nan
    d[1, 2] = 3.0
    # (1.5, 1): neighbours (1,1) hole and (1,2) = 3 weighted 0.5 each, row 2 weighted 0;
    # (1.0, 1): exactly on the hole; (1.25, 1): the hole weighted 0.75; (1.0, 0): the hole is a
    # neighbour with weight 0; (0.5, 0.5): the hole weighted 0.25; (3, 3): no hole near
    uv = np.array([[1.5, 1.0], [1.0, 1.0], [1.25, 1.0], [1.0, 0.0], [0.5, 0.5], [3.0, 3.0]])
    skip, skip_ok = G.sample_depth(d, uv, "skip")
    strict, strict_ok = G.sample_depth(d, uv, "strict")
    assert skip_ok.tolist() == [True, False, True, True, True, True]
    np.testing.assert_allclose(skip[[0, 2, 3, 4, 5]], [3.0, 3.0, 1.0, 1.0, 1.0])   # the others renormalised
    assert strict_ok.tolist() == [False, False, False, False, False, True]   # any of the 4 neighbours a hole
    assert np.isnan(strict[:5]).all() and strict[5] == 1.0
    np.testing.assert_array_equal(np.isnan(strict), ~strict_ok)
    np.testing.assert_array_equal(np.isnan(skip), ~skip_ok)


@pytest.mark.parametrize("hole", [np.nan, np.inf, -np.inf, 0.0, -2.0])
def test_every_non_positive_or_non_finite_pixel_is_a_hole(hole):
    d = np.full((3, 3), 2.0)
    d[1, 1] = hole
    uv = np.array([[1.0, 1.0], [1.5, 1.0], [0.0, 0.0]])
    skip, ok = G.sample_depth(d, uv, "skip")
    assert ok.tolist() == [False, True, True] and skip[1] == 2.0
    strict, ok = G.sample_depth(d, uv, "strict")
    assert ok.tolist() == [False, False, False]              # (0,0) interpolates with (1,1) at weight 0


def test_strict_rule_checks_the_left_neighbour_on_the_last_centre():
    """On u = W-1 the 4 neighbours are columns W-2 and W-1 (W-2 with weight 0)."""
    d = np.ones((2, 3))
    d[:, 1] = np.nan
    uv = np.array([[2.0, 0.0]])
    assert not G.sample_depth(d, uv, "strict")[1][0]
    assert G.sample_depth(d, uv, "skip")[0][0] == 1.0


def test_bilinear_sample_is_the_surface_rule_in_float32():
    rng = np.random.default_rng(3)
    d = rng.uniform(0.5, 4.0, (6, 7))
    d[rng.random(d.shape) < 0.2] = np.nan
    uv = np.stack([rng.uniform(-1, 7, 200), rng.uniform(-1, 6, 200)], -1)
    got = G.bilinear_sample(d, uv)
    assert got.dtype == np.float32
    np.testing.assert_array_equal(got, G.sample_depth(d, uv, "surface")[0].astype(np.float32))
    assert np.isfinite(got).sum() > 50                       # not NaN everywhere


def test_surface_rule_keeps_to_the_nearest_pixels_surface():
    """A far background (a hole: beyond a depth camera's range) next to a near object: a point on
    the background must not take the object's depth (a "flying pixel"), a point on the object
    keeps it, and within one surface the rule is the bilinear value."""
    d = np.full((4, 4), 10.0)
    d[:, 2:] = np.nan                                        # the background: holes
    d[0, 0] = 10.5                                           # one surface: within SURFACE_LOG_STEP
    uv = np.array([[1.6, 1.0],      # on the background, the object 0.6 px left: NaN
                   [1.4, 1.0],      # on the object, a hole weighted 0.4: the object's depth
                   [0.5, 0.0],      # one surface: plain bilinear
                   [2.2, 2.0]])     # every neighbour a hole: NaN
    val, ok = G.sample_depth(d, uv, "surface")
    assert ok.tolist() == [False, True, True, False]
    np.testing.assert_allclose(val[1:3], [10.0, 10.25])
    skip, _ = G.sample_depth(d, uv, "skip")
    assert skip[0] == 10.0 and np.isnan(skip[3])             # "skip" gives the background the object's depth


def test_surface_rule_leaves_out_neighbours_on_another_surface():
    d = np.full((3, 3), 2.0)
    d[:, 2] = 8.0                                            # a step of log 4 = 1.39 > SURFACE_LOG_STEP
    uv = np.array([[1.3, 1.0], [1.7, 1.0], [1.5, 1.0]])
    val, ok = G.sample_depth(d, uv, "surface")
    assert ok.all()
    np.testing.assert_allclose(val[:2], [2.0, 8.0])          # each its nearest pixel's surface, not a mix
    assert val[2] in (2.0, 8.0)                              # a tie: one of the two, never 5
    d[:, 2] = 2.0 * np.exp(0.9 * G.SURFACE_LOG_STEP)         # a gentle slope: one surface
    np.testing.assert_allclose(G.sample_depth(d, uv[:1], "surface")[0], 0.7 * 2.0 + 0.3 * d[0, 2])


def test_single_pixel_maps_and_bad_arguments():
    for holes in G.HOLE_RULES:
        val, ok = G.sample_depth(np.array([[2.5]]), np.array([[0.3, -0.2], [0.6, 0.0]]), holes)
        assert ok.tolist() == [True, False] and val[0] == 2.5
    with pytest.raises(ValueError, match="holes"):
        G.sample_depth(np.ones((2, 2)), np.zeros((1, 2)), "nearest")
    with pytest.raises(ValueError, match="depth"):
        G.sample_depth(np.ones(4), np.zeros((1, 2)))
    with pytest.raises(ValueError, match="uv"):
        G.bilinear_sample(np.ones((2, 2)), np.zeros((1, 3)))


# ------------------------------------------------------------------------------ track framing
def test_frame_tracks_keeps_alive_tracks_inside_the_half_open_area():
    uv = np.array([[[0.0, 0.0], [W - 0.5, 1.0], [np.nan, np.nan], [-0.5, H - 0.51], [2.0, 2.0]]], np.float64)
    tr = Tracks(uv=uv, vis=np.array([[True, True, False, False, True]]),
                alive=np.array([[True, True, False, True, False]]), ids=np.arange(10, 15, dtype=np.uint32))
    ids, fuv, vis = G.frame_tracks(tr, 0, H, W)
    assert ids.tolist() == [10, 13] and vis.tolist() == [True, False]
    assert fuv.dtype == np.float32 and vis.dtype == bool
    np.testing.assert_array_equal(fuv, uv[0, [0, 3]].astype(np.float32))


def test_callers_share_the_geometry_functions():
    from seurat_ros import lk_support, metrics, scene_bag
    from seurat_ros.model import baselines, predict, windows

    assert lk_support.inside_image is G.inside_image
    assert metrics.unproject is G.unproject
    assert scene_bag.frame_tracks is G.frame_tracks and predict.frame_tracks is G.frame_tracks
    assert windows.bilinear_sample is G.bilinear_sample and windows.lift_points is G.lift_points
    assert not hasattr(baselines, "sample_bilinear")


def test_geometry_imports_without_torch_or_ros():
    code = ("import sys; import seurat_ros.model.geometry, seurat_ros.errors, seurat_ros.msg_adapters; "
            "bad = [m for m in ('torch', 'rclpy', 'cv2') if m in sys.modules]; print(bad); sys.exit(bool(bad))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr
