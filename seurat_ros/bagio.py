"""Bag I/O (CONTRACT §2): rosbag2 directories or single `.mcap` files, MCAP storage.

Reading: `open_bag(path)` gives a `BagReader` whose `.messages()` yields rosbags message objects
(`msg_adapters` readers work on them). A rosbag2 directory is read with `rosbags.rosbag2.Reader`;
if that yields no message while metadata.yaml lists some (rosbags skips MCAP chunks without message
indexes, as written by some older rosbag2 versions), the directory's `.mcap` files are read with the
independent `mcap` reader instead, decoded by the same rosbags CDR deserialiser. A single `.mcap`
file is read with `mcap` directly. Any unreadable, truncated or corrupt input raises `BagError` (a `SeuratError`).

Writing: `BagWriter(out)` writes to a temporary sibling and renames it to OUT only on success.
OUT convention: a path ending in `.mcap` becomes a single MCAP file; any other path becomes a
rosbag2 directory (metadata.yaml + one .mcap). Both are readable by `mcap_ros2.reader`.
"""
from __future__ import annotations

import heapq
import os
import shutil
import struct
import tempfile
import zlib
from contextlib import suppress
from pathlib import Path
from typing import Any, Iterable, Iterator, NamedTuple

from seurat_ros.msg_adapters import ROSBAGS
from seurat_ros.errors import BagError, SeuratError

MCAP_MAGIC = b"\x89MCAP0\r\n"

#: rosbag2 metadata version written (8 = rosbag2 of Iron/Jazzy and newer readers)
BAG_VERSION = 8


class TopicInfo(NamedTuple):
    msgtype: str  # e.g. "sensor_msgs/msg/PointCloud2"
    count: int    # messages on the topic


