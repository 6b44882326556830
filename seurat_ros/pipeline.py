"""`LifterPipeline`: one object behind both the live `lifter` node and `seurat replay`.

messages --on_message(topic, msg)--> convert (msg_adapters) --> FrameSync (by header.stamp)
  --> ready frames in stamp order --> validate, assemble --> bounded work queue
  --> worker thread: supporting tracks (support_tracks | LK on image | query fallback)
      --> StreamingLifter.push --> on_output(FrameOutput, frame_id), each frame once, in order.

Synchronisation. Each input message is keyed by its `header.stamp`. `tracks` and `camera_info` are
required; an optional topic (`support_tracks`, `image`, `depth`) is *in use* once it has been
received within the last `max_pending` frames. A frame is released once, for every topic in
use, its message is there or that topic has already delivered a newer stamp (one publisher per
topic delivers in order, so the message will not come). Until the first release, a frame also
waits for a newer stamp on any topic, so that the first frame learns which topics are in use.
At most `max_pending` incomplete frames are held: beyond that, the oldest is released with what
it has (or dropped, counted, when it lacks tracks or camera_info). A message older than the last
released frame is counted and skipped (`duplicate_stamp` / `out_of_order_stamp`).

Worker. In `blocking` mode (replay) the producer waits for queue room: nothing is dropped and
the result is deterministic. Otherwise, when the queue is full, the oldest queued frame is
dropped, the chain restarts at the next window (`StreamingLifter.reset_chain()`), and both are
counted. With `inline` (replay) there is no worker thread: each released frame is processed in
the caller's thread before `on_message` returns, so reading the input and the model's CPU threads
take turns instead of competing for the cores. Nothing in here raises into the caller: every bad
input is logged (throttled) and counted in `stats()`.
"""
from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable, NamedTuple, Protocol

import numpy as np

import msg_adapters as ma
from seurat_ros import diagnostics as dg
from seurat_ros.camera_model import SKIP_FRAME_ID, CameraChecks, same_frame
from seurat_ros.lk_support import LKSupportTracker, inside_image
from seurat_ros.node import DEFAULT_SUPPORT_GRID

REQUIRED_TOPICS: tuple[str, ...] = ("tracks", "camera_info")
OPTIONAL_TOPICS: tuple[str, ...] = ("support_tracks", "image", "depth")
INPUT_TOPICS: tuple[str, ...] = REQUIRED_TOPICS + OPTIONAL_TOPICS

MAX_SUPPORT_TRACKS = 1 << 16
MAX_IMAGE_PIXELS = 1 << 26  # 8192 x 8192
RESOLUTION_SETTLE = 30      # frames of a new camera_info resolution before it is adopted
RESTART_AFTER = 5           # consecutive `tracks` frames older than the last one: the stream restarted


class Lifter(Protocol):
    """What the pipeline needs from `model.windows.StreamingLifter`."""

    def push(self, frame: Any) -> list: ...
    def flush(self) -> list: ...
    def reset_chain(self) -> None: ...


@dataclass(frozen=True)
class PipelineConfig:
    window: int = 8
    stride: int = 4
    support_grid: int = DEFAULT_SUPPORT_GRID
    max_tracks: int = 4096            # query tracks per frame (checked before allocation)
    max_pending: int = 8              # incomplete frames held by the synchroniser
    queue_size: int = 16              # frames waiting for the model worker
    use_image_support: bool = True    # LK grid on `image` when `support_tracks` is not published
    blocking: bool = False            # replay: the producer waits, nothing is dropped
    inline: bool = False              # replay: each frame is processed in the caller's thread (no worker)
    log_period_s: float = 5.0         # throttle of repeated warnings (per reason)
    intrinsics: str = "p"             # fx, fy, cx, cy from camera_info's P (K where P is zero) or "k"
    strict_frame_id: bool = True      # a depth / image whose frame_id is not camera_info's is ignored (else used)

    def validate(self) -> None:
        """ValueError with a one-line reason for an unusable configuration."""
        checks = [
            (2 <= self.window <= 64, f"window={self.window} must be in 2..64"),
            (1 <= self.stride <= self.window, f"stride={self.stride} must be in 1..window ({self.window})"),
            (1 <= self.support_grid <= 128, f"support_grid={self.support_grid} must be in 1..128"),
            (1 <= self.max_tracks <= 1 << 20, f"max_tracks={self.max_tracks} must be in 1..1048576"),
            (1 <= self.max_pending <= 1024, f"max_pending={self.max_pending} must be in 1..1024"),
            (1 <= self.queue_size <= 4096, f"queue_size={self.queue_size} must be in 1..4096"),
            (self.intrinsics in ma.INTRINSICS_SOURCES,
             f"intrinsics='{self.intrinsics}' must be one of: {', '.join(ma.INTRINSICS_SOURCES)}"),
        ]
        for ok, why in checks:
            if not ok:
                raise ValueError(why)


