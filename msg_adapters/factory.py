"""Message factories: the writers build either rclpy messages or rosbags message objects.

`ROSBAGS` builds rosbags dataclasses (typestore `Stores.ROS2_KILTED`), ready for
`typestore.serialize_cdr`; `rclpy_factory()` builds `sensor_msgs.msg.*` for a live node (imported
lazily, so this module needs numpy only). Both expose the same constructors, taking numpy
payloads; readers elsewhere in this package work on either flavour by attribute access.
"""
from __future__ import annotations

import array
import functools
from typing import Any, Protocol, Sequence

import numpy as np

from seurat_ros.msg_adapters.stamps import split_ns


class MessageFactory(Protocol):
    """What the writers need from a message flavour."""

    def time(self, sec: int, nanosec: int) -> Any: ...
    def header(self, stamp_ns: int, frame_id: str) -> Any: ...
    def point_field(self, name: str, offset: int, datatype: int, count: int = 1) -> Any: ...
    def point_cloud2(self, *, header: Any, height: int, width: int, fields: Sequence[Any], is_bigendian: bool,
                     point_step: int, row_step: int, data: np.ndarray, is_dense: bool) -> Any: ...
    def image(self, *, header: Any, height: int, width: int, encoding: str, is_bigendian: int, step: int,
              data: np.ndarray) -> Any: ...
    def camera_info(self, *, header: Any, height: int, width: int, distortion_model: str, d: np.ndarray,
                    k: np.ndarray, r: np.ndarray, p: np.ndarray) -> Any: ...


class RosbagsFactory:
    """rosbags message objects (for bag files). `typestore` is created on first use."""

    store_name = "ros2_kilted"

    @functools.cached_property
    def typestore(self) -> Any:
        from rosbags.typesys import Stores, get_typestore

        return get_typestore(Stores(self.store_name))

    def _t(self, name: str) -> Any:
        return self.typestore.types[name]

    def time(self, sec: int, nanosec: int) -> Any:
        return self._t("builtin_interfaces/msg/Time")(sec=int(sec), nanosec=int(nanosec))

    def header(self, stamp_ns: int, frame_id: str) -> Any:
        sec, nsec = split_ns(stamp_ns)
        return self._t("std_msgs/msg/Header")(stamp=self.time(sec, nsec), frame_id=str(frame_id))

    def point_field(self, name: str, offset: int, datatype: int, count: int = 1) -> Any:
        return self._t("sensor_msgs/msg/PointField")(name=name, offset=int(offset), datatype=int(datatype), count=int(count))

    def point_cloud2(self, *, header, height, width, fields, is_bigendian, point_step, row_step, data, is_dense) -> Any:
        return self._t("sensor_msgs/msg/PointCloud2")(
            header=header, height=int(height), width=int(width), fields=list(fields), is_bigendian=bool(is_bigendian),
            point_step=int(point_step), row_step=int(row_step), data=_u8(data), is_dense=bool(is_dense))

    def image(self, *, header, height, width, encoding, is_bigendian, step, data) -> Any:
        return self._t("sensor_msgs/msg/Image")(
            header=header, height=int(height), width=int(width), encoding=str(encoding),
            is_bigendian=int(is_bigendian), step=int(step), data=_u8(data))

    def camera_info(self, *, header, height, width, distortion_model, d, k, r, p) -> Any:
        roi = self._t("sensor_msgs/msg/RegionOfInterest")(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        f64 = functools.partial(np.asarray, dtype=np.float64)
        return self._t("sensor_msgs/msg/CameraInfo")(
            header=header, height=int(height), width=int(width), distortion_model=str(distortion_model),
            d=f64(d).reshape(-1).copy(), k=f64(k).reshape(9).copy(), r=f64(r).reshape(9).copy(),
            p=f64(p).reshape(12).copy(), binning_x=0, binning_y=0, roi=roi)


class RclpyFactory:
    """rclpy messages (`sensor_msgs.msg`, `std_msgs.msg`, `builtin_interfaces.msg`)."""

    def __init__(self) -> None:
        import builtin_interfaces.msg as bi
        import sensor_msgs.msg as sm
        import std_msgs.msg as st

        self._bi, self._sm, self._st = bi, sm, st

    def time(self, sec: int, nanosec: int) -> Any:
        return self._bi.Time(sec=int(sec), nanosec=int(nanosec))

    def header(self, stamp_ns: int, frame_id: str) -> Any:
        sec, nsec = split_ns(stamp_ns)
        return self._st.Header(stamp=self.time(sec, nsec), frame_id=str(frame_id))

    def point_field(self, name: str, offset: int, datatype: int, count: int = 1) -> Any:
        return self._sm.PointField(name=name, offset=int(offset), datatype=int(datatype), count=int(count))

    def point_cloud2(self, *, header, height, width, fields, is_bigendian, point_step, row_step, data, is_dense) -> Any:
        return self._sm.PointCloud2(
            header=header, height=int(height), width=int(width), fields=list(fields), is_bigendian=bool(is_bigendian),
            point_step=int(point_step), row_step=int(row_step), data=_byte_array(data), is_dense=bool(is_dense))

    def image(self, *, header, height, width, encoding, is_bigendian, step, data) -> Any:
        return self._sm.Image(
            header=header, height=int(height), width=int(width), encoding=str(encoding),
            is_bigendian=int(is_bigendian), step=int(step), data=_byte_array(data))

    def camera_info(self, *, header, height, width, distortion_model, d, k, r, p) -> Any:
        f64 = functools.partial(np.asarray, dtype=np.float64)
        return self._sm.CameraInfo(
            header=header, height=int(height), width=int(width), distortion_model=str(distortion_model),
            d=[float(x) for x in f64(d).reshape(-1)], k=f64(k).reshape(9).copy(), r=f64(r).reshape(9).copy(),
            p=f64(p).reshape(12).copy())


def _u8(data: np.ndarray) -> np.ndarray:
    """(L,) contiguous uint8 (no copy when it already is)."""
    return np.ascontiguousarray(data, dtype=np.uint8).reshape(-1)


def _byte_array(data: np.ndarray) -> array.array:
    """rclpy wants `array.array('B')` for uint8[] (anything else is checked element by element)."""
    out = array.array("B")
    out.frombytes(memoryview(_u8(data)))
    return out


ROSBAGS = RosbagsFactory()


@functools.lru_cache(maxsize=1)
def rclpy_factory() -> RclpyFactory:
    """The rclpy factory (imports the ROS message packages on first call)."""
    return RclpyFactory()
