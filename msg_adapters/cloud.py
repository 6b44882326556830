"""sensor_msgs/PointCloud2 <-> numpy structured arrays, by field name and offset.

Readers accept any `point_step`, padding, extra fields, every PointField datatype, `count` >= 1
(a field with count k > 1 reads as a (k,) sub-array) and rows padded by `row_step`. Every size the
message claims is checked against its bytes before anything is allocated. Big-endian clouds are
rejected (CONTRACT §1: track clouds are little-endian).
"""
from __future__ import annotations

import sys
from typing import Any, Mapping, NamedTuple, Sequence

import numpy as np

from seurat_ros.msg_adapters._buffer import as_int, data_view
from seurat_ros.msg_adapters.errors import MessageError

WHAT = "PointCloud2"

# PointField datatype constants (sensor_msgs/PointField)
INT8, UINT8, INT16, UINT16, INT32, UINT32, FLOAT32, FLOAT64 = range(1, 9)
DATATYPE_DTYPE: dict[int, np.dtype] = {
    INT8: np.dtype("<i1"), UINT8: np.dtype("<u1"), INT16: np.dtype("<i2"), UINT16: np.dtype("<u2"),
    INT32: np.dtype("<i4"), UINT32: np.dtype("<u4"), FLOAT32: np.dtype("<f4"), FLOAT64: np.dtype("<f8"),
}
DATATYPE_NAME = {INT8: "INT8", UINT8: "UINT8", INT16: "INT16", UINT16: "UINT16", INT32: "INT32",
                 UINT32: "UINT32", FLOAT32: "FLOAT32", FLOAT64: "FLOAT64"}
_DTYPE_DATATYPE = {dt.newbyteorder("="): k for k, dt in DATATYPE_DTYPE.items()}

#: (name, datatype, offset) of the CONTRACT §1 writer layouts
TRACKS_LAYOUT = (("track_id", UINT32, 0), ("u", FLOAT32, 4), ("v", FLOAT32, 8), ("visible", UINT8, 12))
TRACKS_POINT_STEP = 16
RATIO_LAYOUT = (("track_id", UINT32, 0), ("u", FLOAT32, 4), ("v", FLOAT32, 8), ("ratio", FLOAT32, 12),
                ("visible", UINT8, 16))
RATIO_POINT_STEP = 20
POINTS_LAYOUT = (("x", FLOAT32, 0), ("y", FLOAT32, 4), ("z", FLOAT32, 8), ("track_id", UINT32, 12),
                 ("visible", UINT8, 16))
POINTS_POINT_STEP = 20


class FieldSpec(NamedTuple):
    name: str
    offset: int
    datatype: int
    count: int


class TrackArrays(NamedTuple):
    """The tracks of one frame: ids (N,) uint32, uv (N, 2) float32 pixels, vis (N,) bool."""

    ids: np.ndarray
    uv: np.ndarray
    vis: np.ndarray


# ----------------------------------------------------------------------------------------- reading

def cloud_fields(msg: Any) -> dict[str, FieldSpec]:
    """The fields a cloud declares, by name (structure only; nothing is validated against point_step)."""
    out: dict[str, FieldSpec] = {}
    try:
        fields = list(msg.fields)
    except (AttributeError, TypeError):
        raise MessageError(f"{WHAT}: message has no fields list") from None
    for f in fields:
        try:
            spec = FieldSpec(str(f.name), int(f.offset), int(f.datatype), int(f.count))
        except (AttributeError, TypeError, ValueError):
            raise MessageError(f"{WHAT}: a field is not a PointField") from None
        if spec.name in out:
            raise MessageError(f"{WHAT}: field '{spec.name}' is declared twice")
        out[spec.name] = spec
    return out


def _check_field(spec: FieldSpec, point_step: int) -> np.dtype:
    if spec.datatype not in DATATYPE_DTYPE:
        raise MessageError(f"{WHAT}: field '{spec.name}' has unknown datatype {spec.datatype}")
    if spec.count < 1:
        raise MessageError(f"{WHAT}: field '{spec.name}' has count {spec.count}, expected >= 1")
    base = DATATYPE_DTYPE[spec.datatype]
    end = spec.offset + base.itemsize * spec.count
    if spec.offset < 0 or end > point_step:
        raise MessageError(f"{WHAT}: field '{spec.name}' at offset {spec.offset} with {base.itemsize * spec.count} "
                           f"bytes ends past point_step {point_step}")
    return base if spec.count == 1 else np.dtype((base, (spec.count,)))


