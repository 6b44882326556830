"""Zero-copy views of the `data` field of rclpy and rosbags messages."""
from __future__ import annotations

import numpy as np

from seurat_ros.msg_adapters.errors import MessageError


def data_view(data: object, what: str) -> np.ndarray:
    """A read-only-safe (L,) uint8 view of a message's byte payload.

    rosbags gives a numpy uint8 array, rclpy an `array.array('B')`, some tools `bytes`; all three
    are exposed without copying. A plain list of ints (rclpy with field checks off) is converted.
    """
    if isinstance(data, np.ndarray):
        if data.dtype != np.uint8:
            raise MessageError(f"{what}: data has dtype {data.dtype}, expected uint8")
        return data.reshape(-1)
    if isinstance(data, (list, tuple)):
        try:
            return np.asarray(data, dtype=np.uint8)
        except (TypeError, ValueError, OverflowError) as exc:
            raise MessageError(f"{what}: data is not a byte sequence ({exc})") from None
    try:  # bytes, bytearray, memoryview, array.array: the buffer protocol, no copy
        view = memoryview(data)
    except TypeError:
        raise MessageError(f"{what}: data of type {type(data).__name__} is not a byte buffer") from None
    if view.itemsize != 1:
        raise MessageError(f"{what}: data has items of {view.itemsize} bytes, expected bytes")
    return np.frombuffer(view.cast("B") if view.ndim != 1 or view.format != "B" else view, dtype=np.uint8)


def as_int(value: object, name: str, what: str, lo: int = 0, hi: int = 2**32 - 1) -> int:
    """An integer message field, range-checked (untrusted sizes are checked before any allocation)."""
    if isinstance(value, (bool, np.bool_)):
        value = int(value)
    if not isinstance(value, (int, np.integer)):
        raise MessageError(f"{what}: {name} is {type(value).__name__}, expected an integer")
    v = int(value)
    if not lo <= v <= hi:
        raise MessageError(f"{what}: {name} = {v} is out of range [{lo}, {hi}]")
    return v