@dataclass
class CloseReport:
    flushed: int = 0          # frames output by the final flush
    pending_dropped: int = 0  # frames that were pending and not output (close(flush=False) or incomplete)


# ------------------------------------------------------------------------------------------ sync

@dataclass
class _Slot:
    stamp: int
    arrival: float                                    # monotonic time of its first message
    parts: dict[str, Any] = field(default_factory=dict)
    seen: set[str] = field(default_factory=set)       # topics that delivered (also malformed ones)


class FrameSync:
    """Stamp-keyed synchroniser (not thread-safe; the pipeline holds its lock).

    `add(topic, stamp, payload)` returns (status, released slots in stamp order) where status is
    "ok", "duplicate" or "out_of_order"; payload None records a malformed message (the topic
    delivered that stamp, but there is nothing to use). Released slots that lack a required
    topic are returned in `dropped`.
    """

    def __init__(self, max_pending: int = 8, required: tuple[str, ...] = REQUIRED_TOPICS) -> None:
        self.max_pending = int(max_pending)
        self.required = tuple(required)
        self.pending: dict[int, _Slot] = {}
        self.last_released: int | None = None
        self._recent: deque[int] = deque(maxlen=256)   # recently released stamps
        self._recent_set: set[int] = set()
        self.max_stamp: dict[str, int] = {}             # per topic, newest stamp delivered
        self._last_seen_index: dict[str, int] = {}      # per topic, stamp counter when last delivered
        self._stamp_index = 0                           # distinct stamps created so far
        self.released_any = False
        self._back_streak = 0                           # consecutive advancing `tracks` stamps older than released
        self._back_last: int | None = None

    def restart(self) -> list[_Slot]:
        """Forget the stream (stamps jumped back, e.g. a looping bag); returns the pending slots dropped."""
        dropped = [self.pending[k] for k in sorted(self.pending)]
        self.__init__(self.max_pending, self.required)
        return dropped

    def in_use(self) -> tuple[str, ...]:
        opt = tuple(t for t, i in self._last_seen_index.items()
                    if t not in self.required and self._stamp_index - i <= self.max_pending)
        return self.required + opt

    def add(self, topic: str, stamp: int, payload: Any, now: float) -> tuple[str, list[_Slot], list[_Slot]]:
        if self.last_released is not None and stamp <= self.last_released:
            status = "duplicate" if stamp in self._recent_set else "out_of_order"
            if topic == "tracks":
                # old stamps that keep advancing: a new pass of the stream (a looping bag, a restarted camera)
                advancing = self._back_last is not None and stamp > self._back_last
                self._back_streak = self._back_streak + 1 if advancing else 1
                self._back_last = stamp
                if self._back_streak >= RESTART_AFTER:
                    status = "restart"
            return status, [], []
        if topic == "tracks":
            self._back_streak, self._back_last = 0, None
        slot = self.pending.get(stamp)
        if slot is None:
            slot = self.pending[stamp] = _Slot(stamp, now)
            self._stamp_index += 1
        elif topic in slot.seen:
            return "duplicate", [], []
        slot.seen.add(topic)
        if payload is not None:
            slot.parts[topic] = payload
        self.max_stamp[topic] = max(stamp, self.max_stamp.get(topic, stamp))
        self._last_seen_index[topic] = self._stamp_index
        released, dropped = self.release()
        return "ok", released, dropped

    def _settled(self, slot: _Slot, topics: tuple[str, ...]) -> bool:
        return all(t in slot.seen or self.max_stamp.get(t, -math.inf) > slot.stamp for t in topics)

    def release(self, everything: bool = False) -> tuple[list[_Slot], list[_Slot]]:
        released: list[_Slot] = []
        dropped: list[_Slot] = []
        while self.pending:
            stamp = min(self.pending)
            slot = self.pending[stamp]
            newest = max(self.pending) > stamp or any(s > stamp for s in self.max_stamp.values())
            ready = self._settled(slot, self.in_use()) and (self.released_any or newest)
            if not (ready or everything or len(self.pending) > self.max_pending):
                break
            del self.pending[stamp]
            self.last_released = stamp
            self._recent.append(stamp)
            self._recent_set = set(self._recent)
            if all(t in slot.parts for t in self.required):
                self.released_any = True
                released.append(slot)
            else:
                dropped.append(slot)
        return released, dropped


