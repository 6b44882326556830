"""Counters of the lifter pipeline and their `/diagnostics` form (diagnostic_msgs/DiagnosticArray).

`PipelineCounters` is thread-safe (the subscription callbacks and the model worker both write it);
`snapshot()` gives a plain `PipelineStats` that the node publishes at ~1 Hz and replay prints.
Skip reasons are free-form keys (`SKIP_*` below are the ones the pipeline uses); each counts one
unit (`unit_of`): frames lost, frames that went on without an in-use optional topic, messages,
or points, and the totals are kept per unit (never added together).

`DiagnosticsTask` turns successive snapshots into a status the diagnostic_updater way: the level
comes from what happened in a sliding window (`window_s` seconds), not from the counters since
start, so one bad message is WARN for one window and then OK again; input and output rates are
measured over the window (as FrequencyStatus does) and staleness is checked (as TimeStampStatus
does): once input has started, none for `stale_s` seconds is ERROR.
"""
from __future__ import annotations

import threading
import time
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
SKIP_LATE = "late_{topic}"                        # for a frame already released without it
SKIP_UNMATCHED = "unmatched_{topic}"              # an optional message that no frame took
SKIP_STAMP_JUMP = "stamp_jump"                    # a frame far ahead of the stream, never confirmed

# events: counted, not skips
EVENT_CAMERA_INFO_CACHED = "camera_info_cached"   # a frame used the cached camera_info (none of its own)
EVENT_SLOP_MATCH = "matched_within_slop_{topic}"  # depth / image matched at another stamp within sync_slop

#: skip reasons that lose a frame (dropped_work counts too)
FRAME_LOST = frozenset({SKIP_INCOMPLETE, SKIP_RESOLUTION, SKIP_WORKER_ERROR, SKIP_STAMP_JUMP})
POINT_REASONS = frozenset({SKIP_BAD_UV, SKIP_BAD_SUPPORT_UV})


def unit_of(reason: str) -> str:
    """"frames_lost", "frames_partial", "points" or "messages": what one count of `reason` is."""
    if reason in FRAME_LOST:
        return "frames_lost"
    if reason.startswith("frame_without_"):
        return "frames_partial"
    if reason in POINT_REASONS:
        return "points"
    return "messages"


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
    idle_flushes: int = 0         # ends of stream after flush_after seconds without input
    events: dict[str, int] = field(default_factory=dict)
    last_input: float | None = None  # time.monotonic() of the last input message
    frames_with: dict[str, int] = field(default_factory=dict)  # optional topic -> frames assembled with it

    def skipped_by_unit(self) -> dict[str, int]:
        """{"frames_lost", "frames_partial", "messages", "points": count}; frames_lost includes dropped_work."""
        out = {"frames_lost": int(self.dropped_work), "frames_partial": 0, "messages": 0, "points": 0}
        for reason, n in self.skipped.items():
            out[unit_of(reason)] += int(n)
        return out

    def key_values(self) -> list[tuple[str, str]]:
        """Flat (key, value) strings for a DiagnosticStatus."""
        units = self.skipped_by_unit()
        kv: list[tuple[str, str]] = [
            ("frames_in", str(self.frames_in)), ("frames_out", str(self.frames_out)),
            ("dropped_work", str(self.dropped_work)), ("chain_resets", str(self.chain_resets)),
            ("stream_restarts", str(self.stream_restarts)), ("idle_flushes", str(self.idle_flushes)),
            ("queue_depth", str(self.queue_depth)), ("pending_frames", str(self.pending_frames)),
            ("frames_lost", str(units["frames_lost"])), ("frames_partial", str(units["frames_partial"])),
            ("messages_skipped", str(units["messages"])), ("points_skipped", str(units["points"])),
            ("support_source", self.support_source),
        ]
        kv += [(f"messages_in/{k}", str(v)) for k, v in sorted(self.messages_in.items())]
        kv += [(f"skipped/{k}", str(v)) for k, v in sorted(self.skipped.items())]
        kv += [(f"frames_with/{k}", str(v)) for k, v in sorted(self.frames_with.items())]
        kv += [(f"events/{k}", str(v)) for k, v in sorted(self.events.items())]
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
        now = time.monotonic()
        with self._lock:
            self._s.messages_in[topic] = self._s.messages_in.get(topic, 0) + 1
            self._s.last_input = now

    def last_input(self) -> float | None:
        with self._lock:
            return self._s.last_input

    def skip(self, reason: str, n: int = 1) -> None:
        """Count `n` of `reason` (negative: take back counts, e.g. old-looking messages of a new pass)."""
        if n == 0:
            return
        with self._lock:
            v = self._s.skipped.get(reason, 0) + int(n)
            if v > 0:
                self._s.skipped[reason] = v
            else:
                self._s.skipped.pop(reason, None)

    def used(self, topic: str) -> None:
        with self._lock:
            self._s.frames_with[topic] = self._s.frames_with.get(topic, 0) + 1

    def event(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._s.events[name] = self._s.events.get(name, 0) + int(n)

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
                support_source=s.support_source, idle_flushes=s.idle_flushes, events=dict(s.events),
                last_input=s.last_input, frames_with=dict(s.frames_with))


