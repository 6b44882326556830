"""LifterPipeline: frame synchroniser, validation, LK supporting tracks, worker and drops."""
from __future__ import annotations

import threading
import time

import cv2
import numpy as np
import pytest

import seurat_ros.msg_adapters as ma
from seurat_ros import diagnostics as dg
from seurat_ros.lk_support import LKSupportTracker, grid_seeds, lk_forward_backward
from seurat_ros.pipeline import PipelineConfig
from seurat_ros.sync import FrameSync

try:
    import torch

    torch.set_num_threads(1)
except ImportError:  # pragma: no cover
    pass

F = ma.ROSBAGS
H, W = 64, 80
K = np.array([[60.0, 0, W / 2 - 0.5], [0, 60.0, H / 2 - 0.5], [0, 0, 1]])


# ----------------------------------------------------------------------------------- FrameSync
def _add(sync: FrameSync, topic: str, stamp: int, payload=object()):
    return sync.add(topic, stamp, payload, now=0.0)


def test_sync_releases_in_stamp_order_after_all_parts():
    s = FrameSync(max_pending=4)
    assert _add(s, "camera_info", 10)[1] == []
    assert _add(s, "tracks", 10)[1] == []           # first frame waits for a newer stamp
    assert _add(s, "depth", 10)[1] == []
    st, rel, drop = _add(s, "camera_info", 20)
    assert st == "ok" and [r.stamp for r in rel] == [10] and drop == []
    assert set(rel[0].parts) == {"camera_info", "tracks", "depth"}
    # depth is in use now: frame 20 waits for it
    assert _add(s, "tracks", 20)[1] == []
    assert [r.stamp for r in _add(s, "depth", 20)[1]] == [20]


def test_sync_out_of_order_and_duplicates_are_reported():
    s = FrameSync(max_pending=4)
    _add(s, "camera_info", 1)
    _add(s, "tracks", 1)
    _add(s, "camera_info", 2)
    assert s.last_released == 1
    assert _add(s, "camera_info", 2)[0] == "duplicate"   # pending, topic already there
    _add(s, "tracks", 2)
    assert s.last_released == 2                          # after the first frame: released when complete
    assert _add(s, "tracks", 2)[0] == "duplicate"        # already released
    assert _add(s, "tracks", 0)[0] == "out_of_order"     # never seen, older than released


def test_sync_repeated_old_stamp_is_not_a_restart_but_an_advancing_one_is():
    from seurat_ros.sync import RESTART_AFTER

    s = FrameSync(max_pending=4)
    for t in range(10, 30):
        _add(s, "camera_info", t)
        _add(s, "tracks", t)
    assert [_add(s, "tracks", 15)[0] for _ in range(10)] == ["duplicate"] * 10
    s = FrameSync(max_pending=4)
    for t in range(10, 30):
        _add(s, "camera_info", t)
        _add(s, "tracks", t)
    # back inside the stream (not before its first frame): RESTART_AFTER advancing frames
    got = [_add(s, "tracks", t)[0] for t in range(20, 20 + RESTART_AFTER)]
    assert got == ["duplicate"] * (RESTART_AFTER - 1) + ["restart"]
    held = s.restart()
    assert [m.stamp for m in held if m.topic == "tracks"][-RESTART_AFTER:] == list(range(20, 20 + RESTART_AFTER))
    assert _add(s, "tracks", 0)[0] == "ok" and s.last_released is None
    # back to before the stream's first frame (a loop, however short): two advancing frames
    s = FrameSync(max_pending=4)
    for t in range(10, 13):
        _add(s, "camera_info", t)
        _add(s, "tracks", t)
    assert [_add(s, "tracks", t)[0] for t in (10, 11)] == ["duplicate", "restart"]