def _typestore() -> Any:
    """A private typestore (ROS 2 Kilted types), so that types registered from one bag stay local."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores(ROSBAGS.store_name))


def _register(typestore: Any, msgtype: str, msgdef: str, encoding: str) -> None:
    """Make `msgtype` known to `typestore`, from the definition stored in the bag when needed."""
    if msgtype in typestore.types:
        return
    from rosbags.typesys import get_types_from_idl, get_types_from_msg

    try:
        types = get_types_from_idl(msgdef) if "idl" in encoding else get_types_from_msg(msgdef, msgtype)
        typestore.register(types)
    except Exception as exc:  # noqa: BLE001 - a broken definition in an untrusted bag
        raise BagError(f"cannot parse the message definition of {msgtype}: {exc}") from None


class _Source:
    """One way of reading a bag: topics and raw (topic, time, msgtype, bytes) in log-time order."""

    topics: dict[str, TopicInfo]

    def raw(self, topics: set[str] | None) -> Iterator[tuple[str, int, str, bytes]]:
        raise NotImplementedError

    def close(self) -> None:
        pass


class _RosbagsSource(_Source):
    def __init__(self, path: Path, typestore: Any) -> None:
        from rosbags.rosbag2 import Reader

        self.reader = Reader(path)
        self.reader.open()
        for c in self.reader.connections:
            _register(typestore, c.msgtype, c.msgdef.data, c.msgdef.format.name.lower())
        self.topics = {}
        for c in self.reader.connections:
            prev = self.topics.get(c.topic)
            self.topics[c.topic] = TopicInfo(c.msgtype, c.msgcount + (prev.count if prev else 0))

    def raw(self, topics):
        conns = [c for c in self.reader.connections if topics is None or c.topic in topics]
        if not conns:
            return
        for conn, t, data in self.reader.messages(connections=conns):
            yield conn.topic, int(t), conn.msgtype, data

    def close(self) -> None:
        self.reader.close()


class _McapSource(_Source):
    """`.mcap` files read with the `mcap` library (seeking reader; a stream scan when no summary)."""

    def __init__(self, files: list[Path], typestore: Any) -> None:
        from mcap.reader import make_reader

        self.files = files
        self.handles = [open(f, "rb") for f in files]  # noqa: SIM115 - closed in close()
        self.readers = [make_reader(h, validate_crcs=True) for h in self.handles]
        counts: dict[str, list] = {}
        for reader in self.readers:
            summary = reader.get_summary()
            if summary is None or summary.statistics is None:
                raise BagError("MCAP file has no summary section (truncated or unfinished recording)")
            header = reader.get_header()
            if header.profile not in ("ros2", ""):
                raise BagError(f"MCAP profile is '{header.profile}', expected 'ros2'")
            per_channel = summary.statistics.channel_message_counts
            for cid, ch in summary.channels.items():
                schema = summary.schemas.get(ch.schema_id)
                if schema is None:
                    raise BagError(f"topic {ch.topic} has no schema")
                if ch.message_encoding != "cdr":
                    raise BagError(f"topic {ch.topic} has message encoding '{ch.message_encoding}', expected cdr")
                _register(typestore, schema.name, schema.data.decode("utf-8", "replace"), schema.encoding)
                entry = counts.setdefault(ch.topic, [schema.name, 0])
                entry[1] += int(per_channel.get(cid, 0))
        self.topics = {t: TopicInfo(m, c) for t, (m, c) in counts.items()}

    def raw(self, topics):
        sel = sorted(topics) if topics is not None else None
        streams = [((int(msg.log_time), i, ch.topic, schema.name, msg.data)
                    for schema, ch, msg in reader.iter_messages(topics=sel, log_time_order=True))
                   for i, reader in enumerate(self.readers)]
        for t, _, topic, msgtype, data in heapq.merge(*streams, key=lambda r: (r[0], r[1])):
            yield topic, t, msgtype, data

    def close(self) -> None:
        for h in self.handles:
            h.close()


def _describe(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return text.rstrip(".")


class BagReader:
    """A bag opened for reading (use `open_bag`). Context manager."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self.typestore = _typestore()
        self._fallback: _Source | None = None
        self._source = self._open()
        self.used_fallback = False

    # -- opening
    def _open(self) -> _Source:
        p = self.path
        if not p.exists():
            raise BagError(f"bag {p}: no such file or directory")
        if p.is_file() and p.name == "metadata.yaml":
            p = self.path = p.parent
        try:
            if p.is_dir():
                if not (p / "metadata.yaml").is_file():
                    raise BagError(f"bag {p}: not a rosbag2 directory (no metadata.yaml)")
                return _RosbagsSource(p, self.typestore)
            with open(p, "rb") as fh:
                magic = fh.read(len(MCAP_MAGIC))
            if magic != MCAP_MAGIC:
                raise BagError(f"bag {p}: not an MCAP file or rosbag2 directory")
            return _McapSource([p], self.typestore)
        except SeuratError as exc:
            if str(exc).startswith(f"bag {p}:"):
                raise
            raise BagError(f"bag {p}: {exc}") from None
        except Exception as exc:  # noqa: BLE001 - library errors on untrusted files become one line
            raise BagError(f"bag {p}: unreadable, truncated or corrupt ({_describe(exc)})") from None

    def _mcap_files(self) -> list[Path]:
        files = sorted(self.path.glob("*.mcap"))
        if not files:
            raise BagError(f"bag {self.path}: metadata.yaml lists messages but the directory has no .mcap file")
        return files

    # -- API
    @property
    def topics(self) -> dict[str, TopicInfo]:
        """topic -> TopicInfo(msgtype, count), from the bag's metadata."""
        return dict(self._source.topics)

    def require(self, topics: Iterable[str]) -> None:
        """Raise BagError naming the first topic that the bag lacks."""
        have = self._source.topics
        for t in topics:
            if t not in have:
                listed = ", ".join(sorted(have)) or "none"
                raise BagError(f"bag {self.path}: missing topic {t} (has: {listed})")

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, Any]]:
        """(topic, log_time_ns, message) in recorded (log time) order; messages are rosbags objects."""
        sel = None if topics is None else set(topics)
        expected = sum(i.count for t, i in self._source.topics.items() if sel is None or t in sel)
        n = 0
        for item in self._iter(self._source, sel):
            n += 1
            yield item
        if n == 0 and expected > 0 and isinstance(self._source, _RosbagsSource):
            # rosbags found no message although metadata.yaml lists some: read the .mcap files directly
            try:
                self._fallback = self._fallback or _McapSource(self._mcap_files(), self.typestore)
            except SeuratError as exc:
                raise BagError(f"bag {self.path}: {exc}") from None
            except Exception as exc:  # noqa: BLE001
                raise BagError(f"bag {self.path}: unreadable, truncated or corrupt ({_describe(exc)})") from None
            self.used_fallback = True
            for item in self._iter(self._fallback, sel):
                n += 1
                yield item
        if n != expected:
            raise BagError(f"bag {self.path}: read {n} messages but the bag's index lists {expected} "
                              "(truncated or corrupt bag)")

    def _iter(self, source: _Source, sel: set[str] | None) -> Iterator[tuple[str, int, Any]]:
        it = source.raw(sel)
        while True:
            try:
                topic, t, msgtype, data = next(it)
            except StopIteration:
                return
            except SeuratError:
                raise
            except Exception as exc:  # noqa: BLE001
                raise BagError(f"bag {self.path}: unreadable, truncated or corrupt ({_describe(exc)})") from None
            try:
                msg = self.typestore.deserialize_cdr(data, msgtype)
            except Exception as exc:  # noqa: BLE001
                raise BagError(f"bag {self.path}: cannot decode a {msgtype} message on {topic} "
                                  f"({_describe(exc)})") from None
            yield topic, t, msg

    def close(self) -> None:
        for s in (self._source, self._fallback):
            if s is not None:
                with suppress(Exception):
                    s.close()

    def __enter__(self) -> BagReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


