"""The camera model in the pipeline (CONTRACT §1): intrinsics from P by default, K on request or where
P is zero; one warning for distortion / ROI / binning; frame_id checks between depth, image and
camera_info (counted); run-time reconfiguration; the node's points filter and debug image drawing."""
from __future__ import annotations

import numpy as np
import pytest

import seurat_ros.msg_adapters as ma
import ros_helpers as rh
from seurat_ros.camera_model import CameraChecks, model_warnings, same_frame
from seurat_ros.debug_image import CANVAS_GREY, ImageCache, render
from seurat_ros.pipeline import LifterPipeline, PipelineConfig

try:
    import torch

    torch.set_num_threads(1)
except ImportError:  # pragma: no cover
    pass

F = ma.ROSBAGS


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    from seurat_ros.model.lifting.predictor import WindowPredictor

    d = tmp_path_factory.mktemp("cam")
    ckpt = rh.tiny_checkpoint(d / "tiny.pt")
    return {"scene": rh.small_scene(render=False), "predictor": WindowPredictor.from_checkpoint(str(ckpt))}


def _run(model, edit=lambda t, topic, msg: msg, **cfg):
    """Every frame of the scene through an inline pipeline; (outputs, stats, log lines)."""
    from seurat_ros.model.lifting.streaming import StreamingLifter

    scene = model["scene"]
    outs, logs = [], []
    lifter = StreamingLifter(model["predictor"], window=8, stride=4, grid=16, metric="causal")
    pipe = LifterPipeline(lifter, PipelineConfig(blocking=True, inline=True, **cfg),
                          lambda out, fid: outs.append(out), lambda lvl, txt: logs.append((lvl, txt)))
    for t in range(scene.num_frames):
        for topic, msg in rh.scene_frame_messages(F, scene, t, image=True):
            pipe.on_message(topic, edit(t, topic, msg))
    pipe.close()
    return outs, pipe.stats(), logs


def _xyz(outs):
    return np.concatenate([o.xyz for o in outs])