def cloud_to_array(msg: Any, fields: Sequence[str] | None = None, max_points: int | None = None) -> np.ndarray:
    """(N,) structured array, N = height * width, of the named fields (all fields when None), native dtypes.

    The result is a compact copy (itemsize = sum of the fields), independent of the message buffer.
    """
    if bool(getattr(msg, "is_bigendian", False)):
        raise MessageError(f"{WHAT}: is_bigendian is set; only little-endian clouds are supported")
    height = as_int(getattr(msg, "height", None), "height", WHAT)
    width = as_int(getattr(msg, "width", None), "width", WHAT)
    point_step = as_int(getattr(msg, "point_step", None), "point_step", WHAT)
    row_step = as_int(getattr(msg, "row_step", None), "row_step", WHAT)
    n = height * width
    if max_points is not None and n > max_points:
        raise MessageError(f"{WHAT}: {n} points (width {width} x height {height}) exceed the limit of {max_points}")
    declared = cloud_fields(msg)
    names = list(declared) if fields is None else list(fields)
    for name in names:
        if name not in declared:
            raise MessageError(f"{WHAT}: missing field '{name}' (has {', '.join(declared) or 'no fields'})")
    specs = [declared[name] for name in names]
    dtypes = [_check_field(s, point_step) for s in specs]
    data = data_view(getattr(msg, "data", None), WHAT)
    row_bytes = width * point_step
    if n and point_step == 0:
        raise MessageError(f"{WHAT}: point_step is 0 for {n} points")
    if height > 1 and row_step < row_bytes:
        raise MessageError(f"{WHAT}: row_step {row_step} is less than width*point_step = {row_bytes}")
    stride = row_bytes if height <= 1 else row_step
    need = stride * (height - 1) + row_bytes if height else 0
    if data.size < need:
        raise MessageError(f"{WHAT}: data has {data.size} bytes, width*height*point_step needs {need}"
                           if stride == row_bytes else
                           f"{WHAT}: data has {data.size} bytes, row_step*(height-1)+width*point_step needs {need}")
    out_dtype = np.dtype([(s.name, dt) for s, dt in zip(specs, dtypes)])
    out = np.empty(n, dtype=out_dtype)
    if n == 0:
        return out
    view_dtype = np.dtype({"names": [s.name for s in specs], "formats": dtypes,
                           "offsets": [s.offset for s in specs], "itemsize": point_step})
    if stride == row_bytes:
        src = data[: n * point_step].view(view_dtype)
    else:  # padded rows: (height, row_step) -> drop the padding
        rows = np.lib.stride_tricks.as_strided(data, shape=(height, row_bytes), strides=(stride, 1), writeable=False)
        src = np.ascontiguousarray(rows).reshape(-1).view(view_dtype)
    for s in specs:
        out[s.name] = src[s.name]
    return out


def read_tracks(msg: Any, max_points: int | None = None) -> TrackArrays:
    """A track cloud (CONTRACT §1): fields track_id, u, v, visible found by name, any layout.

    `track_id` must be an integer type with values in [0, 2^32) and unique; `u`/`v` FLOAT32 or
    FLOAT64 (returned as float32); `visible` any integer type (non-zero = visible).
    """
    arr = cloud_to_array(msg, ("track_id", "u", "v", "visible"), max_points=max_points)
    for name, kinds in (("track_id", "iu"), ("u", "f"), ("v", "f"), ("visible", "iub")):
        dt = arr.dtype[name]
        if dt.shape != () or dt.kind not in kinds:
            raise MessageError(f"{WHAT}: field '{name}' has type {_type_name(dt)}, "
                               f"expected {'an integer type' if 'i' in kinds else 'FLOAT32 or FLOAT64'}")
    tid = arr["track_id"]
    if tid.dtype.kind == "i" and tid.size and int(tid.min()) < 0:
        raise MessageError(f"{WHAT}: track_id {int(tid.min())} is negative")
    ids = tid.astype(np.uint32)
    if ids.size > 1:
        s = np.sort(ids)
        dup = s[1:][s[1:] == s[:-1]]
        if dup.size:
            raise MessageError(f"{WHAT}: track_id {int(dup[0])} appears more than once")
    uv = np.stack([arr["u"], arr["v"]], axis=1).astype(np.float32, copy=False)  # (N, 2)
    vis = arr["visible"] != 0  # (N,)
    return TrackArrays(ids, uv, vis)