OP_CHUNK, OP_DATA_END, OP_FOOTER = 0x06, 0x0F, 0x02


def fill_chunk_crcs(path: str | os.PathLike) -> int:
    """Write the CRC-32 of every uncompressed chunk of an MCAP file in place (rosbags writes 0,
    "not computed", so a reader could not notice corrupt payloads). Returns the chunks filled."""
    filled = 0
    with open(path, "r+b") as fh:
        if fh.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise BagError(f"{path}: not an MCAP file")
        pos = len(MCAP_MAGIC)
        while True:
            fh.seek(pos)
            head = fh.read(9)
            if len(head) < 9:
                break
            op, length = head[0], struct.unpack("<Q", head[1:])[0]
            body = pos + 9
            if op == OP_CHUNK:
                fixed = fh.read(28)                                   # start, end, uncompressed size, crc
                usize = struct.unpack("<Q", fixed[16:24])[0]
                clen = struct.unpack("<I", fh.read(4))[0]
                compression = fh.read(clen)
                rlen = struct.unpack("<Q", fh.read(8))[0]
                if compression == b"" and rlen == usize:
                    crc = zlib.crc32(fh.read(rlen))
                    fh.seek(body + 24)
                    fh.write(struct.pack("<I", crc))
                    filled += 1
            elif op in (OP_DATA_END, OP_FOOTER):
                break
            pos = body + length
    return filled


def _is_bag(path: Path, single_file: bool) -> bool:
    """Whether an existing OUT may be replaced: only a bag of the same kind (never an arbitrary folder)."""
    if single_file:
        if not path.is_file():
            return False
        with open(path, "rb") as fh:
            return fh.read(len(MCAP_MAGIC)) == MCAP_MAGIC
    return path.is_dir() and (path / "metadata.yaml").is_file() and all(
        c.name == "metadata.yaml" or c.suffix in (".mcap", ".db3") for c in path.iterdir())


def open_bag(path: str | os.PathLike) -> BagReader:
    """Open a rosbag2 directory (metadata.yaml + .mcap) or a single `.mcap` file for reading."""
    return BagReader(path)


