"""seurat_ros.bagio: atomic MCAP writer, reader with count check and mcap fallback, clear errors."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import IndexType, Writer
from mcap_ros2.reader import read_ros2_messages

import seurat_ros.msg_adapters as ma
from seurat_ros.bagio import BagWriter, open_bag
from seurat_ros.errors import SeuratError

F = ma.ROSBAGS
K = np.array([[100.0, 0, 31.5], [0, 101.0, 23.5], [0, 0, 1]])


def _frames(n=6, seed=0):
    """(stamp, {topic: msg}) of a small synthetic stream."""
    rng = np.random.default_rng(seed)
    out = []
    for t in range(n):
        stamp = 1_700_000_000_000_000_000 + t * 33_333_333
        h = F.header(stamp, "camera_optical_frame")
        k = int(rng.integers(1, 6))
        out.append((stamp, {
            "/camera_info": ma.make_camera_info(F, h, K, 64, 48),
            "/tracks": ma.make_tracks_cloud(F, h, rng.permutation(10)[:k], rng.uniform(0, 60, (k, 2)),
                                            rng.integers(0, 2, k).astype(bool)),
            "/image": ma.make_image(F, h, rng.integers(0, 256, (48, 64, 3), dtype=np.uint8), "rgb8"),
            "/depth": ma.make_image(F, h, rng.uniform(1, 5, (48, 64)).astype(np.float32), "32FC1"),
        }))
    return out


TYPES = {"/camera_info": "sensor_msgs/msg/CameraInfo", "/tracks": "sensor_msgs/msg/PointCloud2",
         "/image": "sensor_msgs/msg/Image", "/depth": "sensor_msgs/msg/Image"}


def _write(out: Path, frames) -> None:
    with BagWriter(out) as w:
        for topic, msgtype in TYPES.items():
            w.add_topic(topic, msgtype)
        for stamp, msgs in frames:
            for topic, msg in msgs.items():
                w.write(topic, msg, stamp)


def _mcap_file(out: Path) -> Path:
    return next(out.glob("*.mcap")) if out.is_dir() else out


def _same(a, b) -> None:
    """Compare two messages of any flavour through the adapters (what the pipeline reads)."""
    assert ma.stamp_to_ns(a.header.stamp) == ma.stamp_to_ns(b.header.stamp)
    assert a.header.frame_id == b.header.frame_id
    if hasattr(a, "point_step"):
        for x, y in zip(ma.read_tracks(a), ma.read_tracks(b)):
            np.testing.assert_array_equal(x, y)
    elif hasattr(a, "encoding"):
        assert a.encoding == b.encoding
        np.testing.assert_array_equal(ma.image_to_array(a), ma.image_to_array(b))
    else:
        assert ma.camera_info_to_intrinsics(a) == ma.camera_info_to_intrinsics(b)


@pytest.mark.parametrize("name", ["bag", "single.mcap"])
def test_write_and_read_back_with_rosbags_and_mcap(tmp_path, name):
    frames = _frames()
    out = tmp_path / name
    _write(out, frames)
    assert out.is_dir() == (name == "bag")
    if out.is_dir():
        assert (out / "metadata.yaml").is_file()
    assert [p.name for p in tmp_path.iterdir()] == [name]  # no temporary left behind
    expected = [(topic, stamp, msg) for stamp, msgs in frames for topic, msg in msgs.items()]

    with open_bag(out) as bag:
        assert bag.topics == {t: (m, len(frames)) for t, m in TYPES.items()}
        bag.require(TYPES)
        got = list(bag.messages())
    assert [(t, s) for t, s, _ in got] == [(t, s) for t, s, _ in expected]
    for (_, _, a), (_, _, b) in zip(got, expected):
        _same(a, b)

    indep = list(read_ros2_messages(str(_mcap_file(out))))
    assert [(m.channel.topic, m.log_time_ns) for m in indep] == [(t, s) for t, s, _ in expected]
    assert {m.channel.topic: m.schema.name for m in indep} == TYPES
    for m, (_, _, b) in zip(indep, expected):
        _same(m.ros_msg, b)

    with open_bag(out) as bag:  # topic selection
        sel = list(bag.messages(["/tracks"]))
    assert [s for _, s, _ in sel] == [s for s, _ in frames] and {t for t, _, _ in sel} == {"/tracks"}


def test_metadata_yaml_path_is_accepted(tmp_path):
    _write(tmp_path / "bag", _frames(2))
    with open_bag(tmp_path / "bag" / "metadata.yaml") as bag:
        assert len(list(bag.messages())) == 8


def test_fallback_when_rosbags_yields_nothing(tmp_path):
    """MCAP chunks without message indexes: rosbags' directory reader returns no message."""
    frames = _frames(4)
    _write(tmp_path / "bag", frames)
    mfile = _mcap_file(tmp_path / "bag")
    data = mfile.read_bytes()
    with open(mfile, "wb") as fh, open(tmp_path / "orig.mcap", "wb") as orig:
        orig.write(data)
        orig.flush()
        reader = make_reader(open(tmp_path / "orig.mcap", "rb"))
        w = Writer(fh, index_types=IndexType.CHUNK)
        w.start(profile="ros2", library="older-rosbag2")
        sids, cids = {}, {}
        for schema, ch, msg in reader.iter_messages(log_time_order=False):
            sids.setdefault(schema.id, w.register_schema(schema.name, schema.encoding, schema.data))
            if ch.id not in cids:
                cids[ch.id] = w.register_channel(ch.topic, ch.message_encoding, sids[schema.id], ch.metadata)
            w.add_message(cids[ch.id], msg.log_time, msg.data, msg.publish_time, msg.sequence)
        w.finish()
    from rosbags.rosbag2 import Reader

    with Reader(tmp_path / "bag") as rr:  # the library behaviour this fallback exists for
        assert rr.message_count == 16 and sum(1 for _ in rr.messages()) == 0
    with open_bag(tmp_path / "bag") as bag:
        got = list(bag.messages())
        assert bag.used_fallback
    assert len(got) == 16
    for (topic, stamp, msg), (exp_topic, exp_stamp, exp) in zip(
            got, [(t, s, m) for s, ms in frames for t, m in ms.items()]):
        assert (topic, stamp) == (exp_topic, exp_stamp)
        _same(msg, exp)