def _type_name(dt: np.dtype) -> str:
    base = dt.base.newbyteorder("=")
    name = DATATYPE_NAME.get(_DTYPE_DATATYPE.get(base, -1), str(base))
    return name if dt.shape == () else f"{name}[{dt.shape[0]}]"


# ----------------------------------------------------------------------------------------- writing

def datatype_of(dtype: np.dtype) -> int:
    """PointField datatype of a numpy scalar dtype (bool is written as UINT8)."""
    dt = np.dtype(dtype)
    if dt.kind == "b":
        return UINT8
    key = dt.newbyteorder("=")
    if key not in _DTYPE_DATATYPE:
        raise MessageError(f"{WHAT}: dtype {dt} has no PointField datatype")
    return _DTYPE_DATATYPE[key]


def make_cloud(factory: Any, header: Any, arrays: Mapping[str, np.ndarray] | np.ndarray, *,
               is_dense: bool | None = None) -> Any:
    """A (height 1, width N) little-endian cloud.

    `is_dense` (PointCloud2's "no invalid points"): by default true exactly when every
    floating-point value of every point is finite.

    `arrays` is a dict name -> (N,) or (N, k) array (packed in order, point_step = sum of sizes), or
    a structured array whose field offsets and itemsize are kept as given (custom layouts, padding).
    """
    if isinstance(arrays, np.ndarray):
        if arrays.dtype.names is None or arrays.ndim != 1:
            raise MessageError(f"{WHAT}: make_cloud needs a 1-D structured array or a dict of arrays")
        rec = arrays
    else:
        rec = _pack(arrays)
    fields = []
    for name in rec.dtype.names:
        dt, offset = rec.dtype.fields[name][:2]
        if len(dt.shape) > 1:
            raise MessageError(f"{WHAT}: field '{name}' has shape {dt.shape}; only (k,) sub-arrays are allowed")
        count = dt.shape[0] if dt.shape else 1
        fields.append(factory.point_field(name, offset, datatype_of(dt.base), count))
    if is_dense is None:
        is_dense = all(bool(np.isfinite(rec[name]).all()) for name in rec.dtype.names
                       if rec.dtype.fields[name][0].base.kind == "f")
    le = _little_endian(rec)
    raw = np.ascontiguousarray(le).view(np.uint8).reshape(-1)
    n = int(rec.shape[0])
    step = int(rec.dtype.itemsize)
    return factory.point_cloud2(header=header, height=1, width=n, fields=fields, is_bigendian=False,
                                point_step=step, row_step=step * n, data=raw, is_dense=is_dense)


def _pack(arrays: Mapping[str, np.ndarray]) -> np.ndarray:
    cols = {name: np.asarray(a) for name, a in arrays.items()}
    if not cols:
        raise MessageError(f"{WHAT}: make_cloud needs at least one field")
    sizes = {a.shape[0] if a.ndim else -1 for a in cols.values()}
    if len(sizes) != 1 or -1 in sizes:
        raise MessageError(f"{WHAT}: fields have different lengths {sorted(sizes)}")
    desc = []
    for name, a in cols.items():
        if a.ndim > 2:
            raise MessageError(f"{WHAT}: field '{name}' has shape {a.shape}; expected (N,) or (N, k)")
        base = np.dtype(np.uint8) if a.dtype.kind == "b" else a.dtype.newbyteorder("<")
        datatype_of(base)
        desc.append((name, base) if a.ndim == 1 else (name, base, (a.shape[1],)))
    rec = np.empty(sizes.pop(), dtype=np.dtype(desc))
    for name, a in cols.items():
        rec[name] = a
    return rec


