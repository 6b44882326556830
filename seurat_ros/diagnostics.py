"""Counters of the lifter pipeline and their `/diagnostics` form (diagnostic_msgs/DiagnosticArray).

`PipelineCounters` is thread-safe (the subscription callbacks and the model worker both write it);
`snapshot()` gives a plain `PipelineStats` that the node publishes at ~1 Hz and replay prints.
Skip reasons are free-form keys (`SKIP_*` below are the ones the pipeline uses).
"""
from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass, field
from typing import Any

# skip reasons (keys of PipelineStats.skipped)
SKIP_MALFORMED = "malformed_{topic}"              # MessageError while converting a message of that topic
SKIP_BAD_UV = "invalid_uv_points"                 # NaN / Inf / out-of-image u, v (points, treated as occluded)
SKIP_BAD_SUPPORT_UV = "invalid_support_uv_points"
SKIP_TOO_MANY = "too_many_tracks"                 # tracks cloud over max_tracks (message)
SKIP_DUPLICATE = "duplicate_stamp"                # a message for a frame already taken (or released)
SKIP_OUT_OF_ORDER = "out_of_order_stamp"          # a message older than the last frame released
SKIP_INCOMPLETE = "incomplete_frame"              # frame without tracks or camera_info (dropped)
SKIP_RESOLUTION = "camera_info_resolution_changed"
SKIP_DEPTH_SIZE = "depth_size_mismatch"           # depth ignored for that frame
SKIP_IMAGE_SIZE = "image_size_mismatch"           # image ignored for that frame
SKIP_LATE_OPTIONAL = "frame_without_{topic}"      # released before that in-use topic arrived
SKIP_WORKER_ERROR = "worker_error"
SKIP_NOT_ALIVE = "after_close"


class LatencyWindow:
    """Last / mean / max of the most recent `size` samples (milliseconds)."""

    def __init__(self, size: int = 200) -> None:
        self._v: deque[float] = deque(maxlen=size)
        self.count = 0

    def add(self, ms: float) -> None:
        self._v.append(float(ms))
        self.count += 1

    def summary(self) -> dict[str, float]:
        if not self._v:
            return {"last": float("nan"), "mean": float("nan"), "max": float("nan"), "count": 0}
        vals = list(self._v)
        return {"last": vals[-1], "mean": sum(vals) / len(vals), "max": max(vals), "count": self.count}


@dataclass
class PipelineStats:
    """A consistent copy of the counters."""

    messages_in: dict[str, int] = field(default_factory=dict)
    frames_in: int = 0            # frames assembled and handed to the model
    frames_out: int = 0           # frames published (on_output called)
    dropped_work: int = 0         # frames dropped because the model fell behind
    chain_resets: int = 0
    stream_restarts: int = 0      # stamps jumped back (a looping bag, a restarted camera)
    skipped: dict[str, int] = field(default_factory=dict)
    queue_depth: int = 0
    pending_frames: int = 0       # incomplete frames held by the synchroniser
    window_latency_ms: dict[str, float] = field(default_factory=dict)
    io_latency_ms: dict[str, float] = field(default_factory=dict)
    support_source: str = "none"  # support_tracks | image | query

    @property
    def skipped_total(self) -> int:
        return int(sum(self.skipped.values()))

    def key_values(self) -> list[tuple[str, str]]:
        """Flat (key, value) strings for a DiagnosticStatus."""
        kv: list[tuple[str, str]] = [
            ("frames_in", str(self.frames_in)), ("frames_out", str(self.frames_out)),
            ("dropped_work", str(self.dropped_work)), ("chain_resets", str(self.chain_resets)),
            ("stream_restarts", str(self.stream_restarts)),
            ("queue_depth", str(self.queue_depth)), ("pending_frames", str(self.pending_frames)),
            ("skipped_total", str(self.skipped_total)), ("support_source", self.support_source),
        ]
        kv += [(f"messages_in/{k}", str(v)) for k, v in sorted(self.messages_in.items())]
        kv += [(f"skipped/{k}", str(v)) for k, v in sorted(self.skipped.items())]
        kv += [(f"window_latency_ms/{k}", _fmt(v)) for k, v in self.window_latency_ms.items()]
        kv += [(f"io_latency_ms/{k}", _fmt(v)) for k, v in self.io_latency_ms.items()]
        return kv


def _fmt(v: float) -> str:
    return str(int(v)) if isinstance(v, int) else f"{v:.3f}"


class PipelineCounters:
    """Thread-safe counters behind `PipelineStats`."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._s = PipelineStats()
        self._win = LatencyWindow()
        self._io = LatencyWindow()

    def message(self, topic: str) -> None:
        with self._lock:
            self._s.messages_in[topic] = self._s.messages_in.get(topic, 0) + 1

    def skip(self, reason: str, n: int = 1) -> None:
        if n <= 0:
            return
        with self._lock:
            self._s.skipped[reason] = self._s.skipped.get(reason, 0) + int(n)

    def add(self, name: str, n: int = 1) -> None:
        with self._lock:
            setattr(self._s, name, getattr(self._s, name) + int(n))

    def set(self, name: str, value: Any) -> None:
        with self._lock:
            setattr(self._s, name, value)

    def window_latency(self, ms: float) -> None:
        with self._lock:
            self._win.add(ms)

    def io_latency(self, ms: float) -> None:
        with self._lock:
            self._io.add(ms)

    def snapshot(self) -> PipelineStats:
        with self._lock:
            s = self._s
            return PipelineStats(
                messages_in=dict(s.messages_in), frames_in=s.frames_in, frames_out=s.frames_out,
                dropped_work=s.dropped_work, chain_resets=s.chain_resets, stream_restarts=s.stream_restarts,
                skipped=dict(s.skipped),
                queue_depth=s.queue_depth, pending_frames=s.pending_frames,
                window_latency_ms=self._win.summary(), io_latency_ms=self._io.summary(),
                support_source=s.support_source)


def diagnostic_array(stats: PipelineStats, stamp: Any, name: str = "seurat_ros: lifter",
                     hardware_id: str = "") -> Any:
    """diagnostic_msgs/DiagnosticArray (rclpy) with one status: OK, or WARN while work is dropped / skipped."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    status = DiagnosticStatus()
    status.name = name
    status.hardware_id = hardware_id
    problems = stats.dropped_work + stats.skipped_total
    status.level = DiagnosticStatus.OK if problems == 0 else DiagnosticStatus.WARN
    status.message = "ok" if problems == 0 else f"{stats.dropped_work} frames dropped, {stats.skipped_total} skipped"
    status.values = [KeyValue(key=k, value=v) for k, v in stats.key_values()]
    arr = DiagnosticArray()
    arr.header.stamp = stamp
    arr.status = [status]
    return arr


def parse_key_values(values: Any) -> dict[str, str]:
    """{key: value} of a DiagnosticStatus's values (for tests and tools)."""
    return {str(kv.key): str(kv.value) for kv in values}
