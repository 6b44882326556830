"""msg_adapters: PointCloud2 / Image / CameraInfo <-> numpy on rosbags and rclpy messages.

Property-based round trips (random layouts, padding, encodings) go through real CDR serialisation
(rosbags typestore and rclpy.serialization, crossing the two), and malformed input must raise
MessageError naming the problem.
"""
from __future__ import annotations

import copy
import os

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import seurat_ros.msg_adapters as ma
from seurat_ros.msg_adapters import MessageError

rclpy_ser = pytest.importorskip("rclpy.serialization")
sensor_msgs = pytest.importorskip("sensor_msgs.msg")

RCLPY = ma.rclpy_factory()
TS = ma.ROSBAGS.typestore
FLAVOURS = ("rosbags", "rclpy")
#: more examples for a deeper run: SEURAT_HYPOTHESIS_EXAMPLES=600 pytest test/test_msg_adapters.py
SETTINGS = settings(max_examples=int(os.environ.get("SEURAT_HYPOTHESIS_EXAMPLES", "40")), deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _factory(flavour: str):
    return ma.ROSBAGS if flavour == "rosbags" else RCLPY


def _through_cdr(msg, flavour: str, msgtype: str):
    """Serialise with one flavour and deserialise with the other one, as a real bag or DDS link would."""
    if flavour == "rosbags":
        raw = TS.serialize_cdr(msg, f"sensor_msgs/msg/{msgtype}")
        return rclpy_ser.deserialize_message(bytes(raw), getattr(sensor_msgs, msgtype))
    raw = rclpy_ser.serialize_message(msg)
    return TS.deserialize_cdr(raw, f"sensor_msgs/msg/{msgtype}")


# ------------------------------------------------------------------------------------------ clouds

NUMPY_OF = {dt: np.dtype(ma.DATATYPE_DTYPE[dt]).newbyteorder("=") for dt in ma.DATATYPE_DTYPE}


@st.composite
def random_cloud(draw):
    """A structured array with track fields in a random layout, extra fields and padding."""
    n = draw(st.integers(0, 30))
    uv_type = draw(st.sampled_from([ma.FLOAT32, ma.FLOAT64]))
    vis_type = draw(st.sampled_from([ma.UINT8, ma.INT8, ma.UINT16, ma.INT32, ma.UINT32]))
    id_type = draw(st.sampled_from([ma.UINT32, ma.INT32, ma.UINT16]))
    fields = [("track_id", id_type, 1), ("u", uv_type, 1), ("v", uv_type, 1), ("visible", vis_type, 1)]
    for i in range(draw(st.integers(0, 3))):
        fields.append((f"extra{i}", draw(st.sampled_from(list(ma.DATATYPE_DTYPE))), draw(st.integers(1, 3))))
    order = draw(st.permutations(fields))
    names, formats, offsets, off = [], [], [], 0
    for name, dt, count in order:
        off += draw(st.integers(0, 5))  # padding before the field (unaligned offsets included)
        base = NUMPY_OF[dt]
        names.append(name)
        formats.append(base if count == 1 else np.dtype((base, (count,))))
        offsets.append(off)
        off += base.itemsize * count
    itemsize = off + draw(st.integers(0, 7))
    rec = np.zeros(n, dtype=np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": itemsize}))
    rng = np.random.default_rng(draw(st.integers(0, 2**31)))
    ids = rng.permutation(min(np.iinfo(NUMPY_OF[id_type]).max, 10_000))[:n]
    rec["track_id"] = ids
    rec["u"] = rng.uniform(-10, 700, n)
    rec["v"] = rng.uniform(-10, 500, n)
    rec["visible"] = rng.integers(0, 2, n) * rng.integers(1, 100, n)
    for name, dt, count in order:
        if name.startswith("extra"):
            info = np.finfo if NUMPY_OF[dt].kind == "f" else np.iinfo
            lo, hi = max(info(NUMPY_OF[dt]).min, -1000), min(info(NUMPY_OF[dt]).max, 1000)
            rec[name] = rng.integers(lo, hi + 1, (n, count) if count > 1 else n)
    return rec


@pytest.mark.parametrize("flavour", FLAVOURS)
@SETTINGS
@given(rec=random_cloud())
def test_cloud_round_trip(flavour, rec):
    f = _factory(flavour)
    msg = ma.make_cloud(f, f.header(123_456_789_012, "cam"), rec)
    assert msg.point_step == rec.dtype.itemsize and msg.width == rec.shape[0] and msg.height == 1
    for m in (msg, _through_cdr(msg, flavour, "PointCloud2")):
        tr = ma.read_tracks(m)
        assert tr.ids.dtype == np.uint32 and tr.uv.dtype == np.float32 and tr.vis.dtype == bool
        assert tr.uv.shape == (rec.shape[0], 2)
        np.testing.assert_array_equal(tr.ids, rec["track_id"].astype(np.uint32))
        np.testing.assert_array_equal(tr.uv[:, 0], rec["u"].astype(np.float32))
        np.testing.assert_array_equal(tr.uv[:, 1], rec["v"].astype(np.float32))
        np.testing.assert_array_equal(tr.vis, rec["visible"] != 0)
        arr = ma.cloud_to_array(m)
        assert arr.dtype.names == rec.dtype.names
        for name in rec.dtype.names:
            assert arr.dtype[name] == rec.dtype[name]
            np.testing.assert_array_equal(arr[name], rec[name])


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_contract_writer_layouts(flavour):
    f = _factory(flavour)
    h = f.header(5, "camera_optical_frame")
    ids = np.array([7, 2, 9], dtype=np.uint32)
    uv = np.array([[1.5, 2.5], [3, 4], [5, 6]], dtype=np.float64)
    vis = np.array([True, False, True])
    tracks = ma.make_tracks_cloud(f, h, ids, uv, vis)
    layout = [(p.name, p.offset, p.datatype, p.count) for p in tracks.fields]
    assert layout == [("track_id", 0, 6, 1), ("u", 4, 7, 1), ("v", 8, 7, 1), ("visible", 12, 2, 1)]
    assert tracks.point_step == 16 and tracks.row_step == 48 and not tracks.is_bigendian and tracks.height == 1
    ratio = ma.make_ratio_cloud(f, h, ids, uv, np.array([1.0, 0.5, 2.0]), vis)
    assert {p.name: p.datatype for p in ratio.fields} == {"track_id": 6, "u": 7, "v": 7, "ratio": 7, "visible": 2}
    np.testing.assert_array_equal(ma.cloud_to_array(ratio)["ratio"], np.float32([1.0, 0.5, 2.0]))
    pts = ma.make_points_cloud(f, h, ids, np.arange(9.0).reshape(3, 3), vis)
    arr = ma.cloud_to_array(pts, ["x", "y", "z", "track_id", "visible"])
    assert {p.name: p.datatype for p in pts.fields} == {"x": 7, "y": 7, "z": 7, "track_id": 6, "visible": 2}
    np.testing.assert_array_equal(np.stack([arr["x"], arr["y"], arr["z"]], 1), np.arange(9.0).reshape(3, 3))
    np.testing.assert_array_equal(arr["visible"], [1, 0, 1])


def test_make_cloud_from_dict_packs_fields():
    f = ma.ROSBAGS
    msg = ma.make_cloud(f, f.header(0, "c"), {"a": np.arange(4, dtype=np.int16), "b": np.ones((4, 2)),
                                              "flag": np.array([True, False, True, True])})
    assert [(p.name, p.offset, p.datatype, p.count) for p in msg.fields] == [
        ("a", 0, ma.INT16, 1), ("b", 2, ma.FLOAT64, 2), ("flag", 18, ma.UINT8, 1)]
    arr = ma.cloud_to_array(msg)
    assert arr["b"].shape == (4, 2) and arr["flag"].tolist() == [1, 0, 1, 1]
    with pytest.raises(MessageError, match="no PointField datatype"):
        ma.make_cloud(f, f.header(0, "c"), {"a": np.arange(3, dtype=np.int64)})


def test_cloud_with_padded_rows():
    f = ma.ROSBAGS
    rec = np.zeros(6, dtype=[("track_id", "<u4"), ("u", "<f4"), ("v", "<f4"), ("visible", "u1")])
    rec["track_id"] = np.arange(6)
    rec["u"] = np.arange(6) * 2.0
    msg = ma.make_cloud(f, f.header(0, "c"), rec)
    raw = np.asarray(msg.data).reshape(2, 3 * 13)
    padded = np.zeros((2, 3 * 13 + 5), np.uint8)
    padded[:, : 3 * 13] = raw
    m2 = copy.copy(msg)
    m2.height, m2.width, m2.row_step, m2.data = 2, 3, 3 * 13 + 5, padded.reshape(-1)
    np.testing.assert_array_equal(ma.read_tracks(m2).uv[:, 0], np.arange(6) * 2.0)


def _tracks_msg(n=4):
    f = ma.ROSBAGS
    return ma.make_tracks_cloud(f, f.header(0, "c"), np.arange(n), np.zeros((n, 2)), np.ones(n, bool))


def _field(name, offset, datatype, count=1):
    return ma.ROSBAGS.point_field(name, offset, datatype, count)


def test_cloud_short_data_is_named():
    msg = _tracks_msg(4)
    msg.data = msg.data[:40]
    with pytest.raises(MessageError, match="data has 40 bytes, width\\*height\\*point_step needs 64"):
        ma.read_tracks(msg)


def test_cloud_offset_past_point_step():
    msg = _tracks_msg(2)
    msg.fields = [*msg.fields[:3], _field("visible", 16, ma.UINT8)]
    with pytest.raises(MessageError, match="'visible' at offset 16 .* past point_step 16"):
        ma.read_tracks(msg)
    msg = _tracks_msg(2)
    msg.fields = [msg.fields[0], _field("u", 12, ma.FLOAT64), *msg.fields[2:]]
    with pytest.raises(MessageError, match="'u' at offset 12 with 8 bytes ends past point_step 16"):
        ma.read_tracks(msg)


def test_cloud_missing_field_and_wrong_types():
    msg = _tracks_msg(2)
    msg.fields = msg.fields[:3]
    with pytest.raises(MessageError, match="missing field 'visible'"):
        ma.read_tracks(msg)
    msg = _tracks_msg(2)
    msg.fields = [_field("track_id", 0, ma.FLOAT32), *msg.fields[1:]]
    with pytest.raises(MessageError, match="'track_id' has type FLOAT32"):
        ma.read_tracks(msg)
    msg = _tracks_msg(2)
    msg.fields = [*msg.fields[:1], _field("u", 4, ma.UINT32), *msg.fields[2:]]
    with pytest.raises(MessageError, match="'u' has type UINT32, expected FLOAT32 or FLOAT64"):
        ma.read_tracks(msg)
    msg = _tracks_msg(2)
    msg.fields = [*msg.fields[:3], _field("visible", 12, 42)]
    with pytest.raises(MessageError, match="unknown datatype 42"):
        ma.read_tracks(msg)
    msg = _tracks_msg(2)
    msg.fields = [*msg.fields, _field("u", 12, ma.UINT8)]
    with pytest.raises(MessageError, match="'u' is declared twice"):
        ma.read_tracks(msg)


def test_cloud_big_endian_and_caps_rejected():
    msg = _tracks_msg(3)
    msg.is_bigendian = True
    with pytest.raises(MessageError, match="is_bigendian"):
        ma.read_tracks(msg)
    msg = _tracks_msg(3)
    with pytest.raises(MessageError, match="3 points .* exceed the limit of 2"):
        ma.read_tracks(msg, max_points=2)
    # an absurd claimed size fails on the byte check, before anything is allocated
    msg = _tracks_msg(3)
    msg.width, msg.height, msg.row_step = 2**20, 2**10, 2**24
    with pytest.raises(MessageError, match="needs"):
        ma.read_tracks(msg)
    msg = _tracks_msg(3)
    msg.data = np.concatenate([msg.data[:16], msg.data[:16], msg.data[32:]])
    with pytest.raises(MessageError, match="track_id 0 appears more than once"):
        ma.read_tracks(msg)


def test_cloud_count_above_one():
    msg = _tracks_msg(2)
    msg.fields = [msg.fields[0], _field("u", 4, ma.FLOAT32, 2), *msg.fields[2:]]
    arr = ma.cloud_to_array(msg, ["u"])
    assert arr["u"].shape == (2, 2)  # a (count,) sub-array per point
    with pytest.raises(MessageError, match="'u' has type FLOAT32\\[2\\], expected FLOAT32 or FLOAT64"):
        ma.read_tracks(msg)


def test_cloud_count_zero_rejected():
    msg = _tracks_msg(2)
    msg.fields = [*msg.fields[:3], _field("visible", 12, ma.UINT8, 0)]
    with pytest.raises(MessageError, match="'visible' has count 0"):
        ma.read_tracks(msg)


# ------------------------------------------------------------------------------------------ images

@st.composite
def random_image(draw):
    enc = draw(st.sampled_from(list(ma.ENCODINGS)))
    h, w = draw(st.integers(0, 9)), draw(st.integers(0, 9))
    rng = np.random.default_rng(draw(st.integers(0, 2**31)))
    if enc in ("rgb8", "bgr8"):
        a = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    elif enc == "mono8":
        a = rng.integers(0, 256, (h, w), dtype=np.uint8)
    elif enc == "16UC1":
        a = rng.integers(0, 65536, (h, w), dtype=np.uint16)
    else:
        a = rng.uniform(0.1, 80, (h, w)).astype(np.float32)
    channels, dt = ma.ENCODINGS[enc]
    pad = draw(st.integers(0, 9))
    return enc, a, w * channels * dt.itemsize + pad


@pytest.mark.parametrize("flavour", FLAVOURS)
@SETTINGS
@given(img=random_image())
def test_image_round_trip(flavour, img):
    enc, a, step = img
    f = _factory(flavour)
    msg = ma.make_image(f, f.header(1, "cam"), a, enc, step=step)
    assert msg.step == step and msg.encoding == enc
    for m in (msg, _through_cdr(msg, flavour, "Image")):
        out = ma.image_to_array(m)
        assert out.dtype == a.dtype and out.shape == a.shape
        np.testing.assert_array_equal(out, a)
        if enc in ma.COLOR_ENCODINGS:
            rgb = ma.image_to_rgb(m)
            assert rgb.shape == a.shape[:2] + (3,)
            np.testing.assert_array_equal(rgb, a if a.ndim == 3 else np.repeat(a[..., None], 3, 2))
        else:
            d = ma.depth_image_to_metres(m)
            assert d.dtype == np.float32
            expect = a.astype(np.float32) / np.float32(1000.0 if enc == "16UC1" else 1.0)
            if enc == "16UC1":
                expect[a == 0] = np.nan
            np.testing.assert_array_equal(d, expect)


def test_bgr8_is_stored_reversed_and_read_as_rgb():
    f = ma.ROSBAGS
    rgb = np.array([[[10, 20, 30]]], dtype=np.uint8)
    msg = ma.make_image(f, f.header(0, "c"), rgb, "bgr8")
    assert list(msg.data) == [30, 20, 10]
    np.testing.assert_array_equal(ma.image_to_array(msg), rgb)
    assert ma.image_to_gray(msg)[0, 0] == round(0.299 * 10 + 0.587 * 20 + 0.114 * 30)


def test_gray_is_itu601_luma_whatever_the_channel_order():
    f = ma.ROSBAGS
    rgb = np.random.default_rng(3).integers(0, 256, (17, 23, 3), dtype=np.uint8)
    expect = rgb[..., 0] * 0.299 + rgb[..., 1] * 0.587 + rgb[..., 2] * 0.114
    g_rgb = ma.image_to_gray(ma.make_image(f, f.header(0, "c"), rgb, "rgb8"))
    g_bgr = ma.image_to_gray(ma.make_image(f, f.header(0, "c"), rgb, "bgr8"))
    assert g_rgb.shape == (17, 23) and g_rgb.dtype == np.uint8
    np.testing.assert_array_equal(g_rgb, g_bgr)
    assert np.abs(g_rgb - expect).max() <= 0.51 + 1e-9           # rounded to the nearest grey level
    mono = ma.make_image(f, f.header(0, "c"), rgb[..., 1], "mono8")
    g = ma.image_to_gray(mono)
    np.testing.assert_array_equal(g, rgb[..., 1])
    g[0, 0] ^= 1                                                   # an owned copy, not the message's bytes
    np.testing.assert_array_equal(ma.image_to_gray(mono), rgb[..., 1])


@pytest.mark.parametrize("enc,values", [("16UC1", np.array([[0, 1500], [65535, 7]], np.uint16)),
                                        ("32FC1", np.array([[1.25, np.nan], [np.inf, -1.0]], np.float32))])
def test_big_endian_depth_is_swapped(enc, values):
    f = ma.ROSBAGS
    msg = ma.make_image(f, f.header(0, "c"), values, enc)
    msg.is_bigendian = 1
    msg.data = values.astype(values.dtype.newbyteorder(">")).view(np.uint8).reshape(-1)
    np.testing.assert_array_equal(ma.image_to_array(msg), values)
    d = ma.depth_image_to_metres(msg)
    if enc == "16UC1":
        np.testing.assert_array_equal(d, np.float32([[np.nan, 1.5], [65.535, 0.007]]))
    else:  # NaN, Inf and negative are invalid
        np.testing.assert_array_equal(d, np.float32([[1.25, np.nan], [np.nan, np.nan]]))


def test_image_malformed():
    f = ma.ROSBAGS
    msg = ma.make_image(f, f.header(0, "c"), np.zeros((4, 5, 3), np.uint8), "rgb8")
    bad = copy.copy(msg)
    bad.encoding = "yuv422"
    with pytest.raises(MessageError, match="unsupported encoding 'yuv422'"):
        ma.image_to_array(bad)
    bad = copy.copy(msg)
    bad.data = msg.data[:50]
    with pytest.raises(MessageError, match="data has 50 bytes, step\\*height needs 60"):
        ma.image_to_array(bad)
    bad = copy.copy(msg)
    bad.step = 14
    with pytest.raises(MessageError, match="step 14 is less than"):
        ma.image_to_array(bad)
    with pytest.raises(MessageError, match="not a depth image"):
        ma.depth_image_to_metres(msg)
    depth = ma.make_image(f, f.header(0, "c"), np.ones((2, 2), np.float32), "32FC1")
    with pytest.raises(MessageError, match="not a colour image"):
        ma.image_to_rgb(depth)
    with pytest.raises(MessageError, match="exceed the limit"):
        ma.image_to_array(msg, max_pixels=10)
    with pytest.raises(MessageError, match="shape \\(H, W, 3\\)"):
        ma.make_image(f, f.header(0, "c"), np.zeros((4, 5)), "rgb8")
    with pytest.raises(MessageError, match="unsupported encoding"):
        ma.make_image(f, f.header(0, "c"), np.zeros((4, 5)), "64FC1")


# ------------------------------------------------------------------------------------ camera, time

@pytest.mark.parametrize("flavour", FLAVOURS)
def test_camera_info_round_trip_and_p_fallback(flavour):
    f = _factory(flavour)
    K = np.array([[210.0, 0, 127.5], [0, 205.0, 95.25], [0, 0, 1]])
    msg = ma.make_camera_info(f, f.header(3, "cam"), K, 256, 192)
    for m in (msg, _through_cdr(msg, flavour, "CameraInfo")):
        intr = ma.camera_info_to_intrinsics(m)
        assert (intr.width, intr.height) == (256, 192)
        np.testing.assert_array_equal(intr.K, K)
    assert ma.camera_info_to_intrinsics(msg).source == "p"
    msg.k = np.zeros(9)
    assert ma.camera_info_to_intrinsics(msg) == ma.Intrinsics(210.0, 205.0, 127.5, 95.25, 256, 192, source="p",
                                                              distortion_model="plumb_bob")
    assert ma.camera_info_to_intrinsics(msg, "k").source == "p"  # k all zero: p after all


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_camera_info_p_by_default_k_on_request_or_where_p_is_zero(flavour):
    """CONTRACT §1: rectified images (p) by default; k where p is all zero or intrinsics is k."""
    f = _factory(flavour)
    K = np.array([[210.0, 0, 127.5], [0, 205.0, 95.25], [0, 0, 1]])
    msg = ma.make_camera_info(f, f.header(3, "cam"), K, 256, 192)
    P = np.array([[190.0, 0, 120.0, 0], [0, 188.0, 90.0, 0], [0, 0, 1, 0]])  # a rectified camera differs from K
    msg.p = P.reshape(12)
    msg.d = np.array([-0.28, 0.07, 0.001, -0.0005, 0.0])
    for m in (msg, _through_cdr(msg, flavour, "CameraInfo")):
        intr = ma.camera_info_to_intrinsics(m)
        assert (intr.fx, intr.fy, intr.cx, intr.cy, intr.source) == (190.0, 188.0, 120.0, 90.0, "p")
        assert intr.distortion == pytest.approx((-0.28, 0.07, 0.001, -0.0005, 0.0))
        assert intr.distortion_model == "plumb_bob" and intr.roi is None and intr.binning is None
        intr = ma.camera_info_to_intrinsics(m, "k")
        assert (intr.fx, intr.fy, intr.cx, intr.cy, intr.source) == (210.0, 205.0, 127.5, 95.25, "k")
    msg.p = np.zeros(12)
    assert ma.camera_info_to_intrinsics(msg).source == "k"
    with pytest.raises(ValueError, match="must be one of: p, k"):
        ma.camera_info_to_intrinsics(msg, "q")


def test_camera_info_roi_and_binning_are_reported():
    f = ma.ROSBAGS
    K = np.array([[210.0, 0, 127.5], [0, 205.0, 95.25], [0, 0, 1]])
    msg = ma.make_camera_info(f, f.header(3, "cam"), K, 256, 192)
    intr = ma.camera_info_to_intrinsics(msg)
    assert intr.roi is None and intr.binning is None and intr.distortion == ()
    full = copy.copy(msg)
    full.roi = type(msg.roi)(x_offset=0, y_offset=0, height=192, width=256, do_rectify=False)
    assert ma.camera_info_to_intrinsics(full).roi is None        # the whole image is no ROI
    part = copy.copy(msg)
    part.roi = type(msg.roi)(x_offset=10, y_offset=20, height=100, width=120, do_rectify=True)
    part.binning_x, part.binning_y = 2, 1
    intr = ma.camera_info_to_intrinsics(part)
    assert intr.roi == (10, 20, 120, 100) and intr.binning == (2, 1)


def test_camera_info_invalid():
    f = ma.ROSBAGS
    K = np.array([[210.0, 0, 127.5], [0, 205.0, 95.25], [0, 0, 1]])
    msg = ma.make_camera_info(f, f.header(3, "cam"), K, 256, 192)
    bad = copy.copy(msg)
    bad.k, bad.p = np.zeros(9), np.zeros(12)
    with pytest.raises(MessageError, match="all zero"):
        ma.camera_info_to_intrinsics(bad)
    bad = copy.copy(msg)
    bad.p = np.where(np.arange(12) == 2, np.nan, bad.p)
    with pytest.raises(MessageError, match="p has non-finite"):
        ma.camera_info_to_intrinsics(bad)
    bad = copy.copy(msg)
    bad.k = np.where(np.arange(9) == 2, np.nan, K.reshape(9))
    with pytest.raises(MessageError, match="k has non-finite"):
        ma.camera_info_to_intrinsics(bad, "k")
    bad = copy.copy(msg)
    bad.width = 0
    with pytest.raises(MessageError, match="empty"):
        ma.camera_info_to_intrinsics(bad)
    bad = copy.copy(msg)
    bad.k = -K.reshape(9)
    with pytest.raises(MessageError, match="in k must be positive"):
        ma.camera_info_to_intrinsics(bad, "k")
    bad.p = -bad.p
    with pytest.raises(MessageError, match="in p must be positive"):
        ma.camera_info_to_intrinsics(bad)


@pytest.mark.parametrize("flavour", FLAVOURS)
@given(ns=st.integers(0, 2**31 * 10**9 - 1))
@settings(max_examples=50, deadline=None)
def test_stamps(flavour, ns):
    f = _factory(flavour)
    assert ma.stamp_to_ns(ma.ns_to_stamp(f, ns)) == ns
    assert ma.stamp_to_ns(f.header(ns, "x").stamp) == ns


def test_stamp_out_of_range():
    with pytest.raises(MessageError, match="does not fit"):
        ma.ns_to_stamp(ma.ROSBAGS, 2**31 * 10**9)


def test_import_needs_numpy_only():
    import subprocess
    import sys

    code = ("import sys, seurat_ros.msg_adapters; bad = [m for m in sys.modules if m.split('.')[0] in "
            "('rclpy', 'rosbags', 'sensor_msgs', 'torch')]; print(bad); sys.exit(bool(bad))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr


# ------------------------------------------------------------------ fuzz: MessageError, never a crash

_sizes = st.one_of(st.integers(0, 40), st.integers(0, 2**32 - 1))


@SETTINGS
@given(width=_sizes, height=st.integers(0, 4), point_step=_sizes, row_step=_sizes, keep=st.integers(0, 200),
       offset=st.integers(0, 40), datatype=st.integers(0, 9), count=st.integers(0, 3), big=st.booleans())
def test_cloud_fuzz_raises_only_message_error(width, height, point_step, row_step, keep, offset, datatype, count, big):
    msg = _tracks_msg(6)
    msg.width, msg.height, msg.point_step, msg.row_step = width, height, point_step, row_step
    msg.is_bigendian = big and keep % 7 == 0
    msg.data = msg.data[:keep]
    msg.fields = [*msg.fields[:2], _field("v", offset, datatype, count), msg.fields[3]]
    try:
        tr = ma.read_tracks(msg, max_points=10_000)
    except MessageError as exc:
        assert str(exc).startswith("PointCloud2: ") and "\n" not in str(exc)
        return
    assert tr.ids.shape == (width * height,) and tr.uv.shape == (width * height, 2)


@SETTINGS
@given(enc=st.sampled_from([*ma.ENCODINGS, "rgba8", ""]), width=_sizes, height=st.integers(0, 5), step=_sizes,
       keep=st.integers(0, 400), big=st.booleans())
def test_image_fuzz_raises_only_message_error(enc, width, height, step, keep, big):
    f = ma.ROSBAGS
    msg = ma.make_image(f, f.header(0, "c"), np.zeros((5, 6, 3), np.uint8), "rgb8")
    msg.encoding, msg.width, msg.height, msg.step, msg.is_bigendian = enc, width, height, step, int(big)
    msg.data = msg.data[:keep]
    for fn in (ma.image_to_array, ma.image_to_rgb, ma.image_to_gray, ma.depth_image_to_metres):
        try:
            out = fn(msg, max_pixels=100_000)
        except MessageError as exc:
            assert str(exc).startswith("Image: ") and "\n" not in str(exc)
            continue
        assert out.shape[:2] == (height, width)


@pytest.mark.parametrize("enc", ["rgb8", "bgr8", "mono8"])
@pytest.mark.parametrize("shape", [(0, 0), (0, 4), (3, 0)])
def test_empty_colour_image_to_gray(enc, shape):
    """A zero-size image converts to an empty grey image (OpenCV refuses it: that crashed the node)."""
    f = ma.ROSBAGS
    h, w = shape
    msg = ma.make_image(f, f.header(0, "c"), np.zeros((h, w) if enc == "mono8" else (h, w, 3), np.uint8), enc)
    g = ma.image_to_gray(msg)
    assert g.shape == (h, w) and g.dtype == np.uint8


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_is_dense_exactly_when_every_point_is_finite(flavour):
    f = _factory(flavour)
    h = f.header(0, "c")
    ids = np.arange(3, dtype=np.uint32)
    vis = np.ones(3, bool)
    xyz = np.ones((3, 3), np.float32)
    assert ma.make_points_cloud(f, h, ids, xyz, vis).is_dense
    for bad in (np.nan, np.inf):
        x = xyz.copy()
        x[1, 2] = bad
        assert not ma.make_points_cloud(f, h, ids, x, vis).is_dense
    ratio = np.array([1.0, np.nan, 2.0], np.float32)
    assert not ma.make_ratio_cloud(f, h, ids, np.zeros((3, 2)), ratio, vis).is_dense
    assert ma.make_tracks_cloud(f, h, ids, np.zeros((3, 2)), vis).is_dense
    assert ma.make_points_cloud(f, h, ids[:0], xyz[:0], vis[:0]).is_dense      # no point: none invalid
    assert not ma.make_cloud(f, h, {"x": np.array([1.0, np.nan])}, is_dense=False).is_dense