def _little_endian(rec: np.ndarray) -> np.ndarray:
    if sys.byteorder == "little" and all(rec.dtype.fields[n][0].base.byteorder in "=<|" for n in rec.dtype.names):
        return rec
    fmt = {"names": list(rec.dtype.names), "itemsize": rec.dtype.itemsize,
           "formats": [rec.dtype.fields[n][0].newbyteorder("<") for n in rec.dtype.names],
           "offsets": [rec.dtype.fields[n][1] for n in rec.dtype.names]}
    return rec.astype(np.dtype(fmt))


def _layout_array(layout: Sequence[tuple[str, int, int]], point_step: int, columns: Mapping[str, np.ndarray]) -> np.ndarray:
    dt = np.dtype({"names": [n for n, _, _ in layout], "formats": [DATATYPE_DTYPE[t] for _, t, _ in layout],
                   "offsets": [o for _, _, o in layout], "itemsize": point_step})
    n = {np.asarray(c).shape[0] for c in columns.values()}
    if len(n) != 1:
        raise MessageError(f"{WHAT}: columns have different lengths {sorted(n)}")
    rec = np.zeros(n.pop(), dtype=dt)  # zeros: the padding bytes are deterministic
    for name, col in columns.items():
        rec[name] = col
    return rec


def _ids(ids: np.ndarray) -> np.ndarray:
    ids = np.asarray(ids)
    if ids.ndim != 1:
        raise MessageError(f"{WHAT}: track ids have shape {ids.shape}, expected (N,)")
    if ids.size and (ids.dtype.kind not in "iu" or int(ids.min()) < 0 or int(ids.max()) >= 2**32):
        raise MessageError(f"{WHAT}: track ids must be integers in [0, 2^32)")
    return ids


def _uv(uv: np.ndarray, n: int) -> np.ndarray:
    uv = np.asarray(uv)
    if uv.shape != (n, 2):
        raise MessageError(f"{WHAT}: uv has shape {uv.shape}, expected ({n}, 2)")
    return uv


def make_tracks_cloud(factory: Any, header: Any, ids: np.ndarray, uv: np.ndarray, vis: np.ndarray) -> Any:
    """Track cloud in the CONTRACT writer layout: track_id UINT32 @0, u @4, v @8 FLOAT32, visible UINT8 @12, step 16.

    ids (N,), uv (N, 2) pixels, vis (N,) bool.
    """
    ids = _ids(ids)
    uv = _uv(uv, ids.shape[0])
    rec = _layout_array(TRACKS_LAYOUT, TRACKS_POINT_STEP,
                        {"track_id": ids, "u": uv[:, 0], "v": uv[:, 1], "visible": np.asarray(vis, dtype=bool)})
    return make_cloud(factory, header, rec)


def make_ratio_cloud(factory: Any, header: Any, ids: np.ndarray, uv: np.ndarray, ratio: np.ndarray,
                     vis: np.ndarray) -> Any:
    """`depth_ratios` cloud: track_id UINT32 @0, u @4, v @8, ratio @12 FLOAT32, visible UINT8 @16, step 20."""
    ids = _ids(ids)
    uv = _uv(uv, ids.shape[0])
    rec = _layout_array(RATIO_LAYOUT, RATIO_POINT_STEP, {"track_id": ids, "u": uv[:, 0], "v": uv[:, 1],
                                                         "ratio": ratio, "visible": np.asarray(vis, dtype=bool)})
    return make_cloud(factory, header, rec)


def make_points_cloud(factory: Any, header: Any, ids: np.ndarray, xyz: np.ndarray, vis: np.ndarray) -> Any:
    """`points` / `gt/points` cloud: x @0, y @4, z @8 FLOAT32 metres, track_id UINT32 @12, visible UINT8 @16, step 20."""
    ids = _ids(ids)
    xyz = np.asarray(xyz)
    if xyz.shape != (ids.shape[0], 3):
        raise MessageError(f"{WHAT}: xyz has shape {xyz.shape}, expected ({ids.shape[0]}, 3)")
    rec = _layout_array(POINTS_LAYOUT, POINTS_POINT_STEP, {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2],
                                                           "track_id": ids, "visible": np.asarray(vis, dtype=bool)})
    return make_cloud(factory, header, rec)