def test_sync_newer_stamp_on_a_topic_settles_a_missing_part():
    s = FrameSync(max_pending=8)
    for t in (1, 2):
        for top in ("camera_info", "tracks", "depth"):
            _add(s, top, t)
    assert s.last_released == 2
    # frame 3 has no depth, but depth already delivered frame 4: frame 3 goes without it
    _add(s, "camera_info", 3)
    _add(s, "depth", 4)
    st, rel, _ = _add(s, "tracks", 3)
    assert [r.stamp for r in rel] == [3] and "depth" not in rel[0].parts
    # depth 4 came before its tracks: frame 4 takes it
    _add(s, "camera_info", 4)
    st, rel, _ = _add(s, "tracks", 4)
    assert [r.stamp for r in rel] == [4] and set(rel[0].parts) == {"camera_info", "tracks", "depth"}
    # frame 5 without camera_info: it waits for it until a newer one or the next frame's tracks
    assert _add(s, "tracks", 5)[1] == [] and _add(s, "depth", 5)[1] == []
    _add(s, "depth", 6)
    rel = _add(s, "tracks", 6)[1]
    assert [r.stamp for r in rel] == [5] and rel[0].cached_camera_info
    rel = _add(s, "camera_info", 6)[1]
    assert [r.stamp for r in rel] == [6] and not rel[0].cached_camera_info


def test_sync_bounds_pending_frames():
    s = FrameSync(max_pending=3)
    dropped = []
    for t in range(10):
        _, _, d = _add(s, "tracks", t)   # never any camera_info
        dropped += [x.stamp for x in d]
    assert len(s.pending) <= 3
    assert dropped == list(range(len(dropped))) and len(dropped) >= 6


def test_sync_late_optional_topic_is_matched_to_its_pending_frame():
    """depth one to three frames behind its tracks (and starting late): every frame gets it."""
    for lag in (1, 2, 3):
        skips = []
        s = FrameSync(max_pending=8, skip=lambda r, t, st: skips.append(r), expected=lambda: ("depth",))
        released = []
        for t in range(20):
            released += _add(s, "camera_info", t)[1]
            released += _add(s, "tracks", t)[1]
            if t >= lag:
                released += _add(s, "depth", t - lag)[1]
        released += s.release(everything=True)[0]
        assert [r.stamp for r in released] == list(range(20))
        assert all("depth" in r.parts for r in released[:20 - lag]), lag
        assert skips == ["unmatched_depth"] * 0, skips
    # no expected() hint, depth starting at frame 5, one frame late: from then on every frame has it
    s = FrameSync(max_pending=8)
    released = []
    for t in range(20):
        released += _add(s, "camera_info", t)[1]
        released += _add(s, "tracks", t)[1]
        if t >= 6:
            st, rel, _ = _add(s, "depth", t - 1)
            released += rel
            assert st == ("late" if t in (6, 7) else "ok")
    with_depth = [r.stamp for r in released if "depth" in r.parts]
    assert with_depth == list(range(7, 19))      # the one late depth puts it back in use


def test_sync_slop_matches_the_nearest_frame():
    ms = 1_000_000
    s = FrameSync(max_pending=8, slop_ns=5 * ms)
    released = []
    for k in range(10):
        t = k * 33 * ms
        _add(s, "camera_info", t)
        _add(s, "depth", t + (k % 5 + 1) * ms)        # 1..5 ms after the frame
        _add(s, "image", t - (k % 5 + 1) * ms)        # 1..5 ms before it
        released += _add(s, "tracks", t)[1]
    released += s.release(everything=True)[0]
    assert [r.stamp for r in released] == [k * 33 * ms for k in range(10)]
    for k, r in enumerate(released):
        assert r.match["depth"] == r.stamp + (k % 5 + 1) * ms and r.match["image"] == r.stamp - (k % 5 + 1) * ms
    # exact by default: 1 ms off never matches
    skips = []
    s = FrameSync(max_pending=8, skip=lambda r, t, st: skips.append(r))
    for k in range(4):
        _add(s, "camera_info", k * 33 * ms)
        _add(s, "depth", k * 33 * ms + ms)
        _add(s, "tracks", k * 33 * ms)
    rel = s.release(everything=True)[0]
    assert all("depth" not in r.parts for r in rel) and skips.count("unmatched_depth") == 4


def test_sync_camera_info_published_once_serves_every_frame():
    s = FrameSync(max_pending=8)
    _add(s, "camera_info", 0)
    released = []
    for t in range(10):
        released += _add(s, "tracks", t)[1]
    assert [r.stamp for r in released] == list(range(10))
    assert all(r.parts["camera_info"] is not None for r in released)
    # a camera_info that comes once, after the first frames, serves the frames still waiting
    s = FrameSync(max_pending=8)
    released = []
    for t in range(5):
        released += _add(s, "tracks", t)[1]
    assert released == []
    released += _add(s, "camera_info", 3)[1]
    released += _add(s, "tracks", 5)[1]
    assert [r.stamp for r in released] == [0, 1, 2, 3, 4]    # 5 waits for its own until frame 6


