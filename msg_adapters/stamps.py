"""builtin_interfaces/Time <-> integer nanoseconds."""
from __future__ import annotations

from typing import Any

from seurat_ros.msg_adapters.errors import MessageError

NS_PER_S = 1_000_000_000
_INT32_MIN, _INT32_MAX = -(2**31), 2**31 - 1


def stamp_to_ns(stamp: Any) -> int:
    """Nanoseconds of a `builtin_interfaces/Time` (rclpy or rosbags; anything with sec / nanosec)."""
    try:
        sec, nsec = int(stamp.sec), int(stamp.nanosec)
    except (AttributeError, TypeError, ValueError) as exc:
        raise MessageError(f"Time: not a builtin_interfaces/Time ({exc})") from None
    if not 0 <= nsec < NS_PER_S:
        raise MessageError(f"Time: nanosec = {nsec} is out of range [0, 1e9)")
    return sec * NS_PER_S + nsec


def split_ns(ns: int) -> tuple[int, int]:
    """(sec, nanosec) of integer nanoseconds, with sec checked to fit the int32 of builtin_interfaces/Time."""
    ns = int(ns)
    sec, nsec = divmod(ns, NS_PER_S)
    if not _INT32_MIN <= sec <= _INT32_MAX:
        raise MessageError(f"Time: {ns} ns does not fit builtin_interfaces/Time (int32 seconds)")
    return sec, nsec


def ns_to_stamp(factory: Any, ns: int) -> Any:
    """A `builtin_interfaces/Time` of the factory's flavour (rclpy or rosbags)."""
    sec, nsec = split_ns(ns)
    return factory.time(sec, nsec)
