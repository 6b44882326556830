"""model/windows.py: support grid, window preparation, Eq. 9 chaining, Eqs. 10-11 scaling, streaming."""
from __future__ import annotations

import numpy as np
import pytest

from seurat_ros.model.lifting.support import select_support_grid


# ----------------------------------------------------------------------------------------
# select_support_grid
# ----------------------------------------------------------------------------------------
def _brute_force_grid(uv, vis, alive, height, width, grid):
    out = np.full(grid * grid, -1, dtype=np.int64)
    best = np.full(grid * grid, np.inf)
    cw, ch = width / grid, height / grid
    for i in range(uv.shape[0]):
        x, y = uv[i, 0] + 0.5, uv[i, 1] + 0.5
        if not (vis[i] and alive[i] and np.isfinite(x) and np.isfinite(y)):
            continue
        if not (0 <= x <= width and 0 <= y <= height):
            continue
        c = min(int(x / cw), grid - 1)
        r = min(int(y / ch), grid - 1)
        d = (x - (c + 0.5) * cw) ** 2 + (y - (r + 0.5) * ch) ** 2
        k = r * grid + c
        if d < best[k]:
            best[k], out[k] = d, i
    return out


def test_grid_picks_nearest_visible_track_per_cell():
    # 2x2 grid over a 100x100 image: cell centres at (24.5, 24.5), (74.5, 24.5), ...
    uv = np.array(
        [
            [10.0, 10.0],  # cell 0, far from centre
            [24.0, 25.0],  # cell 0, nearest -> chosen
            [24.5, 24.5],  # cell 0, exactly at centre but NOT visible
            [70.0, 20.0],  # cell 1, alone but not alive
            [80.0, 80.0],  # cell 3
            [74.0, 74.0],  # cell 3, nearest
            [np.nan, 5.0],  # invalid
            [150.0, 10.0],  # outside the image
        ],
        dtype=np.float32,
    )
    vis = np.array([1, 1, 0, 1, 1, 1, 1, 1], bool)
    alive = np.array([1, 1, 1, 0, 1, 1, 1, 1], bool)
    sel = select_support_grid(uv, vis, alive, 100, 100, grid=2)
    assert sel.dtype == np.int64 and sel.shape == (4,)
    assert sel.tolist() == [1, -1, -1, 5]


def test_grid_matches_brute_force_random():
    rng = np.random.default_rng(0)
    for trial in range(5):
        m = int(rng.integers(0, 3000))
        h, w = int(rng.integers(20, 500)), int(rng.integers(20, 700))
        uv = np.stack([rng.uniform(-20, w + 20, m), rng.uniform(-20, h + 20, m)], -1).astype(np.float32)
        vis = rng.random(m) < 0.8
        alive = rng.random(m) < 0.9
        grid = int(rng.integers(1, 30))
        got = select_support_grid(uv, vis, alive, h, w, grid=grid)
        want = _brute_force_grid(uv.astype(np.float64), vis, alive, h, w, grid)
        np.testing.assert_array_equal(got, want)


def test_grid_empty_and_bad_shapes():
    sel = select_support_grid(np.zeros((0, 2)), np.zeros(0, bool), np.zeros(0, bool), 10, 10, grid=3)
    assert sel.tolist() == [-1] * 9
    with pytest.raises(ValueError):
        select_support_grid(np.zeros((5, 3)), np.zeros(5, bool), np.zeros(5, bool), 10, 10)
    with pytest.raises(ValueError):
        select_support_grid(np.zeros((5, 2)), np.zeros(4, bool), np.zeros(5, bool), 10, 10)
    with pytest.raises(ValueError):
        select_support_grid(np.zeros((5, 2)), np.zeros(5, bool), np.zeros(5, bool), 0, 10)


# ----------------------------------------------------------------------------------------
# helpers: a synthetic track set and an oracle predictor
# ----------------------------------------------------------------------------------------
from seurat_ros.model.lifting.fusion import fuse_tracks  # noqa: E402
from seurat_ros.model.geometry import bilinear_sample  # noqa: E402
from seurat_ros.model.lifting.chaining import chain_windows, num_windows  # noqa: E402
from seurat_ros.model.lifting.offline import known_mask, window_log_ratios  # noqa: E402
from seurat_ros.model.lifting.scale import CausalScaler, scale_causal, scale_offline  # noqa: E402
from seurat_ros.model.lifting.streaming import FrameInput, StreamingLifter  # noqa: E402
from seurat_ros.model.lifting.support import prepare_support, prepare_window  # noqa: E402