def test_sync_a_single_future_stamp_is_held_and_dropped():
    skips = []
    s = FrameSync(max_pending=4, skip=lambda r, t, st: skips.append(r))
    released = []
    period = 33_000_000
    for k in range(30):
        t = k * period
        if k == 10:
            released += _add(s, "camera_info", 3600 * 10**9)[1]
            assert _add(s, "tracks", 3600 * 10**9)[0] == "held"
        released += _add(s, "camera_info", t)[1]
        released += _add(s, "tracks", t)[1]
    assert [r.stamp for r in released] == [k * period for k in range(30)]   # nothing lost, no restart
    assert skips.count("stamp_jump") == 1
    # a real jump (confirmed by the next frame) goes through
    s = FrameSync(max_pending=4)
    released = []
    for k in list(range(10)) + [100000, 100001, 100002]:
        released += _add(s, "camera_info", k * period)[1]
        released += _add(s, "tracks", k * period)[1]
    assert [r.stamp // period for r in released] == list(range(10)) + [100000, 100001, 100002]


def test_sync_optional_topic_that_stops_is_no_longer_waited_for():
    s = FrameSync(max_pending=3)
    released = []
    for t in range(12):
        _add(s, "camera_info", t)
        released += [r.stamp for r in _add(s, "tracks", t)[1]]
        if t < 4:
            released += [r.stamp for r in _add(s, "depth", t)[1]]
    assert released == sorted(released) and len(set(released)) == len(released)
    assert released[-1] >= 10  # after the depth stream stopped, frames flow again without it


# ------------------------------------------------------------------------------------------ LK
def _texture(h: int, w: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return cv2.GaussianBlur((rng.random((h, w)) * 255).astype(np.uint8), (0, 0), 1.5)


def test_lk_forward_backward_recovers_a_translation():
    base = _texture(160, 160)
    prev, cur = base[20:120, 20:120], base[22:122, 17:117]  # content moves by (+3, -2) px
    pts = grid_seeds(100, 100, 8)
    new, ok = lk_forward_backward(np.ascontiguousarray(prev), np.ascontiguousarray(cur), pts, 15, 3, 1.0)
    assert ok.mean() > 0.9
    err = np.abs(new[ok] - (pts[ok] + np.array([3.0, -2.0])))
    assert np.median(err) < 0.1


def test_lk_support_tracker_generations_and_visibility():
    base = _texture(200, 200, seed=1)
    tr = LKSupportTracker(grid=6, window=8, stride=4)
    frames = []
    for k in range(12):
        img = np.ascontiguousarray(base[40 + k:140 + k, 40 + 2 * k:140 + 2 * k])  # moves (-2, -1) px / frame
        frames.append(tr.step(img))
    # seeded at frames 0, 4, 8; each generation lives window + stride - 1 = 11 frames
    assert frames[0].ids.tolist() == list(range(36))
    assert len(frames[4].ids) == 72 and len(frames[8].ids) == 108
    last = frames[10]
    assert 0 in last.ids and len(last.ids) == 108
    assert len(frames[11].ids) == 72 and 0 not in frames[11].ids  # generation 0 has ended
    g0 = frames[10]
    sel = g0.ids < 36
    seeds = grid_seeds(100, 100, 6)
    expect = seeds + np.array([-20.0, -10.0])
    inside = (expect[:, 0] > 5) & (expect[:, 1] > 5)
    vis = g0.vis[sel]
    assert vis[inside].mean() > 0.8
    assert np.median(np.abs(g0.uv[sel][inside & vis] - expect[inside & vis])) < 0.3
    # points that left the image are reported occluded
    assert not vis[expect[:, 0] < -1].any()


def test_lk_support_flat_image_is_not_visible():
    tr = LKSupportTracker(grid=4, window=4, stride=2)
    flat = np.full((50, 50), 128, np.uint8)
    seeds = tr.step(flat)
    assert seeds.vis.all() and seeds.ids.size == 16          # the seed frame: every grid point, visible
    out = tr.step(flat.copy())
    # LK cannot lock onto a textureless image: after the seed frame, no track claims to be visible
    assert np.array_equal(out.ids, seeds.ids) and not out.vis.any()
    # the next window's seeds (re-initialised every stride) are visible at their seed frame only
    third = tr.step(flat.copy())
    assert third.vis[third.ids >= 16].all() and not third.vis[third.ids < 16].any()
    assert not tr.step(flat.copy()).vis.any()


def test_config_validation():
    PipelineConfig().validate()
    for bad in (dict(window=1), dict(window=65), dict(stride=9), dict(stride=0), dict(max_tracks=0),
                dict(queue_size=0)):
        with pytest.raises(ValueError):
            PipelineConfig(**bad).validate()


def test_counters_snapshot_is_consistent():
    c = dg.PipelineCounters()

    def hammer():
        for _ in range(1000):
            c.skip("x")
            c.add("frames_in")

    ts = [threading.Thread(target=hammer) for _ in range(4)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    s = c.snapshot()
    assert s.skipped["x"] == 4000 and s.frames_in == 4000 and s.skipped_by_unit()["messages"] == 4000
    kv = dict(s.key_values())
    assert kv["skipped/x"] == "4000" and kv["frames_in"] == "4000"


def test_diagnostics_levels_come_from_a_sliding_window():
    """One bad message is WARN for one window, then OK; a stalled input is ERROR; totals per unit."""
    c = dg.PipelineCounters()
    task = dg.DiagnosticsTask(window_s=2.0, stale_s=3.0)
    assert task.update(c.snapshot(), now=0.0).level == dg.OK          # nothing yet: waiting, not an error
    c.message("tracks")
    t0 = c.last_input()
    c.skip(dg.SKIP_BAD_UV, 7)
    c.skip(dg.SKIP_DUPLICATE)
    h = task.update(c.snapshot(), now=t0 + 0.1)
    assert h.level == dg.WARN and "1 messages skipped" in h.message and "7 points invalid" in h.message
    units = c.snapshot().skipped_by_unit()
    assert units == {"frames_lost": 0, "frames_partial": 0, "messages": 1, "points": 7}
    levels = []
    for k in range(1, 40):   # input keeps coming at 10 Hz, nothing else goes wrong
        c.message("tracks")
        c._s.last_input = t0 + 0.1 * k
        levels.append(task.update(c.snapshot(), now=t0 + 0.1 * k).level)
    assert levels[0] == dg.WARN and levels[-1] == dg.OK and dg.WARN not in levels[levels.index(dg.OK):]
    vals = dict(task.update(c.snapshot(), now=t0 + 4.0).values)
    assert abs(float(vals["rate_hz/in/tracks"]) - 10.0) < 1.5
    h = task.update(c.snapshot(), now=t0 + 3.9 + 3.5)                   # silence for 3.5 s
    assert h.level == dg.ERROR and h.message.startswith("no input for")
    c.skip(dg.SKIP_WORKER_ERROR)
    c.message("tracks")
    assert task.update(c.snapshot(), now=c.last_input()).level == dg.ERROR


# ------------------------------------------------------------------- the pipeline with the model
import ros_helpers as rh  # noqa: E402
from seurat_ros.pipeline import LifterPipeline  # noqa: E402


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    from seurat_ros.model.lifting.predictor import WindowPredictor

    d = tmp_path_factory.mktemp("pipe")
    ckpt = rh.tiny_checkpoint(d / "tiny.pt")
    return {"scene": rh.small_scene(render=True), "predictor": WindowPredictor.from_checkpoint(str(ckpt))}


def _lifter(predictor, **kw):
    from seurat_ros.model.lifting.streaming import StreamingLifter

    return StreamingLifter(predictor, window=8, stride=4, grid=kw.pop("grid", 24), metric=kw.pop("metric", "causal"), **kw)


class _Collect:
    def __init__(self):
        self.outs, self.frame_ids = [], []

    def __call__(self, out, frame_id):
        self.outs.append(out)
        self.frame_ids.append(frame_id)


def _quiet(level, text):
    pass


@pytest.mark.parametrize("inline", [False, True], ids=["worker", "inline"])
def test_pipeline_equals_direct_lifter_whatever_the_message_order(model, inline):
    from seurat_ros.model.lifting.streaming import FrameInput

    scene = model["scene"]
    rng = np.random.default_rng(0)
    col = _Collect()
    pipe = LifterPipeline(_lifter(model["predictor"]), PipelineConfig(blocking=True, inline=inline), col, _quiet)
    assert (pipe._worker is None) == inline                      # inline: no worker thread at all
    for t in range(scene.num_frames):
        msgs = rh.scene_frame_messages(F, scene, t)
        for j in rng.permutation(len(msgs)):
            pipe.on_message(*msgs[j])
    rep = pipe.close()
    assert rep.pending_dropped == 0 and rep.flushed > 0
    direct = []
    lifter = _lifter(model["predictor"])
    for t in range(scene.num_frames):
        m = dict(rh.scene_frame_messages(F, scene, t))
        q, s = ma.read_tracks(m["tracks"]), ma.read_tracks(m["support_tracks"])
        direct += lifter.push(FrameInput(int(scene.frame_stamps()[t]), scene.K, scene.height, scene.width, q.ids,
                                         q.uv, q.vis, s.ids, s.uv, s.vis, ma.depth_image_to_metres(m["depth"])))
    direct += lifter.flush()
    assert [o.stamp_ns for o in col.outs] == [o.stamp_ns for o in direct] == [int(s) for s in scene.frame_stamps()]
    for a, b in zip(col.outs, direct):
        assert np.array_equal(a.ids, b.ids)
        np.testing.assert_array_equal(a.ratio, b.ratio)
        np.testing.assert_array_equal(a.xyz, b.xyz)
    assert set(col.frame_ids) == {"camera_optical"}
    st = pipe.stats()
    assert st.frames_in == st.frames_out == scene.num_frames and st.skipped == {}
    assert st.support_source == "support_tracks"
    assert st.window_latency_ms["count"] >= 3 and st.io_latency_ms["count"] == scene.num_frames


def test_pipeline_flush_idle_publishes_the_tail_and_goes_on(model):
    scene = model["scene"]
    col = _Collect()
    pipe = LifterPipeline(_lifter(model["predictor"]), PipelineConfig(blocking=True, inline=True), col, _quiet,
                          lifter_factory=lambda: _lifter(model["predictor"]))
    for t in range(10):
        for topic, msg in rh.scene_frame_messages(F, scene, t):
            pipe.on_message(topic, msg)
    assert len(col.outs) == 4                                   # frames 4..9 wait for the next window
    assert not pipe.flush_idle(60.0)                            # not idle long enough
    time.sleep(0.05)
    assert pipe.flush_idle(0.01) and len(col.outs) == 10        # the tail is out
    assert not pipe.flush_idle(0.01)                            # nothing left to flush
    for t in range(10, 16):
        for topic, msg in rh.scene_frame_messages(F, scene, t):
            pipe.on_message(topic, msg)
    pipe.close()
    assert [o.stamp_ns for o in col.outs] == [int(s) for s in scene.frame_stamps()]
    np.testing.assert_allclose(col.outs[10].ratio, 1.0, atol=1e-6)   # a new chain after the end of stream
    assert pipe.stats().idle_flushes == 1


def test_pipeline_drops_oldest_work_when_the_model_falls_behind(model):
    scene = model["scene"]

    class Slow:
        def __init__(self, inner):
            self.inner = inner

        def predict(self, *a, **kw):
            time.sleep(0.15)
            return self.inner.predict(*a, **kw)

    col = _Collect()
    pipe = LifterPipeline(_lifter(Slow(model["predictor"])), PipelineConfig(queue_size=2), col, _quiet)
    for rep in range(3):  # 48 frames as fast as possible
        for t in range(scene.num_frames):
            for topic, msg in rh.scene_frame_messages(F, scene, t, depth=False):
                if rep:
                    msg.header.stamp = F.time(*divmod(int(scene.frame_stamps()[t]) + rep * 10**9, 10**9))
                pipe.on_message(topic, msg)
    pipe.close()
    st = pipe.stats()
    stamps = [o.stamp_ns for o in col.outs]
    assert st.dropped_work > 0 and st.chain_resets > 0
    assert stamps == sorted(set(stamps))                      # once each, in order
    assert st.frames_out == len(stamps) == st.frames_in - st.dropped_work
    assert st.skipped.get("worker_error", 0) == 0


def test_pipeline_query_fallback_and_close_without_flush(model):
    scene = model["scene"]
    col = _Collect()
    logs = []
    pipe = LifterPipeline(_lifter(model["predictor"]), PipelineConfig(blocking=True), col,
                          lambda lvl, txt: logs.append((lvl, txt)))
    for t in range(10):
        for topic, msg in rh.scene_frame_messages(F, scene, t, support=False, depth=False):
            pipe.on_message(topic, msg)
    assert pipe.wait_idle(30)
    rep = pipe.close(flush=False)
    st = pipe.stats()
    assert st.support_source == "query"
    assert sum("query tracks serve as supporting tracks" in txt for _, txt in logs) == 1
    # windows ran at frames 7 (frames 0-3 out); frames 4..8 were inside the lifter, 9 pending in the sync
    assert len(col.outs) == 4 and rep.pending_dropped == 6 and rep.flushed == 0


@pytest.mark.parametrize("inline", [False, True], ids=["worker", "inline"])
def test_pipeline_counts_bad_input_and_never_raises(model, inline):
    scene = model["scene"]
    col = _Collect()
    pipe = LifterPipeline(_lifter(model["predictor"]), PipelineConfig(blocking=True, inline=inline, max_tracks=50),
                          col, _quiet)
    for t in range(4):
        for topic, msg in rh.scene_frame_messages(F, scene, t, depth=False):
            if topic == "tracks" and t == 1:
                tr = ma.read_tracks(msg)
                uv = tr.uv.copy()
                uv[0] = np.nan
                msg = ma.make_tracks_cloud(F, msg.header, tr.ids[:40], uv[:40], tr.vis[:40])
            pipe.on_message(topic, msg)
    pipe.on_message("tracks", object())                       # no header at all
    pipe.on_message("depth", ma.make_image(F, F.header(int(scene.frame_stamps()[4]), "c"),
                                           np.zeros((4, 4), np.uint8), "mono8"))  # not a depth encoding
    pipe.close()
    st = pipe.stats()
    assert st.skipped["too_many_tracks"] == 3                 # 64 queries > max_tracks 50, frames 0, 2, 3
    assert st.skipped["invalid_uv_points"] == 1
    assert st.skipped["malformed_tracks"] == 1 and st.skipped["malformed_depth"] == 1
    assert [o.stamp_ns for o in col.outs] == [int(scene.frame_stamps()[1])]
    with pytest.raises(ValueError):
        pipe.on_message("nonsense", object())


@pytest.mark.parametrize("inline", [False, True], ids=["worker", "inline"])
def test_pipeline_resolution_change_is_skipped_then_adopted(model, inline):
    from seurat_ros.pipeline import RESOLUTION_SETTLE

    scene = model["scene"]
    col = _Collect()
    pipe = LifterPipeline(_lifter(model["predictor"]), PipelineConfig(blocking=True, inline=inline), col, _quiet)
    stamp0 = int(scene.frame_stamps()[0])
    n = 4 + RESOLUTION_SETTLE + 4
    for k in range(n):
        t = k % scene.num_frames
        for topic, msg in rh.scene_frame_messages(F, scene, t, depth=False):
            msg.header.stamp = F.time(*divmod(stamp0 + k * 33_000_000, 10**9))
            if topic == "camera_info" and k >= 4:
                msg.width = scene.width * 2                        # the camera switches mode at frame 4
            pipe.on_message(topic, msg)
    pipe.close()
    st = pipe.stats()
    assert st.skipped["camera_info_resolution_changed"] == RESOLUTION_SETTLE
    assert st.chain_resets == 1
    # frames 0-3 at the old size, the frames after the switch was adopted at the new one
    assert len(col.outs) == n - RESOLUTION_SETTLE


@pytest.mark.parametrize("inline", [False, True], ids=["worker", "inline"])
def test_pipeline_restarts_when_stamps_jump_back(model, inline):
    """A looping bag: the second pass starts over with a fresh lifter, every frame of it kept."""

    scene = model["scene"]
    col = _Collect()
    made = []

    def factory():
        made.append(_lifter(model["predictor"]))
        return made[-1]

    pipe = LifterPipeline(factory(), PipelineConfig(blocking=True, inline=inline), col, _quiet,
                          lifter_factory=factory)
    for _ in range(2):
        for t in range(scene.num_frames):
            for topic, msg in rh.scene_frame_messages(F, scene, t, depth=False):
                pipe.on_message(topic, msg)
    pipe.close()
    st = pipe.stats()
    T = scene.num_frames
    assert st.stream_restarts == 1 and len(made) == 2
    assert st.skipped == {}            # the messages that looked old belonged to the new pass: none is lost
    stamps = [o.stamp_ns for o in col.outs]
    first, second = stamps[:T], stamps[T:]
    assert first == [int(s) for s in scene.frame_stamps()]
    assert second == first             # every frame of the second pass, in order
    # the new stream starts from scratch: a track's ratio is 1 at its first frame of the new stream
    np.testing.assert_allclose(col.outs[T].ratio, 1.0, atol=1e-6)


def test_pipeline_restart_forgets_the_pinned_resolution(model):
    """A camera back at another resolution after a restart (stamps from the start again): every frame
    of the new pass is used, none waits RESOLUTION_SETTLE frames."""
    scene = model["scene"]
    col = _Collect()
    mk = lambda: _lifter(model["predictor"])  # noqa: E731
    pipe = LifterPipeline(mk(), PipelineConfig(blocking=True, inline=True), col, _quiet, lifter_factory=mk)
    for width in (scene.width * 2, scene.width):
        for t in range(scene.num_frames):
            for topic, msg in rh.scene_frame_messages(F, scene, t, depth=False):
                if topic == "camera_info":
                    msg.width = width
                pipe.on_message(topic, msg)
    pipe.close()
    st = pipe.stats()
    assert st.stream_restarts == 1 and "camera_info_resolution_changed" not in st.skipped
    assert len(col.outs) == 2 * scene.num_frames


def test_sync_optional_topic_that_resumes_after_a_long_gap_is_used_again():
    """depth for frames 0-9, none for 12 frames (longer than max_pending), then again, sent right after
    each frame's tracks: every frame from the one after the first resumed message has depth."""
    s = FrameSync(max_pending=8)
    released = []
    for t in range(40):
        released += _add(s, "camera_info", t)[1]
        released += _add(s, "tracks", t)[1]
        if t < 10 or t >= 22:
            released += _add(s, "depth", t)[1]
    released += s.release(everything=True)[0]
    assert [r.stamp for r in released] == list(range(40))
    with_depth = {r.stamp for r in released if "depth" in r.parts}
    assert set(range(1, 10)) <= with_depth and set(range(23, 40)) <= with_depth


def test_bench_lk_supports_equal_the_pipeline_on_image(model):
    """`predict_scene(supports="lk")` (the bench's seurat_node_lk row) gives what the pipeline
    publishes when a bag has /image and no /support_tracks (it tracks its own LK grid)."""
    from seurat_ros.model.predict import predict_scene

    scene = model["scene"]
    col = _Collect()
    pipe = LifterPipeline(_lifter(model["predictor"], grid=16), PipelineConfig(blocking=True, inline=True, support_grid=16),
                          col, _quiet)
    for t in range(scene.num_frames):
        for topic, msg in rh.scene_frame_messages(F, scene, t, support=False, image=True):
            pipe.on_message(topic, msg)
    pipe.close()
    assert pipe.stats().support_source == "image"
    got = predict_scene(scene, model["predictor"], metric="causal", grid=16, supports="lk")
    col_of = {int(i): j for j, i in enumerate(scene.query.ids.tolist())}
    for t, o in enumerate(col.outs):
        c = [col_of[int(i)] for i in o.ids]
        np.testing.assert_allclose(got["ratio"][t, c], o.ratio, rtol=1e-6)
        np.testing.assert_allclose(got["depth"][t, c], o.xyz[:, 2], rtol=1e-5)
    scene_sup = predict_scene(scene, model["predictor"], metric="causal", grid=16)
    assert not np.allclose(np.nan_to_num(scene_sup["ratio"]), np.nan_to_num(got["ratio"]))