@pytest.mark.parametrize("name", ["bag", "single.mcap"])
@pytest.mark.parametrize("keep", [0.5, 0.97])
def test_truncated_bag_is_a_clear_error(tmp_path, name, keep):
    out = tmp_path / name
    _write(out, _frames(4))
    mfile = _mcap_file(out)
    data = mfile.read_bytes()
    mfile.write_bytes(data[: int(len(data) * keep)])
    with pytest.raises(SeuratError, match="truncated or corrupt") as info:
        with open_bag(out) as bag:
            list(bag.messages())
    assert "\n" not in str(info.value)


def test_non_bag_inputs(tmp_path):
    txt = tmp_path / "notes.txt"
    txt.write_text("hello\n")
    with pytest.raises(SeuratError, match="not an MCAP file"):
        open_bag(txt)
    fake = tmp_path / "fake.mcap"
    fake.write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 20)
    with pytest.raises(SeuratError, match="truncated or corrupt"):
        open_bag(fake)
    (tmp_path / "dir").mkdir()
    with pytest.raises(SeuratError, match="no metadata.yaml"):
        open_bag(tmp_path / "dir")
    with pytest.raises(SeuratError, match="no such file"):
        open_bag(tmp_path / "missing")
    bad = tmp_path / "badmeta"
    bad.mkdir()
    (bad / "metadata.yaml").write_text("rosbag2_bagfile_information: {version: 8}\n")
    with pytest.raises(SeuratError, match="badmeta"):
        open_bag(bad)


def test_require_names_missing_topic(tmp_path):
    _write(tmp_path / "bag", _frames(2))
    with open_bag(tmp_path / "bag") as bag:
        with pytest.raises(SeuratError, match="missing topic /support_tracks"):
            bag.require(["/tracks", "/support_tracks"])


def test_unwritable_out(tmp_path):
    afile = tmp_path / "afile"
    afile.write_text("x")
    for out in (afile / "bag", afile / "deeper" / "bag.mcap", Path("/proc/seurat_no_such/bag")):
        with pytest.raises(SeuratError, match="cannot write"):
            with BagWriter(out):
                pass
    # an existing folder that is not a bag is never replaced
    keep = tmp_path / "precious"
    keep.mkdir()
    (keep / "thesis.tex").write_text("x")
    with pytest.raises(SeuratError, match="not a bag directory"):
        with BagWriter(keep):
            pass
    assert (keep / "thesis.tex").exists()


def test_no_half_written_out_after_exception(tmp_path):
    out = tmp_path / "bag"
    frames = _frames(3)
    with pytest.raises(RuntimeError):
        with BagWriter(out) as w:
            w.write("/tracks", frames[0][1]["/tracks"], frames[0][0])
            raise RuntimeError("boom mid-write")
    assert list(tmp_path.iterdir()) == []
    # an existing bag stays intact when its replacement fails
    _write(out, frames)
    with pytest.raises(RuntimeError):
        with BagWriter(out) as w:
            w.write("/tracks", frames[0][1]["/tracks"], frames[0][0])
            raise RuntimeError("boom")
    with open_bag(out) as bag:
        assert len(list(bag.messages())) == 12
    assert [p.name for p in tmp_path.iterdir()] == ["bag"]
    # and is replaced on success
    _write(out, frames[:1])
    with open_bag(out) as bag:
        assert len(list(bag.messages())) == 4


def test_unknown_type_and_bad_time(tmp_path):
    with pytest.raises(SeuratError, match="unknown message type foo_msgs/msg/Bar"):
        with BagWriter(tmp_path / "bag") as w:
            w.add_topic("/x", "foo_msgs/msg/Bar")
    with pytest.raises(SeuratError, match="out of range"):
        with BagWriter(tmp_path / "bag") as w:
            w.write("/tracks", _frames(1)[0][1]["/tracks"], -5)
    assert list(tmp_path.iterdir()) == []


def test_unserialisable_message_is_a_clear_error(tmp_path):
    frames = _frames(1)
    msg = frames[0][1]["/tracks"]
    msg.point_step = -1
    with pytest.raises(SeuratError, match="cannot serialise"):
        with BagWriter(tmp_path / "bag") as w:
            w.write("/tracks", msg, 0)
    assert not (tmp_path / "bag").exists()
    shutil.rmtree(tmp_path, ignore_errors=True)