OK, WARN, ERROR = 0, 1, 2   # diagnostic_msgs/DiagnosticStatus levels


@dataclass
class Health:
    level: int
    message: str
    values: list[tuple[str, str]]


class DiagnosticsTask:
    """Level and rates of the lifter from a sliding window of `PipelineStats` snapshots.

    `update(stats, now)` (now: time.monotonic()) -> Health. ERROR: no input for `stale_s` seconds
    once input has started, or a model step failed within the window; WARN: frames lost or partial,
    messages or points skipped within the window; else OK. Rates (Hz) over the window:
    `rate_hz/in/<topic>` and `rate_hz/out`.
    """

    def __init__(self, window_s: float = 5.0, stale_s: float = 3.0) -> None:
        self.window_s = float(window_s)
        self.stale_s = float(stale_s)
        self._hist: deque[tuple[float, PipelineStats]] = deque()

    def update(self, stats: PipelineStats, now: float | None = None) -> Health:
        now = time.monotonic() if now is None else float(now)
        self._hist.append((now, stats))
        while len(self._hist) > 2 and self._hist[1][0] <= now - self.window_s:
            self._hist.popleft()   # keep one snapshot at or before the window's start as the baseline
        t0, base = self._hist[0]
        span = now - t0
        units, units0 = stats.skipped_by_unit(), base.skipped_by_unit()
        d = {k: units[k] - units0.get(k, 0) for k in units}
        errors = stats.skipped.get(SKIP_WORKER_ERROR, 0) - base.skipped.get(SKIP_WORKER_ERROR, 0)
        values: list[tuple[str, str]] = []
        if span > 0:
            for topic, n in sorted(stats.messages_in.items()):
                values.append((f"rate_hz/in/{topic}", f"{(n - base.messages_in.get(topic, 0)) / span:.2f}"))
            values.append(("rate_hz/out", f"{(stats.frames_out - base.frames_out) / span:.2f}"))
        since = None if stats.last_input is None else now - stats.last_input
        values.append(("seconds_since_input", "never" if since is None else f"{since:.2f}"))
        values.append(("diagnostics_window_s", f"{self.window_s:g}"))
        w = f"in the last {min(span, self.window_s):.1f} s"
        if since is None:
            return Health(OK, "waiting for input", values)
        if since > self.stale_s:
            return Health(ERROR, f"no input for {since:.1f} s", values)
        if errors > 0:
            return Health(ERROR, f"the model step failed {errors} times {w}", values)
        parts = [f"{d['frames_lost']} frames lost" if d["frames_lost"] else "",
                 f"{d['frames_partial']} frames without an optional input" if d["frames_partial"] else "",
                 f"{d['messages']} messages skipped" if d["messages"] else "",
                 f"{d['points']} points invalid" if d["points"] else ""]
        parts = [p for p in parts if p]
        if parts:
            return Health(WARN, ", ".join(parts) + f" {w}", values)
        return Health(OK, "ok", values)


def diagnostic_array(stats: PipelineStats, stamp: Any, name: str = "seurat_ros: lifter",
                     hardware_id: str = "", health: Health | None = None) -> Any:
    """diagnostic_msgs/DiagnosticArray (rclpy) with one status: `health` (a `DiagnosticsTask`
    result) or, without it, OK / WARN from the counters since start."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    if health is None:
        units = stats.skipped_by_unit()
        bad = sum(units.values())
        health = Health(OK if bad == 0 else WARN, "ok" if bad == 0 else ", ".join(
            f"{v} {k.replace('_', ' ')}" for k, v in units.items() if v), [])
    status = DiagnosticStatus()
    status.name = name
    status.hardware_id = hardware_id
    status.level = bytes([health.level])
    status.message = health.message
    status.values = [KeyValue(key=k, value=v) for k, v in stats.key_values() + health.values]
    arr = DiagnosticArray()
    arr.header.stamp = stamp
    arr.status = [status]
    return arr


def parse_key_values(values: Any) -> dict[str, str]:
    """{key: value} of a DiagnosticStatus's values (for tests and tools)."""
    return {str(kv.key): str(kv.value) for kv in values}