# ------------------------------------------------------------------------------------ assembly

@dataclass
class _Work:
    """One assembled frame on its way to the worker."""

    stamp: int
    arrival: float
    frame_id: str
    K: np.ndarray                   # (3, 3)
    height: int
    width: int
    ids: np.ndarray                 # (N,) uint32
    uv: np.ndarray                  # (N, 2) float32
    vis: np.ndarray                 # (N,) bool
    support: ma.TrackArrays | None  # (M,) ...
    gray: np.ndarray | None         # (H, W) uint8
    depth: np.ndarray | None        # (H, W) float32, NaN invalid


def valid_uv(uv: np.ndarray, height: int, width: int) -> np.ndarray:
    """(N,) bool: finite u, v inside the image [-0.5, w-0.5] x [-0.5, h-0.5]."""
    return inside_image(uv, height, width)


class _Throttle:
    """Log each reason at once, then at most every `period` seconds with the count in between."""

    def __init__(self, log: Callable[[str, str], None], period: float) -> None:
        self._log, self._period = log, period
        self._last: dict[str, float] = {}
        self._held: dict[str, int] = {}
        self._lock = threading.Lock()

    def __call__(self, level: str, reason: str, text: str) -> None:
        now = time.monotonic()
        with self._lock:
            last = self._last.get(reason)
            if last is not None and now - last < self._period:
                self._held[reason] = self._held.get(reason, 0) + 1
                return
            held = self._held.pop(reason, 0)
            self._last[reason] = now
        self._log(level, text + (f" ({held} more since the last report)" if held else ""))


def _stderr_log(level: str, text: str) -> None:
    import sys

    print(f"[{level}] {text}", file=sys.stderr)