class BagWriter:
    """Atomic rosbag2 / MCAP writer (context manager).

    `out` ending in `.mcap` -> a single MCAP file; otherwise a rosbag2 directory. Everything is
    written under a temporary sibling name and renamed to `out` only when the `with` block ends
    without an exception; on error the temporary is removed and no half-written `out` is left.
    An existing `out` is replaced (only on success) if `overwrite`, else refused up front.
    """

    def __init__(self, out: str | os.PathLike, *, overwrite: bool = True) -> None:
        self.out = Path(out)
        self.single_file = self.out.suffix == ".mcap"
        self.overwrite = overwrite
        self.typestore = ROSBAGS.typestore
        self._writer: Any = None
        self._tmpdir: Path | None = None
        self._conns: dict[str, tuple[Any, str]] = {}
        self.count = 0

    def __enter__(self) -> BagWriter:
        from rosbags.rosbag2 import StoragePlugin, Writer

        parent = self.out.parent if str(self.out.parent) else Path(".")
        if self.out.exists() and not self.overwrite:
            raise BagError(f"output {self.out} already exists")
        if self.out.exists() and not _is_bag(self.out, self.single_file):
            raise BagError(f"output {self.out} exists and is not a {'.mcap file' if self.single_file else 'bag directory'}"
                              "; refusing to replace it")
        if parent.exists() and not parent.is_dir():
            raise BagError(f"cannot write {self.out}: {parent} is not a directory")
        try:
            parent.mkdir(parents=True, exist_ok=True)
            self._tmpdir = Path(tempfile.mkdtemp(prefix=f".{self.out.name}.", suffix=".tmp", dir=parent))
        except OSError as exc:
            raise BagError(f"cannot write {self.out}: {exc.strerror or exc}") from None
        bagdir = self._tmpdir / self.out.stem
        try:
            self._writer = Writer(bagdir, version=BAG_VERSION, storage_plugin=StoragePlugin.MCAP)
            self._writer.open()
        except Exception as exc:  # noqa: BLE001
            self._cleanup()
            raise BagError(f"cannot write {self.out}: {_describe(exc)}") from None
        return self

    def add_topic(self, name: str, msgtype: str) -> None:
        """Declare a topic (e.g. "/tracks", "sensor_msgs/msg/PointCloud2") before writing to it."""
        if name in self._conns:
            if self._conns[name][1] != msgtype:
                raise BagError(f"topic {name} already added with type {self._conns[name][1]}")
            return
        if self._writer is None:
            raise BagError("BagWriter.add_topic outside its with-block")
        if msgtype not in self.typestore.types:
            raise BagError(f"unknown message type {msgtype} for {name}")
        conn = self._writer.add_connection(name, msgtype, typestore=self.typestore)
        self._conns[name] = (conn, msgtype)

    def write(self, topic: str, msg: Any, log_time_ns: int) -> None:
        """Serialise a rosbags message (seurat_ros.msg_adapters.ROSBAGS factory) on `topic` at `log_time_ns`."""
        if self._writer is None:
            raise BagError("BagWriter.write outside its with-block")
        if topic not in self._conns:
            self.add_topic(topic, msg.__msgtype__)
        conn, msgtype = self._conns[topic]
        if not 0 <= int(log_time_ns) < 2**63:
            raise BagError(f"log time {log_time_ns} ns on {topic} is out of range")
        try:
            data = self.typestore.serialize_cdr(msg, msgtype)
        except Exception as exc:  # noqa: BLE001
            raise BagError(f"cannot serialise a {msgtype} message for {topic}: {_describe(exc)}") from None
        self._writer.write(conn, int(log_time_ns), data)
        self.count += 1

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            with suppress(Exception):
                self._writer.close()
            self._cleanup()
            return
        try:
            self._writer.close()
            bagdir = self._tmpdir / self.out.stem
            for f in bagdir.glob("*.mcap"):
                fill_chunk_crcs(f)
            src = next(bagdir.glob("*.mcap")) if self.single_file else bagdir
            if self.out.exists() or self.out.is_symlink():
                if self.out.is_dir():
                    shutil.rmtree(self.out)
                else:
                    self.out.unlink()
            os.replace(src, self.out)
        except Exception as exc:  # noqa: BLE001
            self._cleanup()
            raise BagError(f"cannot write {self.out}: {_describe(exc)}") from None
        self._cleanup()

    def _cleanup(self) -> None:
        if self._tmpdir is not None:
            shutil.rmtree(self._tmpdir, ignore_errors=True)
            self._tmpdir = None
