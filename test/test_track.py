"""The built-in classical tracker (`seurat_ros.klt`), video input (`seurat_ros.video`) and `seurat track`."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from seurat_ros.errors import SeuratError
from seurat_ros.klt import SUPPORT_ID_BASE, KLTTracker, frames_to_tracks, grid_points
from seurat_ros.video import (
    VIDEO_EPOCH_NS, VideoReader, fov_intrinsics, load_camera_info_yaml, resized_size, scale_intrinsics,
)

cv2.setNumThreads(1)
H, W = 96, 128


def _texture(seed: int = 0, size: int = 320) -> np.ndarray:
    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur((rng.random((size, size)) * 255).astype(np.uint8), (0, 0), 1.5)
    return cv2.normalize(tex, None, 0, 255, cv2.NORM_MINMAX)


def _translating(n: int, du: float = 2.0, dv: float = 1.0, seed: int = 0) -> list[np.ndarray]:
    """Frames of a texture moving by (-du, -dv) pixels per frame in the image (integer shifts)."""
    tex = _texture(seed)
    return [np.ascontiguousarray(tex[40 + int(t * dv):40 + int(t * dv) + H, 40 + int(t * du):40 + int(t * du) + W])
            for t in range(n)]


def _run(tracker: KLTTracker, frames: list[np.ndarray]):
    out = []
    for g in frames:
        out += tracker.step(g)
    out += tracker.finish()
    return out


def test_tracks_follow_a_known_translation():
    frames = _translating(12)
    out = _run(KLTTracker(H, W, "features", count=40), frames)
    assert [f.index for f in out] == list(range(12))            # every frame once, in order
    tr = frames_to_tracks(out)
    assert 20 <= (tr.alive[0]).sum() <= 40
    step = tr.uv[1:] - tr.uv[:-1]
    both = tr.vis[1:] & tr.vis[:-1]
    err = np.abs(step[both] - np.array([-2.0, -1.0]))
    assert both.sum() > 200 and np.median(err) < 0.05 and np.percentile(err, 95) < 0.3
    # first frame of every track is visible; visible implies alive
    first = np.argmax(tr.alive, axis=0)
    assert tr.vis[first, np.arange(tr.num_tracks)].all()
    assert not (tr.vis & ~tr.alive).any()
    # every published position is inside the image
    uv = tr.uv[tr.alive]
    assert (uv >= -0.5).all() and (uv[:, 0] <= W - 0.5).all() and (uv[:, 1] <= H - 0.5).all()


def test_lost_tracks_end_new_ones_keep_the_count_and_ids_are_unique():
    frames = _translating(25, du=3.0, dv=0.0)       # content leaves on the left, enters on the right
    trk = KLTTracker(H, W, "features", count=40, min_distance=6)
    out = _run(trk, frames)
    tr = frames_to_tracks(out)
    alive_per_frame = tr.alive.sum(axis=1)
    assert alive_per_frame.min() >= 30                # kept ~N alive by re-spawning
    assert trk.num_started > 50                       # tracks left and new ones started
    ids = np.concatenate([f.ids for f in out])
    assert ids.dtype == np.uint32
    for f in out:
        assert len(np.unique(f.ids)) == len(f.ids)
    # a track that ended never comes back: alive frames are one contiguous run
    for n in range(tr.num_tracks):
        a = np.flatnonzero(tr.alive[:, n])
        assert a[-1] - a[0] + 1 == len(a)


def test_occluded_then_ended_with_trailing_occlusion_dropped():
    frames = _translating(14, du=0.0, dv=0.0)          # static texture
    for t in range(5, 14):                             # a flat occluder covers the right half from frame 5
        frames[t] = frames[t].copy()
        frames[t][:, W // 2:] = 128
    trk = KLTTracker(H, W, "features", count=60, max_occluded=3)
    tr = frames_to_tracks(_run(trk, frames), num_frames=14)
    right = tr.uv[0, :, 0] > W // 2 + 12               # tracks that started well inside the covered half
    right &= tr.alive[0]
    assert right.sum() >= 5
    # visible before the occluder, gone after it (ended, trailing occluded frames dropped)
    assert tr.vis[:5, right].all()
    assert not tr.alive[5:, right].any()
    left = tr.alive[0] & (tr.uv[0, :, 0] < W // 2 - 12)
    assert tr.vis[:, left].mean() > 0.95               # untouched half stays tracked


def test_occlusion_shorter_than_limit_keeps_the_track():
    frames = _translating(12, du=0.0, dv=0.0)
    for t in (5, 6):                                   # a 2-frame flash of noise on the whole image
        frames[t] = _texture(seed=t)[:H, :W]
    tr = frames_to_tracks(_run(KLTTracker(H, W, "features", count=30, max_occluded=4), frames))
    start = tr.alive[0]
    assert start.sum() >= 15
    occl = ~tr.vis[5:7, start]
    assert occl.mean() > 0.8                           # occluded during the flash ...
    assert tr.vis[8:, start].mean() > 0.9              # ... and re-acquired (same id) after it
    assert tr.alive[:, start].mean() > 0.9             # occluded frames keep their (estimated) position


def test_grid_mode_covers_the_image_and_respawns():
    frames = _translating(16, du=3.0, dv=0.0)
    trk = KLTTracker(H, W, "grid", spacing=12, id_base=SUPPORT_ID_BASE)
    out = _run(trk, frames)
    cells = len(grid_points(H, W, 12))
    counts = [len(f.ids) for f in out]
    assert min(counts) >= 0.7 * cells and max(counts) <= 2.0 * cells
    assert all((f.ids >= SUPPORT_ID_BASE).all() for f in out)
    # the right edge keeps being covered as new content enters
    last = out[-1]
    rows = H // 12
    assert (last.uv[:, 0] > W - 24).sum() >= rows - 2


def test_flat_image_spawns_nothing_and_does_not_crash():
    flat = [np.full((H, W), 77, np.uint8)] * 5
    for trk in (KLTTracker(H, W, "features", count=20), KLTTracker(H, W, "grid", spacing=10)):
        out = _run(trk, flat)
        assert len(out) == 5 and all(len(f.ids) == 0 for f in out)


def test_tracker_rejects_bad_settings_and_frames():
    with pytest.raises(ValueError):
        KLTTracker(0, W)
    with pytest.raises(ValueError):
        KLTTracker(H, W, "grid", spacing=1)
    with pytest.raises(ValueError):
        KLTTracker(H, W, "dense")
    with pytest.raises(ValueError):
        KLTTracker(H, W).step(np.zeros((H + 1, W), np.uint8))


# ---- video input and intrinsics ---------------------------------------------------------------

def _write_video(path, frames_rgb, fps=12.0):
    h, w = frames_rgb[0].shape[:2]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    assert vw.isOpened()
    for f in frames_rgb:
        vw.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    vw.release()


def test_video_reader_frames_and_stamps(tmp_path):
    frames = [np.repeat(g[:, :, None], 3, axis=2) for g in _translating(7)]
    path = tmp_path / "v.mp4"
    _write_video(path, frames, fps=12.0)
    rd = VideoReader(path, max_frames=5)
    got = list(rd)
    assert [f.index for f in got] == list(range(5))
    assert got[0].rgb.shape == (H, W, 3) and got[0].rgb.dtype == np.uint8
    assert got[0].stamp_ns == VIDEO_EPOCH_NS
    assert got[3].stamp_ns - got[0].stamp_ns == round(3 * 1e9 / 12.0)
    assert np.abs(got[2].rgb.astype(int) - frames[2].astype(int)).mean() < 12   # lossy codec


def test_video_reader_bad_input(tmp_path):
    with pytest.raises(SeuratError, match="no such file"):
        VideoReader(tmp_path / "missing.mp4")
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"this is not a video" * 100)
    with pytest.raises(SeuratError):
        list(VideoReader(junk))
    with pytest.raises(SeuratError):
        VideoReader(junk if False else _make_one(tmp_path), max_frames=0)


def _make_one(tmp_path):
    p = tmp_path / "one.mp4"
    _write_video(p, [np.zeros((32, 32, 3), np.uint8)] * 2)
    return p


def test_intrinsics_from_fov_resize_and_yaml(tmp_path):
    K = fov_intrinsics(640, 480, 60.0)
    assert K[0, 0] == pytest.approx(320 / np.tan(np.radians(30)))
    assert K[0, 2] == pytest.approx(319.5) and K[1, 2] == pytest.approx(239.5)
    with pytest.raises(SeuratError):
        fov_intrinsics(640, 480, 180.0)
    assert resized_size(854, 480, 427) == (427, 240)
    assert resized_size(480, 854, 427) == (240, 427)
    assert resized_size(854, 480, None) == (854, 480)
    # resizing keeps the same ray through the same scene point (pixel-centre convention)
    K2 = scale_intrinsics(K, 0.5, 0.5)
    u, v = 100.0, 50.0
    ray = np.linalg.solve(K, [u, v, 1.0])
    ray2 = np.linalg.solve(K2, [(u + 0.5) * 0.5 - 0.5, (v + 0.5) * 0.5 - 0.5, 1.0])
    assert np.allclose(ray, ray2)
    # full-image FOV is the same before and after resize
    assert np.allclose(scale_intrinsics(K, 0.5, 0.5), fov_intrinsics(320, 240, 60.0))

    yml = tmp_path / "cam.yaml"
    yml.write_text("image_width: 640\nimage_height: 480\ncamera_name: cam\ncamera_matrix:\n  rows: 3\n  cols: 3\n"
                   "  data: [500.0, 0.0, 320.0, 0.0, 505.0, 240.0, 0.0, 0.0, 1.0]\n"
                   "distortion_model: plumb_bob\ndistortion_coefficients:\n  rows: 1\n  cols: 5\n"
                   "  data: [0, 0, 0, 0, 0]\n")
    Ky, w, h = load_camera_info_yaml(yml)
    assert (w, h) == (640, 480) and Ky[0, 0] == 500.0 and Ky[1, 1] == 505.0 and Ky[1, 2] == 240.0
    bad = tmp_path / "bad.yaml"
    bad.write_text("image_width: 640\ncamera_matrix: {rows: 2, cols: 2, data: [1, 2, 3, 4]}\n")
    with pytest.raises(SeuratError):
        load_camera_info_yaml(bad)
    bad.write_text(": : [\n")
    with pytest.raises(SeuratError):
        load_camera_info_yaml(bad)
    with pytest.raises(SeuratError):
        load_camera_info_yaml(tmp_path / "nope.yaml")


# ---- `seurat track` ---------------------------------------------------------------------------

def _bag_frames(path):
    """{topic: [(log_time, stamp, msg)]} of a bag."""
    from seurat_ros.msg_adapters import stamp_to_ns
    from seurat_ros.bagio import open_bag

    out: dict[str, list] = {}
    with open_bag(path) as bag:
        for topic, t, msg in bag.messages():
            out.setdefault(topic, []).append((t, stamp_to_ns(msg.header.stamp), msg))
    return out


def _rgb_clip(n=8, du=2.0, dv=1.0):
    return [np.repeat(g[:, :, None], 3, axis=2) for g in _translating(n, du, dv)]


def test_track_video_writes_a_contract_bag(tmp_path, capsys):
    from seurat_ros.msg_adapters import camera_info_to_intrinsics, read_tracks
    from seurat_ros.cli import main

    video = tmp_path / "clip.mp4"
    _write_video(video, _rgb_clip(10), fps=10.0)
    out = tmp_path / "t.mcap"
    assert main(["track", str(video), str(out), "--queries", "30", "--max-frames", "8", "--quiet"]) == 0
    assert "wrote" in capsys.readouterr().out
    got = _bag_frames(out)
    assert set(got) == {"/image", "/camera_info", "/tracks", "/support_tracks"}
    assert all(len(v) == 8 for v in got.values())
    for topic, msgs in got.items():
        stamps = [s for _, s, _ in msgs]
        assert stamps == [VIDEO_EPOCH_NS + round(i * 1e8) for i in range(8)], topic
        assert all(t == s for t, s, _ in msgs)                       # log time = stamp
        assert all(m.header.frame_id == "camera_optical_frame" for _, _, m in msgs)
    intr = camera_info_to_intrinsics(got["/camera_info"][0][2])
    assert (intr.width, intr.height) == (W, H)
    assert intr.fx == pytest.approx(fov_intrinsics(W, H, 60.0)[0, 0])
    img = got["/image"][0][2]
    assert img.encoding == "rgb8" and (img.width, img.height) == (W, H)
    seen_first: dict[int, bool] = {}
    motions = []
    prev = None
    for _, _, msg in got["/tracks"]:
        tr = read_tracks(msg)
        assert tr.ids.dtype == np.uint32 and len(np.unique(tr.ids)) == len(tr.ids)
        assert msg.point_step == 16
        for i, v in zip(tr.ids.tolist(), tr.vis.tolist()):
            seen_first.setdefault(i, v)
        if prev is not None:
            common, a, b = np.intersect1d(prev.ids, tr.ids, return_indices=True)
            motions.append(tr.uv[b] - prev.uv[a])
        prev = tr
    assert all(seen_first.values())                                   # every track starts visible
    assert 20 <= len(seen_first) <= 60
    med = np.median(np.concatenate(motions), axis=0)
    assert np.allclose(med, [-2.0, -1.0], atol=0.3)                   # follows the clip's motion
    sup = read_tracks(got["/support_tracks"][0][2])
    assert len(sup.ids) > 40 and (sup.ids >= SUPPORT_ID_BASE).all()


def test_track_grid_resize_and_camera_yaml(tmp_path):
    from seurat_ros.msg_adapters import camera_info_to_intrinsics, read_tracks
    from seurat_ros.cli import main

    video = tmp_path / "clip.mp4"
    _write_video(video, _rgb_clip(6), fps=10.0)
    yml = tmp_path / "cam.yaml"
    yml.write_text(f"image_width: {W}\nimage_height: {H}\ncamera_matrix:\n  rows: 3\n  cols: 3\n"
                   "  data: [100.0, 0.0, 63.5, 0.0, 100.0, 47.5, 0.0, 0.0, 1.0]\n")
    out = tmp_path / "t_dir"
    assert main(["track", str(video), str(out), "--grid", "5", "--resize", "64", "--camera-info", str(yml),
                 "--quiet"]) == 0
    got = _bag_frames(out)
    intr = camera_info_to_intrinsics(got["/camera_info"][0][2])
    assert (intr.width, intr.height) == (64, 48)
    assert intr.fx == pytest.approx(50.0) and intr.cx == pytest.approx(31.5) and intr.cy == pytest.approx(23.5)
    first = read_tracks(got["/tracks"][0][2])
    assert 15 <= len(first.ids) <= 25                                  # a 5x5 grid, flat cells skipped
    assert (first.uv[:, 0] < 64).all() and (first.uv[:, 1] < 48).all()


def test_track_bag_input_keeps_stamps_intrinsics_and_depth(tmp_path):
    import seurat_ros.msg_adapters as ma
    from seurat_ros.bagio import BagWriter
    from seurat_ros.cli import main

    inp = tmp_path / "in.mcap"
    K = np.array([[90.0, 0, 60.0], [0, 95.0, 45.0], [0, 0, 1]])
    stamps = [5_000_000_000 + 33_000_000 * i for i in range(7)]
    f = ma.ROSBAGS
    with BagWriter(inp) as bag:
        for s, rgb in zip(stamps, _rgb_clip(7)):
            hdr = f.header(s, "cam_opt")
            bag.write("/camera_info", ma.make_camera_info(f, hdr, K, W, H), s)
            bag.write("/image", ma.make_image(f, hdr, rgb, "bgr8"), s)
            bag.write("/depth", ma.make_image(f, hdr, np.full((H, W), 2.5, np.float32), "32FC1"), s)
    out = tmp_path / "out.mcap"
    assert main(["track", str(inp), str(out), "--queries", "20", "--max-frames", "5", "--quiet"]) == 0
    got = _bag_frames(out)
    assert set(got) == {"/image", "/camera_info", "/tracks", "/support_tracks", "/depth"}
    for msgs in got.values():
        assert [s for _, s, _ in msgs] == stamps[:5]
        assert all(m.header.frame_id == "cam_opt" for _, _, m in msgs)
    assert np.allclose(ma.camera_info_to_intrinsics(got["/camera_info"][0][2]).K, K)
    assert np.allclose(ma.depth_image_to_metres(got["/depth"][2][2]), 2.5)
    rgb_in = _rgb_clip(7)[0]
    assert np.array_equal(ma.image_to_rgb(got["/image"][0][2]), rgb_in)   # bgr8 in, rgb8 out, same pixels


def test_track_bad_inputs_fail_with_one_line(tmp_path, capsys):
    import seurat_ros.msg_adapters as ma
    from seurat_ros.bagio import BagWriter
    from seurat_ros.cli import main

    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"\x00\x01garbage" * 64)
    nobag = tmp_path / "noimg.mcap"
    f = ma.ROSBAGS
    with BagWriter(nobag) as bag:
        bag.write("/camera_info", ma.make_camera_info(f, f.header(1, "c"), np.eye(3) * 50 + np.diag([0, 0, -49]), 8, 8), 1)
    empty = tmp_path / "empty.mp4"
    empty.write_bytes(b"")
    video = tmp_path / "ok.mp4"
    _write_video(video, _rgb_clip(3))
    cases = [
        [str(tmp_path / "missing.mp4")],
        [str(junk)],
        [str(empty)],
        [str(nobag)],
        [str(video), "--max-frames", "0"],
        [str(video), "--fov", "200"],
        [str(video), "--queries", "0"],
        [str(video), "--camera-info", str(tmp_path / "nope.yaml")],
    ]
    for extra in cases:
        out = tmp_path / "o.mcap"
        rc = main(["track", extra[0], str(out), *extra[1:], "--quiet"])
        err = capsys.readouterr().err.strip()
        assert rc == 1, extra
        assert err.startswith("seurat track: error: ") and "\n" not in err, (extra, err)
        assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["junk.mp4", "noimg.mcap", "empty.mp4", "ok.mp4"])