class LifterPipeline:
    """Frame synchronisation, validation, supporting tracks and the model worker.

    `lifter` is a `StreamingLifter` (anything with push / flush / reset_chain); `on_output(out,
    frame_id)` is called from the worker thread (inline: the caller's) with each final
    `FrameOutput`, once, in stamp order, and `frame_id` of that frame's camera_info.
    `log(level, text)` with level in debug / info / warn / error.
    """

    def __init__(self, lifter: Lifter, config: PipelineConfig,
                 on_output: Callable[[Any, str], None],
                 log: Callable[[str, str], None] = _stderr_log,
                 lifter_factory: Callable[[], Lifter] | None = None) -> None:
        config.validate()
        self.config = config
        self.lifter = lifter
        self.lifter_factory = lifter_factory
        self.on_output = on_output
        self._log = log
        self._warn = _Throttle(log, config.log_period_s)
        self.counters = dg.PipelineCounters()
        self._sync = FrameSync(config.max_pending)
        self._sync_lock = threading.Lock()
        self._resolution: tuple[int, int] | None = None      # (height, width) fixed by the first frame
        self._res_candidate: tuple[int, int] | None = None
        self._res_streak = 0
        self._queue: deque[_Work] = deque()
        self._cond = threading.Condition()
        self._closing = False
        self._closed = False
        self._chain_broken = False
        self._busy = False
        self._lk = LKSupportTracker(config.support_grid, config.window, config.stride)
        self._meta: dict[int, tuple[float, str]] = {}          # stamp -> (arrival, frame_id), frames inside the lifter
        self._last_out: int | None = None
        self._support_source = "none"
        self._warned_fallback = False
        self._camera = CameraChecks(lambda text: self._log("warn", text))
        self._worker: threading.Thread | None = None
        if not config.inline:
            self._worker = threading.Thread(target=self._run, name="seurat-lifter-worker", daemon=True)
            self._worker.start()

    # ------------------------------------------------------------------------------ input side
    def on_message(self, topic: str, msg: Any) -> None:
        """Feed one input message (rclpy or rosbags). Never raises for bad input."""
        if topic not in INPUT_TOPICS:
            raise ValueError(f"unknown input topic '{topic}' (expected one of {', '.join(INPUT_TOPICS)})")
        self.counters.message(topic)
        if self._closing:
            self.counters.skip(dg.SKIP_NOT_ALIVE)
            return
        try:
            stamp = ma.stamp_to_ns(msg.header.stamp)
            frame_id = str(msg.header.frame_id)
        except (ma.MessageError, AttributeError, TypeError, ValueError) as exc:
            self._bad(topic, f"{topic}: no usable header ({exc})")
            return
        payload = self._convert(topic, msg, frame_id)
        with self._sync_lock:
            status, released, dropped = self._sync.add(topic, stamp, payload, time.monotonic())
            if status == "restart":
                self._restart_stream(stamp)
                status, released, dropped = self._sync.add(topic, stamp, payload, time.monotonic())
            self.counters.set("pending_frames", len(self._sync.pending))
            self._dispatch(released, dropped)
        if status == "duplicate":
            self.counters.skip(dg.SKIP_DUPLICATE)
            self._warn("warn", dg.SKIP_DUPLICATE, f"{topic}: duplicate stamp {stamp} skipped")
        elif status == "out_of_order":
            self.counters.skip(dg.SKIP_OUT_OF_ORDER)
            self._warn("warn", dg.SKIP_OUT_OF_ORDER, f"{topic}: stamp {stamp} is older than the last frame, skipped")

    def _restart_stream(self, stamp: int) -> None:
        """Stamps jumped back for good: finish the old stream, start a new one (caller holds the sync lock)."""
        stale = self._sync.restart()
        self.counters.skip(dg.SKIP_INCOMPLETE, len(stale))
        self.counters.add("stream_restarts")
        self._log("warn", f"stamps jumped back to {stamp} for {RESTART_AFTER} frames: the stream restarts "
                  f"({len(stale)} pending frames dropped)")
        self._enqueue(_RESTART)

    def _bad(self, topic: str, text: str) -> None:
        reason = dg.SKIP_MALFORMED.format(topic=topic)
        self.counters.skip(reason)
        self._warn("warn", reason, text)

    def _convert(self, topic: str, msg: Any, frame_id: str) -> Any:
        """Payload of a message, or None (counted) when it is malformed."""
        try:
            if topic == "tracks":
                n = int(getattr(msg, "width", 0) or 0) * int(getattr(msg, "height", 0) or 0)
                if n > self.config.max_tracks:
                    self.counters.skip(dg.SKIP_TOO_MANY)
                    self._warn("warn", dg.SKIP_TOO_MANY,
                               f"tracks: {n} points exceed max_tracks={self.config.max_tracks}, frame skipped")
                    return None
                return ma.read_tracks(msg, max_points=self.config.max_tracks)
            if topic == "support_tracks":
                return ma.read_tracks(msg, max_points=MAX_SUPPORT_TRACKS)
            if topic == "camera_info":
                return (ma.camera_info_to_intrinsics(msg, self.config.intrinsics), frame_id)
            if topic == "image":
                if not self.config.use_image_support:
                    return _Unused()
                return _Framed(ma.image_to_gray(msg, max_pixels=MAX_IMAGE_PIXELS), frame_id)
            if topic == "depth":
                return _Framed(ma.depth_image_to_metres(msg, max_pixels=MAX_IMAGE_PIXELS), frame_id)
        except (ma.MessageError, TypeError, ValueError, AttributeError, OverflowError) as exc:
            self._bad(topic, f"{topic}: {exc}")
        return None

    def _dispatch(self, released: list[_Slot], dropped: list[_Slot]) -> None:
        for slot in dropped:
            self.counters.skip(dg.SKIP_INCOMPLETE)
            missing = [t for t in REQUIRED_TOPICS if t not in slot.parts]
            self._warn("warn", dg.SKIP_INCOMPLETE, f"frame {slot.stamp} has no {' / '.join(missing)}, dropped")
        in_use = self._sync.in_use()
        for slot in released:
            for t in in_use:
                if t not in slot.seen:
                    reason = dg.SKIP_LATE_OPTIONAL.format(topic=t)
                    self.counters.skip(reason)
                    self._warn("warn", reason, f"frame {slot.stamp} went on without {t}")
            work = self._assemble(slot)
            if work is not None:
                self._enqueue(work)

    def _assemble(self, slot: _Slot) -> _Work | None:
        intr, frame_id = slot.parts["camera_info"]
        self._camera.intrinsics(intr)
        h, w = int(intr.height), int(intr.width)
        if self._resolution is None:
            self._resolution = (h, w)
        elif self._resolution != (h, w):
            # a changed resolution is skipped; one that persists for RESOLUTION_SETTLE frames is a
            # new camera mode: it is adopted and the chain restarts
            self._res_streak = self._res_streak + 1 if self._res_candidate == (h, w) else 1
            self._res_candidate = (h, w)
            self.counters.skip(dg.SKIP_RESOLUTION)
            if self._res_streak < RESOLUTION_SETTLE:
                self._warn("warn", dg.SKIP_RESOLUTION, f"camera_info: resolution changed from "
                           f"{self._resolution[1]}x{self._resolution[0]} to {w}x{h}, frame {slot.stamp} skipped")
                return None
            self._log("warn", f"camera_info: {w}x{h} for {RESOLUTION_SETTLE} frames: adopted, chaining restarts")
            self._resolution, self._res_streak, self._res_candidate = (h, w), 0, None
            with self._cond:
                self._chain_broken = True
            return None
        else:
            self._res_streak, self._res_candidate = 0, None
        tr: ma.TrackArrays = slot.parts["tracks"]
        ok = valid_uv(tr.uv, h, w)  # (N,)
        if not ok.all():
            self.counters.skip(dg.SKIP_BAD_UV, int((~ok).sum()))
            self._warn("warn", dg.SKIP_BAD_UV, f"tracks: {int((~ok).sum())} points with NaN or out-of-image u/v "
                       f"at frame {slot.stamp}, treated as occluded")
        ids, uv, vis = tr.ids[ok], tr.uv[ok], tr.vis[ok]
        support = slot.parts.get("support_tracks")
        if support is not None:
            sok = valid_uv(support.uv, h, w)
            if not sok.all():
                self.counters.skip(dg.SKIP_BAD_SUPPORT_UV, int((~sok).sum()))
                support = ma.TrackArrays(support.ids[sok], support.uv[sok], support.vis[sok])
        gray = self._registered(slot, "image", frame_id)
        if gray is not None and gray.shape != (h, w):
            self.counters.skip(dg.SKIP_IMAGE_SIZE)
            self._warn("warn", dg.SKIP_IMAGE_SIZE, f"image: {gray.shape[1]}x{gray.shape[0]} differs from "
                       f"camera_info {w}x{h}, ignored")
            gray = None
        depth = self._registered(slot, "depth", frame_id)
        if depth is not None and depth.shape != (h, w):
            self.counters.skip(dg.SKIP_DEPTH_SIZE)
            self._warn("warn", dg.SKIP_DEPTH_SIZE, f"depth: {depth.shape[1]}x{depth.shape[0]} differs from "
                       f"camera_info {w}x{h}, ignored")
            depth = None
        return _Work(slot.stamp, slot.arrival, frame_id, intr.K, h, w, ids, uv, vis, support, gray, depth)

    def _registered(self, slot: _Slot, topic: str, camera_frame: str) -> np.ndarray | None:
        """The image / depth array of a frame, None where absent or (strict_frame_id) in another frame (counted)."""
        part = slot.parts.get(topic)
        if not isinstance(part, _Framed):
            return None
        if not same_frame(camera_frame, part.frame_id):
            reason = SKIP_FRAME_ID.format(topic=topic)
            self.counters.skip(reason)
            use = "used anyway (strict_frame_id false)" if not self.config.strict_frame_id else "ignored"
            self._warn("warn", reason, f"{topic}: frame_id '{part.frame_id}' is not camera_info's '{camera_frame}' "
                       f"at frame {slot.stamp} (it must be registered to the tracks' image), {use}")
            if self.config.strict_frame_id:
                return None
        return part.data

    def _enqueue(self, work: _Work) -> None:
        if self._worker is None:  # inline: the caller's thread does the work now (nothing queues up)
            if work is not _RESTART:
                self.counters.add("frames_in")
            with self._cond:
                reset, self._chain_broken = self._chain_broken, False
            self._handle(work, reset)
            return
        with self._cond:
            if self.config.blocking:
                while len(self._queue) >= self.config.queue_size and not self._closed:
                    self._cond.wait(0.1)
            elif len(self._queue) >= self.config.queue_size:
                victim = next((w for w in self._queue if w is not _RESTART), None)
                if victim is not None:
                    self._queue.remove(victim)
                    self._chain_broken = True
                    self.counters.add("dropped_work")
                    self._warn("warn", "dropped_work", "the model falls behind: oldest queued frame dropped, "
                               "chaining restarts at the next window")
            self._queue.append(work)
            if work is not _RESTART:
                self.counters.add("frames_in")
            self.counters.set("queue_depth", len(self._queue))
            self._cond.notify_all()

    # ------------------------------------------------------------------------------ worker side
    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._queue and not self._closing:
                    self._cond.wait()
                if not self._queue:
                    return
                work = self._queue.popleft()
                reset, self._chain_broken = self._chain_broken, False
                self._busy = True
                self.counters.set("queue_depth", len(self._queue))
                self._cond.notify_all()
            try:
                self._handle(work, reset)
            finally:
                with self._cond:
                    self._busy = False
                    self._cond.notify_all()

    def _handle(self, work: Any, reset: bool) -> None:
        """One queue item (a frame or the restart marker); never raises."""
        try:
            if work is _RESTART:
                self._new_lifter()
                return
            if reset:
                self._reset_chain()
            self._process(work)
        except Exception as exc:  # noqa: BLE001 - the worker must survive anything
            self.counters.skip(dg.SKIP_WORKER_ERROR)
            at = f"frame {work.stamp}" if work is not _RESTART else "a stream restart"
            self._warn("error", dg.SKIP_WORKER_ERROR, f"model step failed at {at}: "
                       f"{type(exc).__name__}: {exc}; chaining restarts")
            self._safe_reset()

    def _new_lifter(self) -> None:
        """End the current stream (its frames are output) and continue with a fresh lifter."""
        try:
            self._emit(self.lifter.flush())
        finally:
            if self.lifter_factory is not None:
                self.lifter = self.lifter_factory()
            self._lk.reset()
            self._last_out = None
            self._meta.clear()

    def _reset_chain(self) -> None:
        self.lifter.reset_chain()
        self._lk.reset()
        self.counters.add("chain_resets")

    def _safe_reset(self) -> None:
        try:
            self._reset_chain()
        except Exception as exc:  # noqa: BLE001
            self._log("error", f"reset_chain failed: {type(exc).__name__}: {exc}")

    def _support_of(self, work: _Work) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if work.support is not None:
            self._set_source("support_tracks")
            return work.support.ids, work.support.uv, work.support.vis
        if work.gray is not None and self.config.use_image_support:
            self._set_source("image")
            sf = self._lk.step(work.gray)
            return sf.ids, sf.uv, sf.vis
        if not self._warned_fallback:
            self._warned_fallback = True
            self._log("warn", "neither support_tracks nor image: the query tracks serve as supporting tracks")
        self._set_source("query")
        return work.ids, work.uv, work.vis

    def _set_source(self, src: str) -> None:
        if src != self._support_source:
            self._support_source = src
            self.counters.set("support_source", src)

    def _frame_input(self, work: _Work) -> Any:
        from model.windows import FrameInput

        s_ids, s_uv, s_vis = self._support_of(work)
        return FrameInput(stamp_ns=work.stamp, K=work.K, height=work.height, width=work.width,
                          ids=work.ids, uv=work.uv, vis=work.vis, support_ids=s_ids, support_uv=s_uv,
                          support_vis=s_vis, depth=work.depth)

    def _process(self, work: _Work) -> None:
        fi = self._frame_input(work)
        self._meta[work.stamp] = (work.arrival, work.frame_id)
        t0 = time.perf_counter()
        outs = self.lifter.push(fi)
        if outs:
            self.counters.window_latency((time.perf_counter() - t0) * 1e3)
        self._emit(outs)

    def _emit(self, outs: list) -> None:
        for out in outs:
            stamp = int(out.stamp_ns)
            arrival, frame_id = self._meta.pop(stamp, (None, ""))
            if self._last_out is not None and stamp <= self._last_out:
                self.counters.skip("output_out_of_order")
                continue
            self._last_out = stamp
            try:
                self.on_output(out, frame_id)
            except Exception as exc:  # noqa: BLE001
                self.counters.skip("output_error")
                self._warn("error", "output_error", f"publishing frame {stamp} failed: {type(exc).__name__}: {exc}")
                continue
            self.counters.add("frames_out")
            if arrival is not None:
                self.counters.io_latency((time.monotonic() - arrival) * 1e3)
        # frames the lifter will never output (dropped inside a reset chain) must not pile up
        if len(self._meta) > 4 * (self.config.window + self.config.queue_size):
            for s in sorted(self._meta)[: len(self._meta) - 2 * self.config.window]:
                self._meta.pop(s, None)

    # ------------------------------------------------------------------------------ lifecycle
    def reconfigure(self, **changes: Any) -> None:
        """Change the run-time fields of the configuration (max_tracks, queue_size, strict_frame_id);
        ValueError with a one-line reason, and nothing changed, when the result is unusable. A queue
        longer than a new queue_size loses its oldest frames (counted as dropped work)."""
        allowed = {"max_tracks", "queue_size", "strict_frame_id"}
        bad = set(changes) - allowed
        if bad:
            raise ValueError(f"cannot change {', '.join(sorted(bad))} while running")
        cfg = dataclasses.replace(self.config, **changes)
        cfg.validate()
        with self._cond:
            self.config = cfg
            while len(self._queue) > cfg.queue_size:
                victim = next((w for w in self._queue if w is not _RESTART), None)
                if victim is None:
                    break
                self._queue.remove(victim)
                self._chain_broken = True
                self.counters.add("dropped_work")
            self.counters.set("queue_depth", len(self._queue))
            self._cond.notify_all()

    def stats(self) -> dg.PipelineStats:
        return self.counters.snapshot()

    def wait_idle(self, timeout: float | None = None) -> bool:
        """Block until the queue is empty and the worker is idle (True) or `timeout` passes."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while self._queue or self._busy:
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    return False
                self._cond.wait(left if left is not None else 0.1)
        return True

    def close(self, flush: bool = True, timeout: float | None = None) -> CloseReport:
        """Stop; with `flush`, release pending frames, drain the queue and flush the lifter."""
        report = CloseReport()
        if self._closed:
            return report
        with self._sync_lock:
            if flush:
                released, dropped = self._sync.release(everything=True)
                self._dispatch(released, dropped)
                report.pending_dropped += len(dropped)
            else:
                report.pending_dropped += len(self._sync.pending)
                self._sync.pending.clear()
            self.counters.set("pending_frames", 0)
        with self._cond:
            if not flush:
                report.pending_dropped += sum(1 for w in self._queue if w is not _RESTART)
                self._queue.clear()
            self._closing = True
            self._cond.notify_all()
        if self._worker is not None:
            self._worker.join(timeout)
        if flush and (self._worker is None or not self._worker.is_alive()):
            try:
                outs = self.lifter.flush()
            except Exception as exc:  # noqa: BLE001
                self._log("error", f"final flush failed: {type(exc).__name__}: {exc}")
                outs = []
            before = self.counters.snapshot().frames_out
            self._emit(outs)
            report.flushed = self.counters.snapshot().frames_out - before
        report.pending_dropped += len(self._meta)
        self._meta.clear()
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        return report


class _Unused:
    """Marker payload: the topic arrived but is not used (image with use_image_support off)."""


class _Framed(NamedTuple):
    """Payload of `image` / `depth`: the array and the message's frame_id (checked against camera_info's)."""

    data: np.ndarray
    frame_id: str


_RESTART = object()  # work-queue marker: the stream restarted (stamps jumped back)