H, W_IMG = 160, 200
K_CAM = np.array([[150.0, 0, 99.5], [0, 150.0, 79.5], [0, 0, 1]])


def true_depth(uv: np.ndarray) -> np.ndarray:
    """Depth as a known (affine, so bilinear sampling is exact) function of image position."""
    uv = np.asarray(uv, dtype=np.float64)
    return 2.0 + 0.02 * uv[..., 0] + 0.01 * uv[..., 1]


class OraclePredictor:
    """The true window log ratios (depth is a known function of position)."""

    def __init__(self):
        self.calls = []

    def predict(self, q_uv, q_vis, s_uv, s_vis, height, width, K=None):
        assert q_uv.dtype == np.float32 and np.isfinite(q_uv).all() and np.isfinite(s_uv).all()
        assert s_uv.shape[0] > 0 and s_uv.shape[1] == q_uv.shape[1]
        self.calls.append((q_uv.copy(), q_vis.copy(), s_uv.copy(), s_vis.copy()))
        g = np.log(true_depth(q_uv))
        return (g - g[:, :1]).astype(np.float32)


def make_tracks(seed: int, t: int, n: int, occlude: float = 0.0, gaps: float = 0.0):
    """Random-walk tracks that start and end at any frame. Returns ids, uv (T,N,2) float32,
    vis (T,N), present (T,N), first (N,)."""
    rng = np.random.default_rng(seed)
    start = rng.integers(0, t, n)
    start[: max(1, n // 4)] = 0
    end = np.where(rng.random(n) < 0.3, rng.integers(0, t, n) + 1, t)
    end = np.maximum(end, start + 1)
    uv0 = np.stack([rng.uniform(20, W_IMG - 20, n), rng.uniform(20, H - 20, n)], -1)
    steps = rng.normal(0, 1.5, (t, n, 2))
    uv = np.clip(uv0[None] + np.cumsum(steps, 0), 2, [W_IMG - 3, H - 3]).astype(np.float32)
    ar = np.arange(t)[:, None]
    present = (ar >= start[None]) & (ar < end[None])
    if gaps:
        hole = rng.random((t, n)) < gaps
        hole[start, np.arange(n)] = False
        present &= ~hole
    vis = present & (rng.random((t, n)) >= occlude)
    ids = (np.arange(n) * 7 + 3).astype(np.uint32)
    return ids, uv, vis, present, start


def feed(lifter, ids, uv, vis, present, depth_maps=None, support=None):
    """Push every frame; returns outputs and, per output, the index of the push that emitted it."""
    outs, when = [], []
    t_all = uv.shape[0]
    for t in range(t_all):
        p = present[t]
        kw = {}
        if support is not None:
            s_ids, s_uv, s_vis, s_present = support
            kw = dict(support_ids=s_ids[s_present[t]], support_uv=s_uv[t, s_present[t]], support_vis=s_vis[t, s_present[t]])
        fi = FrameInput(stamp_ns=1000 + 10 * t, K=K_CAM, height=H, width=W_IMG, ids=ids[p], uv=uv[t, p],
                        vis=vis[t, p], depth=None if depth_maps is None else depth_maps[t], **kw)
        got = lifter.push(fi)
        outs += got
        when += [t] * len(got)
    got = lifter.flush()
    outs += got
    when += [t_all] * len(got)
    return outs, when


def to_dense(outs, ids, t_all, field="ratio"):
    col = {int(i): j for j, i in enumerate(ids)}
    n = ids.size
    res = np.full((t_all, n), np.nan)
    for o in outs:
        t = (o.stamp_ns - 1000) // 10
        c = [col[int(i)] for i in o.ids]
        val = getattr(o, field)
        if field == "xyz":
            val = val[:, 2]
        res[t, c] = val
    return res


CONFIGS = [(8, 4), (8, 2), (6, 3), (8, 7), (5, 1)]


# ----------------------------------------------------------------------------------------
# Eq. 9 chaining
# ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("window,stride", CONFIGS)
@pytest.mark.parametrize("t_all", [5, 23, 40])
def test_chain_with_oracle_reproduces_true_ratio(window, stride, t_all):
    ids, uv, vis, present, first = make_tracks(1, t_all, 30)
    pred = OraclePredictor()
    lrs = window_log_ratios(pred, uv, vis, present, H, W_IMG, window, stride)
    assert len(lrs) == num_windows(t_all, window, stride)
    known = known_mask(present, max_missing=1000)
    ratio = chain_windows(lrs, first, known, window, stride)
    d = true_depth(uv)
    truth = d / d[first, np.arange(first.size)][None]
    # where the tracker reports the track (after its end it is occluded at its last position)
    np.testing.assert_allclose(ratio[present], truth[present], rtol=1e-5)
    assert np.isnan(ratio[~known]).all()
    assert np.allclose(ratio[first, np.arange(first.size)], 1.0)
    # the streaming lifter gives the same, bit for bit
    lifter = StreamingLifter(OraclePredictor(), window, stride, grid=4, metric="none", max_missing=1000)
    outs, _ = feed(lifter, ids, uv, vis, present)
    np.testing.assert_array_equal(to_dense(outs, ids, t_all), np.where(known, ratio, np.nan))


class FirstFrameBiased(OraclePredictor):
    """The oracle, except that every frame after a window's first is off by `bias` in log ratio:
    a bias of the window's first frame, the kind the model's answers carry."""

    def __init__(self, bias: float):
        super().__init__()
        self.bias = bias

    def predict(self, *args, **kw):
        lr = super().predict(*args).copy()
        lr[:, 1:] += self.bias
        return lr


@pytest.mark.parametrize("anchor", [0, 1, 2, 3])
def test_chain_anchor_cancels_a_first_frame_bias(anchor):
    """Chained through frame 0 of each window (Eq. 9), a bias of the window's first frame adds up
    window after window; through frames a and S + a it cancels: the error stays within one bias."""
    window, stride, t_all, bias = 8, 4, 41, 0.01
    ids, uv, vis, present, first = make_tracks(4, t_all, 20)
    lrs = window_log_ratios(FirstFrameBiased(bias), uv, vis, present, H, W_IMG, window, stride)
    known = known_mask(present, max_missing=1000)
    ratio = chain_windows(lrs, first, known, window, stride, anchor=anchor)
    d = true_depth(uv)
    err = np.abs(np.log(ratio) - np.log(d / d[first, np.arange(first.size)][None]))[present]
    if anchor == 0:
        assert err.max() > 5 * bias          # about one bias per window passed
    else:
        assert err.max() <= bias + 1e-5
    lifter = StreamingLifter(FirstFrameBiased(bias), window, stride, grid=4, metric="none", max_missing=1000,
                             anchor=anchor)
    outs, _ = feed(lifter, ids, uv, vis, present)
    np.testing.assert_array_equal(to_dense(outs, ids, t_all), np.where(known, ratio, np.nan))


def test_chain_anchor_range():
    from seurat_ros.model.lifting.chaining import check_anchor, link_index

    assert [check_anchor(8, 4, a) for a in range(6)] == [0, 1, 2, 3, 3, 3]   # within the shared frames
    assert check_anchor(8, 7, 2) == 0 and check_anchor(8, 8, 2) == 0
    assert link_index(8, 4, 2) == 6 and link_index(8, 4, 9) == 7 and link_index(8, 8, 2) == 7
    with pytest.raises(ValueError, match="anchor"):
        check_anchor(8, 4, -1)
    with pytest.raises(ValueError, match="anchor"):
        StreamingLifter(OraclePredictor(), 8, 4, anchor=-1)


def test_chain_stride_equal_window_documented_approximation():
    window = stride = 8
    t_all = 30
    ids, uv, vis, present, first = make_tracks(2, t_all, 20)
    lrs = window_log_ratios(OraclePredictor(), uv, vis, present, H, W_IMG, window, stride)
    known = known_mask(present, 1000)
    ratio = chain_windows(lrs, first, known, window, stride)
    g = np.log(true_depth(uv))  # (T, N)
    expect = np.full_like(g, np.nan)
    for n in range(first.size):
        for t in range(first[n], t_all):
            # the one-frame step across each window boundary b (first < b <= t) is taken as 1
            steps = sum(g[b, n] - g[b - 1, n] for b in range(window, t + 1, window) if b > first[n])
            expect[t, n] = np.exp(g[t, n] - g[first[n], n] - steps)
    np.testing.assert_allclose(ratio[present], expect[present], rtol=1e-5)
    lifter = StreamingLifter(OraclePredictor(), window, stride, grid=4, metric="none", max_missing=1000)
    outs, _ = feed(lifter, ids, uv, vis, present)
    np.testing.assert_array_equal(to_dense(outs, ids, t_all), np.where(known, ratio, np.nan))


@pytest.mark.parametrize("window,stride", [(8, 4), (6, 3), (8, 8)])
def test_streaming_equals_offline_with_occlusions_gaps_and_endings(window, stride):
    t_all = 45
    ids, uv, vis, present, first = make_tracks(3, t_all, 40, occlude=0.25, gaps=0.1)
    for max_missing in (window, 1000):
        known = known_mask(present, max_missing)
        lrs = window_log_ratios(OraclePredictor(), uv, vis, present, H, W_IMG, window, stride)
        ratio = chain_windows(lrs, first, known, window, stride)
        lifter = StreamingLifter(OraclePredictor(), window, stride, grid=4, metric="none", max_missing=max_missing)
        outs, _ = feed(lifter, ids, uv, vis, present)
        got = to_dense(outs, ids, t_all)
        np.testing.assert_array_equal(np.isfinite(got), known)
        np.testing.assert_array_equal(got, np.where(known, ratio, np.nan))
        # outputs: positions are the tracker's (last known when missing), visibility as given
        col = {int(i): j for j, i in enumerate(ids)}
        for o in outs:
            t = (o.stamp_ns - 1000) // 10
            c = np.array([col[int(i)] for i in o.ids])
            assert np.all(np.diff(o.ids.astype(np.int64)) > 0)
            np.testing.assert_array_equal(o.visible, vis[t, c])
            np.testing.assert_array_equal(o.uv[present[t, c]], uv[t, c[present[t, c]]])


@pytest.mark.parametrize("window,stride", [(8, 4), (8, 2), (8, 8), (6, 3)])
@pytest.mark.parametrize("t_all", [1, 7, 8, 9, 12, 13, 31])
def test_streaming_emits_each_frame_once_in_order_with_bounded_latency(window, stride, t_all):
    ids, uv, vis, present, _ = make_tracks(4, t_all, 10)
    lifter = StreamingLifter(OraclePredictor(), window, stride, grid=4, metric="none")
    outs, when = feed(lifter, ids, uv, vis, present)
    frames = [(o.stamp_ns - 1000) // 10 for o in outs]
    assert frames == list(range(t_all))
    for t, w in zip(frames, when):
        k = t // stride
        if k * stride + window - 1 <= t_all - 1:  # a full window decides it: emitted by that push
            assert w == k * stride + window - 1
            assert w - t <= window - 1
        else:
            assert w == t_all  # the rest comes with flush()
    assert lifter.flush() == []


def test_prepare_window_fill_rules():
    # one track: hidden, visible at 1, occluded at 2-3, missing at 4, visible at 5
    w = 6
    uv = np.array([[[9, 9]], [[1, 1]], [[2, 2]], [[3, 3]], [[np.nan, np.nan]], [[5, 5]]], np.float32)
    known = np.array([[1], [1], [1], [1], [0], [1]], bool)
    vis = np.array([[0], [1], [0], [0], [0], [1]], bool)
    q_uv, q_vis = prepare_window(uv, vis, known)
    assert q_uv.shape == (1, w, 2) and q_vis.shape == (1, w)
    np.testing.assert_array_equal(q_uv[0, :, 0], [1, 1, 1, 1, 1, 5])  # first visible before it
    np.testing.assert_array_equal(q_vis[0], [0, 1, 0, 0, 0, 1])
    # with a last visible position before the window, that is used before the first visible
    q_uv, _ = prepare_window(uv, vis, known, prev_vis_uv=np.array([[7, 7]], np.float32))
    np.testing.assert_array_equal(q_uv[0, :, 0], [7, 1, 1, 1, 1, 5])
    # never visible: tracker positions held; before the first appearance the first known one
    known2 = np.array([[0], [0], [1], [1], [0], [1]], bool)
    q_uv, q_vis = prepare_window(uv, np.zeros((w, 1), bool), known2)
    np.testing.assert_array_equal(q_uv[0, :, 0], [2, 2, 2, 3, 3, 5])
    assert not q_vis.any()


def test_support_followed_by_id_through_the_window():
    t_all, window, stride = 12, 6, 3
    rng = np.random.default_rng(5)
    m = 50
    s_ids = rng.permutation(10_000)[:m].astype(np.uint32)
    s_uv = np.stack([rng.uniform(0, W_IMG - 1, (t_all, m)), rng.uniform(0, H - 1, (t_all, m))], -1).astype(np.float32)
    s_present = rng.random((t_all, m)) > 0.2
    s_vis = s_present & (rng.random((t_all, m)) > 0.2)
    ids, uv, vis, present, _ = make_tracks(5, t_all, 5)
    pred = OraclePredictor()
    lifter = StreamingLifter(pred, window, stride, grid=3, metric="none")
    # shuffle the order of the support arrays per frame: following must be by id
    feed(lifter, ids, uv, vis, present, support=(s_ids, s_uv, s_vis, s_present))
    assert len(pred.calls) == num_windows(t_all, window, stride)
    for k, (_, _, got_uv, got_vis) in enumerate(pred.calls):
        lo = k * stride
        idx = np.minimum(np.arange(lo, lo + window), t_all - 1)
        _, want_uv, want_vis = prepare_support(s_uv[idx], s_vis[idx], s_present[idx], H, W_IMG, grid=3)
        np.testing.assert_array_equal(got_uv, want_uv)
        np.testing.assert_array_equal(got_vis, want_vis)
        assert got_uv.shape[0] == 9


def test_query_tracks_serve_as_support_when_absent():
    ids, uv, vis, present, _ = make_tracks(6, 10, 12)
    pred = OraclePredictor()
    lifter = StreamingLifter(pred, 8, 4, grid=2, metric="none")
    feed(lifter, ids, uv, vis, present)
    q_uv, _, s_uv, _ = pred.calls[0]
    assert s_uv.shape[0] == 4
    # each support row is one of the query rows
    for row in s_uv:
        assert any(np.array_equal(row, q) for q in q_uv)


# ----------------------------------------------------------------------------------------
# Eqs. 10-11
# ----------------------------------------------------------------------------------------
def test_bilinear_sample_exact_on_affine_and_nan_aware():
    yy, xx = np.mgrid[0:H, 0:W_IMG].astype(np.float64)
    depth = true_depth(np.stack([xx, yy], -1)).astype(np.float32)
    rng = np.random.default_rng(0)
    uv = np.stack([rng.uniform(0, W_IMG - 1, 500), rng.uniform(0, H - 1, 500)], -1)
    np.testing.assert_allclose(bilinear_sample(depth, uv), true_depth(uv), rtol=1e-5)
    # outside / non-finite -> NaN; the half-pixel border clamps
    out = bilinear_sample(depth, np.array([[-0.7, 5], [W_IMG - 0.4, 5], [np.nan, 1], [-0.5, 0]]))
    assert np.isnan(out[:3]).all() and np.isclose(out[3], depth[0, 0])
    # a NaN neighbour is left out, weights renormalised; NaN when it is the nearest pixel
    d = np.ones((4, 4), np.float32)
    d[1, 1] = np.nan
    d[1, 2] = 1.1
    val = bilinear_sample(d, np.array([[1.75, 1.0], [1.0, 1.0], [1.25, 1.0]]))
    assert np.isclose(val[0], 1.1)          # only (1,2) is valid among the weighted ones
    assert np.isnan(val[1])                 # exactly on the invalid pixel
    assert np.isnan(val[2])                 # the invalid pixel is the nearest
    assert np.isnan(bilinear_sample(np.full((3, 3), np.nan, np.float32), np.array([[1.0, 1.0]]))).all()
    with pytest.raises(ValueError):
        bilinear_sample(np.zeros(5), np.zeros((1, 2)))


def _runs_problem(seed=0, t=60, n=25, nan_frac=0.3):
    rng = np.random.default_rng(seed)
    depth = rng.uniform(1, 10, (t, n)) * np.exp(np.cumsum(rng.normal(0, 0.05, (t, n)), 0))
    vis = rng.random((t, n)) > 0.3
    ratio = depth / depth[0]
    # a constant per visible run of each track times the true depth
    from seurat_ros.model.lifting.scale import visible_runs

    runs = visible_runs(vis)
    c_of_run = rng.uniform(0.5, 2.0, runs.max() + 1)
    c = np.where(runs >= 0, c_of_run[np.maximum(runs, 0)], np.nan)
    samples = c * depth
    samples[rng.random((t, n)) < nan_frac] = np.nan
    return depth, ratio, vis, samples, c


def test_scale_offline_recovers_metric_depth_per_run_despite_nans():
    depth, ratio, vis, samples, c = _runs_problem()
    scale = scale_offline(ratio, vis, samples)
    est = scale * ratio
    # every visible frame of a run that has at least one valid sample is exact
    from seurat_ros.model.lifting.scale import visible_runs

    runs = visible_runs(vis)
    has_valid = np.zeros(runs.max() + 1, bool)
    has_valid[runs[np.isfinite(samples) & (runs >= 0)]] = True
    ok = (runs >= 0) & has_valid[np.maximum(runs, 0)]
    np.testing.assert_allclose(est[ok], (c * depth)[ok], rtol=1e-9)
    assert np.isfinite(scale).all()  # occluded frames / empty runs take the nearest run's scale


def test_scale_offline_occluded_frames_take_nearest_run():
    ratio = np.ones((9, 1))
    vis = np.array([0, 1, 1, 0, 0, 0, 0, 1, 0], bool)[:, None]
    samples = np.array([np.nan, 2, 2, 9, 9, 9, 9, 5, np.nan])[:, None]
    s = scale_offline(ratio, vis, samples)[:, 0]
    # frame 0 -> next run (2); 3,4 -> earlier run (2); 5 tie -> earlier (2)?  5 is 3 from run 1 and 2 from run 2
    np.testing.assert_allclose(s, [2, 2, 2, 2, 2, 5, 5, 5, 5])
    c = scale_causal(ratio, vis, samples)[:, 0]
    np.testing.assert_allclose(c, [np.nan, 2, 2, 2, 2, 2, 2, 5, 5])


def test_scale_causal_vs_offline_differ_only_as_documented():
    depth, ratio, vis, samples, _ = _runs_problem(seed=1)
    off = scale_offline(ratio, vis, samples)
    cau = scale_causal(ratio, vis, samples, max_run=1000)
    from seurat_ros.model.lifting.scale import visible_runs

    runs = visible_runs(vis)
    # a source exact per run: the causal scale equals the offline one at every visible frame
    # with a valid sample so far in its run
    valid = np.isfinite(samples) & vis
    seen = np.zeros_like(vis)
    for n in range(vis.shape[1]):
        got = False
        for t in range(vis.shape[0]):
            got = (got or valid[t, n]) if vis[t, n] else False
            seen[t, n] = got
    np.testing.assert_allclose(cau[seen], off[seen], rtol=1e-9)
    # with a noisy source they agree at the last frame of each run (the whole run seen)
    rng = np.random.default_rng(2)
    noisy = samples * rng.uniform(0.8, 1.2, samples.shape)
    off = scale_offline(ratio, vis, noisy)
    cau = scale_causal(ratio, vis, noisy, max_run=1000)
    last = vis & ~np.concatenate([vis[1:], np.zeros((1, vis.shape[1]), bool)])
    has = np.zeros(runs.max() + 1, bool)
    has[runs[np.isfinite(noisy) & vis]] = True
    m = last & has[np.maximum(runs, 0)]
    np.testing.assert_allclose(cau[m], off[m], rtol=1e-9)
    # and causal never looks ahead: truncating the future does not change the past
    cut = scale_causal(ratio[:30], vis[:30], noisy[:30], max_run=1000)
    np.testing.assert_array_equal(cut, cau[:30])


def test_causal_scaler_max_run_bounds_the_history():
    sc = CausalScaler(max_run=3)
    sc.ensure(1)
    vals = [sc.step(np.array([0]), np.array([1.0]), np.array([True]), np.array([d]))[0] for d in [1, 2, 3, 10, 20]]
    np.testing.assert_allclose(vals, [1, 1.5, 2, 3, 10])  # median of the last 3 samples


def test_causal_scaler_float32_storage_is_exact_for_float32_inputs():
    rng = np.random.default_rng(5)
    t, n = 40, 30
    ratio = rng.uniform(0.5, 2.0, (t, n)).astype(np.float32)
    samples = rng.uniform(1.0, 9.0, (t, n)).astype(np.float32)
    samples[rng.random((t, n)) < 0.2] = np.nan
    vis = rng.random((t, n)) > 0.15
    out = {}
    for dt in (np.float64, np.float32):
        sc = CausalScaler(max_run=7, dtype=dt)
        sc.ensure(n)
        out[dt] = np.stack([sc.step(np.arange(n), ratio[i], vis[i], samples[i]) for i in range(t)])
    assert np.isfinite(out[np.float64]).mean() > 0.8
    np.testing.assert_array_equal(out[np.float32], out[np.float64])


@pytest.mark.parametrize("metric,publish_ahead", [("causal", False), ("causal", True), ("offline", False)])
def test_streaming_metric_depth_matches_truth_and_the_pure_functions(metric, publish_ahead):
    from dataclasses import replace

    from seurat_ros.model.lifting.fusion import FusionParams

    t_all, window, stride = 30, 8, 4
    # causal: no occlusion, so that the look-ahead's provisional ratios (of the window that
    # decides a frame) equal the final ones the array reference sees
    ids, uv, vis, present, first = make_tracks(7, t_all, 25, occlude=0.0 if metric == "causal" else 0.2)
    yy, xx = np.mgrid[0:H, 0:W_IMG].astype(np.float64)
    dmap = true_depth(np.stack([xx, yy], -1)).astype(np.float32)
    maps = [dmap * 1.5 if t % 5 else None for t in range(t_all)]  # some frames without depth
    fusion = replace(FusionParams.preset("mono"), publish_ahead=publish_ahead)
    lifter = StreamingLifter(OraclePredictor(), window, stride, grid=4, metric=metric, max_missing=1000, fusion=fusion)
    outs, _ = feed(lifter, ids, uv, vis, present, depth_maps=maps)
    for o in outs:
        t = (o.stamp_ns - 1000) // 10
        assert (o.xyz is None) == (maps[t] is None)
    ratio = to_dense(outs, ids, t_all)
    z = np.full((t_all, ids.size), np.nan)
    for o in outs:
        if o.xyz is not None:
            t = (o.stamp_ns - 1000) // 10
            z[t, np.searchsorted(ids, o.ids)] = o.xyz[:, 2]
    # reference: the pure scale functions on the same samples
    known = np.isfinite(ratio)
    samples = np.full_like(ratio, np.nan)
    for t in range(t_all):
        if maps[t] is not None:
            samples[t] = np.where(vis[t], bilinear_sample(maps[t], uv[t]), np.nan)
    if metric == "causal":  # the causal fusion with the lifter's look-ahead, on whole arrays
        want = fuse_tracks(ratio, vis & known, samples, lifter.fusion, known, window=window, stride=stride)
    else:
        want = scale_offline(ratio, vis & known, samples, known) * ratio
    has_depth = np.array([m is not None for m in maps])
    np.testing.assert_allclose(z[has_depth], want[has_depth], rtol=1e-5, equal_nan=True)
    # where a scale exists it recovers 1.5 x the true depth (oracle ratios, exact source)
    fin = np.isfinite(z) & vis  # (occluded: the model sees the last visible position)
    assert fin.sum() > 0.5 * (known & vis)[has_depth].sum()
    np.testing.assert_allclose(z[fin], 1.5 * true_depth(uv)[fin], rtol=1e-4)
    # x, y are the lift of (u, v) at that depth
    o = next(o for o in outs if o.xyz is not None and np.isfinite(o.xyz).all() and o.ids.size)
    x = (o.uv[:, 0] - K_CAM[0, 2]) / K_CAM[0, 0] * o.xyz[:, 2]
    np.testing.assert_allclose(o.xyz[:, 0], x, rtol=1e-5, atol=1e-6)


# ----------------------------------------------------------------------------------------
# Streaming: memory, reset, validation
# ----------------------------------------------------------------------------------------
@pytest.mark.slow
def test_memory_bounded_over_a_long_stream_with_churn():
    rng = np.random.default_rng(8)
    lifter = StreamingLifter(OraclePredictor(), 8, 4, grid=4, metric="causal", max_missing=20, max_run=16)
    alive: dict[int, np.ndarray] = {}
    next_id = 0
    sizes = []
    emitted = 0
    dmap = np.full((H, W_IMG), 3.0, np.float32)
    for t in range(2000):
        for i in [i for i in alive if rng.random() < 0.03]:  # deaths
            del alive[i]
        while len(alive) < 30:  # births
            alive[next_id] = rng.uniform([5, 5], [W_IMG - 5, H - 5])
            next_id += 1
        ids = np.array(sorted(alive), dtype=np.uint32)
        for i in alive:
            alive[i] = np.clip(alive[i] + rng.normal(0, 1, 2), 2, [W_IMG - 3, H - 3])
        shown = rng.random(ids.size) > 0.1  # some tracks missing from the message
        uv = np.array([alive[int(i)] for i in ids], np.float32)
        fi = FrameInput(t, K_CAM, H, W_IMG, ids[shown], uv[shown], rng.random(shown.sum()) > 0.2, depth=dmap)
        outs = lifter.push(fi)
        emitted += len(outs)
        for o in outs:
            assert o.ids.size <= 30 + 30  # alive + recently ended (bounded by max_missing churn)
        if t % 50 == 0:
            sizes.append(lifter.state_size())
    emitted += len(lifter.flush())
    assert emitted == 2000
    assert next_id > 1000  # lots of churn
    assert all(s["buffered_frames"] <= 8 for s in sizes)
    # live slots: the 30 alive tracks plus those ended within max_missing + the window
    assert max(s["used_slots"] for s in sizes) <= 100
    caps = [s["slot_capacity"] for s in sizes]
    assert caps[-1] <= 128 and len(set(caps[len(caps) // 2:])) == 1, caps  # no growth after warm-up
    assert all(s["held_frames"] == 0 for s in sizes)


def test_reset_chain_restarts_ratios_and_keeps_every_frame():
    t_all = 30
    ids, uv, vis, present, first = make_tracks(9, t_all, 15)
    lifter = StreamingLifter(OraclePredictor(), 8, 4, grid=4, metric="none", max_missing=1000)
    outs = []
    for t in range(t_all):
        p = present[t]
        outs += lifter.push(FrameInput(1000 + 10 * t, K_CAM, H, W_IMG, ids[p], uv[t, p], vis[t, p]))
        if t == 12:
            lifter.reset_chain()
    outs += lifter.flush()
    frames = [(o.stamp_ns - 1000) // 10 for o in outs]
    assert frames == list(range(t_all))
    ratio = to_dense(outs, ids, t_all)
    d = true_depth(uv)
    # before the reset: as usual; after it every track is a new query from frame 13 (or later)
    first_after = np.maximum(first, 13)
    for t in range(t_all):
        ref = np.where(t <= 12, first, first_after)
        truth = d[t] / d[ref, np.arange(ids.size)]
        m = np.isfinite(ratio[t]) & present[t]
        np.testing.assert_allclose(ratio[t, m], truth[m], rtol=1e-5)
    assert np.isfinite(ratio[13, present[13]]).all()
    np.testing.assert_allclose(ratio[13, present[13]], 1.0)


def test_predictor_failure_does_not_wedge_the_stream():
    class Flaky(OraclePredictor):
        fail = True

        def predict(self, *a, **kw):
            if self.fail:
                self.fail = False
                raise RuntimeError("boom")
            return super().predict(*a)

    ids, uv, vis, present, _ = make_tracks(10, 30, 8)
    lifter = StreamingLifter(Flaky(), 8, 4, grid=4, metric="none")
    outs = []
    for t in range(30):
        p = present[t]
        try:
            outs += lifter.push(FrameInput(t, K_CAM, H, W_IMG, ids[p], uv[t, p], vis[t, p]))
        except RuntimeError:
            lifter.reset_chain()
    outs += lifter.flush()
    frames = [o.stamp_ns for o in outs]
    assert frames == list(range(8, 30))  # the failed window's frames are lost, the rest flows


def _good(**kw):
    base = dict(stamp_ns=1, K=K_CAM, height=H, width=W_IMG, ids=np.array([1, 2], np.uint32),
                uv=np.zeros((2, 2), np.float32), vis=np.array([True, False]))
    base.update(kw)
    return FrameInput(**base)


@pytest.mark.parametrize(
    "kw",
    [
        dict(ids=np.array([1, 1], np.uint32)),
        dict(ids=np.array([1.0, 2.0])),
        dict(ids=np.array([-1, 2])),
        dict(uv=np.zeros((3, 2), np.float32)),
        dict(uv=np.array([[0, 0], [np.nan, 1]], np.float32)),
        dict(vis=np.array([True])),
        dict(vis=np.array([0.5, 1.0])),
        dict(K=np.eye(2)),
        dict(K=np.zeros((3, 3))),
        dict(height=0),
        dict(width="wide"),
        dict(support_ids=np.array([1], np.uint32)),
        dict(support_ids=np.array([1], np.uint32), support_uv=np.zeros((2, 2)), support_vis=np.array([True])),
        dict(depth=np.zeros((4, 4), np.uint16)),
        dict(depth=np.zeros(4, np.float32)),
        dict(ids=np.zeros((2, 1), np.uint32)),
    ],
)
def test_bad_frame_input_raises_value_error(kw):
    lifter = StreamingLifter(OraclePredictor(), 8, 4)
    with pytest.raises(ValueError):
        lifter.push(_good(**kw))
    lifter.push(_good())  # the lifter is still usable


def test_stamps_must_increase_and_bad_config():
    lifter = StreamingLifter(OraclePredictor(), 8, 4)
    lifter.push(_good(stamp_ns=5))
    with pytest.raises(ValueError):
        lifter.push(_good(stamp_ns=5))
    for kw in (dict(window=8, stride=9), dict(window=8, stride=0), dict(metric="foo"), dict(max_missing=3), dict(grid=0)):
        with pytest.raises(ValueError):
            StreamingLifter(OraclePredictor(), **{"window": 8, "stride": 4, **kw})


def test_empty_frames_and_no_tracks():
    lifter = StreamingLifter(OraclePredictor(), 4, 2, metric="causal")
    outs = []
    for t in range(7):
        outs += lifter.push(_good(stamp_ns=t, ids=np.zeros(0, np.uint32), uv=np.zeros((0, 2)), vis=np.zeros(0, bool),
                                  depth=np.ones((5, 5), np.float32)))
    outs += lifter.flush()
    assert [o.stamp_ns for o in outs] == list(range(7))
    assert all(o.ids.size == 0 and o.xyz.shape == (0, 3) for o in outs)