def test_intrinsics_from_p_by_default_k_on_request(model):
    scene = model["scene"]

    def wrong_k(t, topic, msg):  # p is the camera's, k is off by 2x in focal length
        if topic == "camera_info":
            msg.k = (scene.K * np.array([[2.0, 1, 1], [1, 2.0, 1], [1, 1, 1]])).reshape(9)
        return msg

    ref, st_ref, _ = _run(model)
    got, st, _ = _run(model, wrong_k)
    assert len(got) == len(ref) == scene.num_frames and sum(st.skipped.values()) == sum(st_ref.skipped.values()) == 0
    np.testing.assert_array_equal(_xyz(got), _xyz(ref))           # p is what counts
    np.testing.assert_array_equal(np.concatenate([o.ratio for o in got]), np.concatenate([o.ratio for o in ref]))
    k_out, _, _ = _run(model, wrong_k, intrinsics="k")
    a, b = _xyz(k_out), _xyz(ref)
    ok = np.isfinite(a).all(1) & np.isfinite(b).all(1) & (np.abs(b[:, 0]) > 0.05)
    assert ok.sum() > 100
    # a doubled focal length halves x and y at the same depth
    np.testing.assert_allclose(a[ok, 0], b[ok, 0] / 2, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(a[ok, 2], b[ok, 2], rtol=1e-5)
    with pytest.raises(ValueError, match="intrinsics='x' must be one of: p, k"):
        PipelineConfig(intrinsics="x").validate()


def test_distortion_roi_binning_warned_once_each(model):
    def distorted(t, topic, msg):
        if topic == "camera_info":
            msg.d = np.array([-0.2, 0.05, 0.0, 0.0, 0.0])
            if t >= 3:
                msg.binning_x = 2
        return msg

    outs, st, logs = _run(model, distorted)
    assert len(outs) == model["scene"].num_frames and sum(st.skipped.values()) == 0   # warned, not skipped
    warns = [txt for lvl, txt in logs if lvl == "warn"]
    assert sum("non-zero distortion" in w for w in warns) == 1
    assert sum("rectified image" in w for w in warns) == 1
    assert sum("binning 2x0" in w for w in warns) == 1
    assert not any("region of interest" in w for w in warns)
    _, _, logs = _run(model, distorted, intrinsics="k")
    assert sum("distortion is not modelled" in txt for _, txt in logs) == 1
    _, _, logs = _run(model)
    assert not any("distortion" in txt for _, txt in logs)


def test_frame_id_mismatch_is_counted_and_the_input_ignored(model):
    scene = model["scene"]

    def other_frame(t, topic, msg):
        def framed(name):  # the messages of a frame share one header object
            msg.header = F.header(ma.stamp_to_ns(msg.header.stamp), name)
            return msg

        if topic == "depth" and t in (2, 5, 9):
            return framed("camera_depth_optical_frame")             # unregistered depth
        if topic == "image" and t == 4:
            return framed("/camera_optical")                        # a leading slash is the same frame
        if topic == "image" and t == 6:
            return framed("left_camera")
        return msg

    ref, _, _ = _run(model)
    outs, st, logs = _run(model, other_frame)
    assert len(outs) == scene.num_frames                             # no frame lost
    assert st.skipped["frame_id_mismatch_depth"] == 3 and st.skipped["frame_id_mismatch_image"] == 1
    assert any("'camera_depth_optical_frame' is not camera_info's 'camera_optical'" in txt for _, txt in logs)
    stamps = [int(s) for s in scene.frame_stamps()]
    out = {o.stamp_ns: o for o in outs}
    # depth of frame 2 was ignored: the causal fusion has no sample there, so the frames differ from the reference
    assert not np.array_equal(out[stamps[2]].xyz, {o.stamp_ns: o for o in ref}[stamps[2]].xyz, equal_nan=True)
    lenient, st2, _ = _run(model, other_frame, strict_frame_id=False)
    assert st2.skipped["frame_id_mismatch_depth"] == 3                # still counted...
    np.testing.assert_array_equal(_xyz(lenient), _xyz(ref))          # ...but used


def test_same_frame_and_model_warnings():
    assert same_frame("cam", "cam") and same_frame("/cam", "cam") and same_frame("", "x") and same_frame("x", "")
    assert not same_frame("cam", "depth")
    intr = ma.Intrinsics(100, 100, 50, 40, 100, 80)
    assert model_warnings(intr) == []
    intr = ma.Intrinsics(100, 100, 50, 40, 100, 80, source="k", distortion=(0.1,) * 8, roi=(1, 2, 30, 40))
    keys = [k for k, _ in model_warnings(intr)]
    assert keys == ["distortion", "roi"]
    said = []
    checks = CameraChecks(said.append)
    for _ in range(5):
        checks.intrinsics(intr)
    assert len(said) == 2 and "0.1, ..." in said[0] and "30x40 at (1, 2)" in said[1]


def test_reconfigure_changes_max_tracks_and_trims_the_queue(model):
    from seurat_ros.model.lifting.streaming import StreamingLifter

    scene = model["scene"]
    outs = []
    lifter = StreamingLifter(model["predictor"], window=8, stride=4, grid=16, metric="causal")
    pipe = LifterPipeline(lifter, PipelineConfig(blocking=True, inline=True), lambda o, f: outs.append(o),
                          lambda *a: None)
    n = scene.query.ids.size
    for t in range(scene.num_frames):
        if t == 8:
            pipe.reconfigure(max_tracks=n // 2)
        for topic, msg in rh.scene_frame_messages(F, scene, t):
            pipe.on_message(topic, msg)
    pipe.close()
    assert pipe.config.max_tracks == n // 2
    assert pipe.stats().skipped["too_many_tracks"] == scene.num_frames - 8
    with pytest.raises(ValueError, match="queue_size=0 must be in 1..4096"):
        pipe.reconfigure(queue_size=0)
    with pytest.raises(ValueError, match="cannot change window while running"):
        pipe.reconfigure(window=4)
    assert pipe.config.queue_size == 16


def test_debug_image_draws_tracks_coloured_by_ratio():
    cache = ImageCache(3)
    for s in range(5):
        cache.put(s, np.full((40, 60, 3), s, np.uint8))
    assert len(cache) == 3 and cache.pop(1) is None
    assert cache.pop(3)[0, 0, 0] == 3 and len(cache) == 1           # 2 is older than 3: forgotten too
    uv = np.array([[10.0, 10.0], [40.0, 25.0], [np.nan, 5.0]], np.float32)
    ratio = np.array([0.5, 2.0, 1.0], np.float32)
    img = render(np.zeros((40, 60, 3), np.uint8), (40, 60), uv, ratio, np.array([True, True, True]))
    assert img.shape == (40, 60, 3) and img.dtype == np.uint8
    near, far = img[10, 10].astype(int), img[25, 40].astype(int)
    assert near[2] > near[0] + 50          # ratio 0.5: blue (approaching)
    assert far[0] > far[2] + 50            # ratio 2: red (receding)
    assert int(img.sum()) < 40 * 60 * 3 * 255 // 10                  # the rest stays as it was
    blank = render(None, (40, 60), uv[:0], ratio[:0], np.zeros(0, bool))
    assert (blank == CANVAS_GREY).all()
