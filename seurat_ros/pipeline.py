"""`LifterPipeline`: one object behind both the live `lifter` node and `seurat replay`.

messages --on_message(topic, msg)--> convert (msg_adapters) --> FrameSync (by header.stamp)
  --> ready frames in stamp order --> validate, assemble --> bounded work queue
  --> worker thread: supporting tracks (support_tracks | LK on image | none: the lifter's query
      fallback) --> StreamingLifter.push --> on_output(FrameOutput, frame_id), each frame once, in
      order. A frame's arrival time and frame_id travel through the lifter as its opaque
      `FrameInput.meta` (`FrameMeta`) and come back with its `FrameOutput`.

Synchronisation (`seurat_ros.sync.FrameSync`, see its docstring): a frame is the `tracks` message
of one stamp; `support_tracks` is matched exactly, `depth` and `image` within `sync_slop` seconds,
`camera_info` exactly or from the cache (the latest applies to later frames). An optional topic
that starts late, pauses or lags by a few frames is waited for again as soon as it delivers; a
stream that goes back in time restarts with every frame of its new pass kept.

Worker. In `blocking` mode (replay) the producer waits for queue room: nothing is dropped and
the result is deterministic. Otherwise, when the queue is full, the oldest queued frame is
dropped, the chain restarts at the next window (`StreamingLifter.reset_chain()`), and both are
counted. A message whose conversion fails in any way is a counted skip. With `inline` (replay) there is no worker thread: each released frame is processed in
the caller's thread before `on_message` returns, so reading the input and the model's CPU threads
take turns instead of competing for the cores. Nothing in here raises into the caller: every bad
input is logged (throttled) and counted in `stats()`.
"""
from __future__ import annotations

import dataclasses
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any, Callable, Protocol

import numpy as np

import seurat_ros.msg_adapters as ma
from seurat_ros import diagnostics as dg
from seurat_ros.camera_model import SKIP_FRAME_ID, CameraChecks, same_frame
from seurat_ros.config import DEFAULTS, LifterConfig
from seurat_ros.frame_parts import FrameMeta, Framed, Unused, Work, valid_uv
from seurat_ros.lk_support import LKSupportTracker
from seurat_ros.logs import Throttle, safe_log, stderr_log
from seurat_ros.model.lifting.streaming import FrameInput, depth_use
from seurat_ros.sync import INPUT_TOPICS, REQUIRED_TOPICS, FrameSync, Slot

MAX_SUPPORT_TRACKS = 1 << 16
MAX_IMAGE_PIXELS = 1 << 26  # 8192 x 8192
MAX_IMAGE_SIDE = 1 << 16    # the lifter's limit (seurat_ros.model.lifting.streaming.validate_frame)
RESOLUTION_SETTLE = 30      # frames of a new camera_info resolution before it is adopted


class Lifter(Protocol):
    """What the pipeline needs from `seurat_ros.model.lifting.streaming.StreamingLifter`."""

    def push(self, frame: Any) -> list: ...
    def flush(self) -> list: ...
    def reset_chain(self) -> None: ...


#: the pipeline's fields of `seurat_ros.config.LifterConfig` (their defaults, ranges and checks are its)
CONFIG_FIELDS = ("window", "stride", "support_grid", "max_tracks", "max_pending", "queue_size", "use_image_support",
                 "sync_slop", "intrinsics", "strict_frame_id")


@dataclass(frozen=True)
class PipelineConfig:
    window: int = DEFAULTS.window
    stride: int = DEFAULTS.stride
    support_grid: int = DEFAULTS.support_grid
    max_tracks: int = DEFAULTS.max_tracks            # query tracks per frame (checked before allocation)
    max_pending: int = DEFAULTS.max_pending          # incomplete frames held by the synchroniser
    queue_size: int = DEFAULTS.queue_size            # frames waiting for the model worker
    use_image_support: bool = DEFAULTS.use_image_support  # LK grid on `image` when `support_tracks` is not published
    blocking: bool = False            # replay: the producer waits, nothing is dropped
    inline: bool = False              # replay: each frame is processed in the caller's thread (no worker)
    log_period_s: float = 5.0         # throttle of repeated warnings (per reason)
    sync_slop: float = DEFAULTS.sync_slop            # seconds: depth / image matched to a frame within this (0: exact)
    intrinsics: str = DEFAULTS.intrinsics            # fx, fy, cx, cy from camera_info's P (K where P is zero) or "k"
    strict_frame_id: bool = DEFAULTS.strict_frame_id  # depth / image not in camera_info's frame: ignored (else used)

    @classmethod
    def from_config(cls, config: LifterConfig, **extra: Any) -> "PipelineConfig":
        """The pipeline's part of a lifter configuration; `extra`: blocking, inline, log_period_s."""
        return cls(**{name: getattr(config, name) for name in CONFIG_FIELDS}, **extra)

    def validate(self) -> None:
        """ValueError with a one-line reason for an unusable configuration."""
        DEFAULTS.replace(**{name: getattr(self, name) for name in CONFIG_FIELDS}).validate(CONFIG_FIELDS)


@dataclass
class CloseReport:
    flushed: int = 0          # frames output by the final flush
    pending_dropped: int = 0  # frames that were pending and not output (close(flush=False) or incomplete)


class LifterPipeline:
    """Frame synchronisation, validation, supporting tracks and the model worker.

    `lifter` is a `StreamingLifter` (anything with push / flush / reset_chain); `on_output(out,
    frame_id)` is called from the worker thread (inline: the caller's) with each final
    `FrameOutput`, once, in stamp order, and `frame_id` of that frame's camera_info.
    `log(level, text)` with level in debug / info / warn / error. `expected_topics()`: the input
    topics that have a publisher (node) or messages (replay); the first frame waits for them.
    """

    def __init__(self, lifter: Lifter, config: PipelineConfig,
                 on_output: Callable[[Any, str], None],
                 log: Callable[[str, str], None] = stderr_log,
                 lifter_factory: Callable[[], Lifter] | None = None,
                 expected_topics: Callable[[], Any] | None = None) -> None:
        config.validate()
        self.config = config
        self.lifter = lifter
        self.lifter_factory = lifter_factory
        self.on_output = on_output
        self._log = safe_log(log)
        self._warn = Throttle(self._log, config.log_period_s)
        self.counters = dg.PipelineCounters()
        self._sync = self._new_sync(expected_topics)
        self._sync_lock = threading.Lock()
        self._resolution: tuple[int, int] | None = None      # (height, width) fixed by the first frame
        self._res_candidate: tuple[int, int] | None = None
        self._res_streak = 0
        self._queue: deque[Work] = deque()
        self._cond = threading.Condition()
        self._closing = False
        self._closed = False
        self._chain_broken = False
        self._busy = False
        self._stream_open = False                              # frames given to the lifter since its last flush
        self._lk = LKSupportTracker(config.support_grid, config.window, config.stride)
        self._inside = 0                                       # frames given to the lifter and not output yet
        self._last_out: int | None = None
        self._support_source = "none"
        self._warned_fallback = False
        self._camera = CameraChecks(lambda text: self._log("warn", text))
        self._worker: threading.Thread | None = None
        if not config.inline:
            self._worker = threading.Thread(target=self._run, name="seurat-lifter-worker", daemon=True)
            self._worker.start()

    def _new_sync(self, expected: Callable[[], Any] | None) -> FrameSync:
        return FrameSync(self.config.max_pending, slop_ns=round(self.config.sync_slop * 1e9),
                         skip=self._sync_skip, expected=expected)

    def _sync_skip(self, reason: str, topic: str, stamp: int) -> None:
        self.counters.skip(reason)
        what = {dg.SKIP_DUPLICATE: "duplicate stamp, skipped",
                dg.SKIP_OUT_OF_ORDER: "older than the last frame, skipped",
                dg.SKIP_STAMP_JUMP: "far ahead of the stream and never confirmed, skipped"}.get(reason)
        if what is None:
            what = ("came after its frame was released (waited for from now on)" if reason.startswith("late_")
                    else "matched no frame, skipped")
        self._warn("warn", reason, f"{topic}: stamp {stamp} {what}")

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
        except Exception as exc:  # noqa: BLE001 - whatever the message is, it is a counted skip
            self._bad(topic, f"{topic}: no usable header ({exc})")
            return
        payload = self._convert(topic, msg, frame_id)
        with self._sync_lock:
            self._add(topic, stamp, payload, time.monotonic())
            self.counters.set("pending_frames", len(self._sync.pending))

    def _add(self, topic: str, stamp: int, payload: Any, now: float) -> None:
        """One message into the synchroniser (caller holds the sync lock)."""
        status, released, dropped = self._sync.add(topic, stamp, payload, now)
        if status == "restart":
            held = self._restart_stream(stamp)
            for m in held:  # the new pass's first messages, counted as old so far: they count now
                if m.counted:
                    self.counters.skip(m.counted, -1)
                status, released, dropped = self._sync.add(m.topic, m.stamp, m.payload, m.now)
                self._dispatch(released, dropped)
            return
        self._dispatch(released, dropped)

    def _restart_stream(self, stamp: int) -> list:
        """Stamps went back for good: finish the old stream (its pending frames are output), start a
        new one; returns the held messages of the new pass (caller holds the sync lock)."""
        released, dropped = self._sync.release(everything=True)
        self._dispatch(released, dropped)
        held = self._sync.restart()
        self.counters.add("stream_restarts")
        self._log("warn", f"tracks stamps went back to {stamp}: the stream restarts (a new pass of a looping "
                  f"bag or a restarted camera); its {sum(m.topic == 'tracks' for m in held)} frames so far are kept")
        self._resolution, self._res_candidate, self._res_streak = None, None, 0
        self._enqueue(_RESTART)
        return held

    def flush_idle(self, idle_s: float) -> bool:
        """End of stream after `idle_s` seconds without input: publish the frames still waiting (pending
        in the synchroniser or inside the lifter). True when something was flushed. The next frame
        starts a new chain."""
        last = self.counters.last_input()
        if self._closing or last is None or time.monotonic() - last < idle_s:
            return False
        with self._sync_lock:
            if not self._sync.pending and not self._stream_open:
                return False
            released, dropped = self._sync.release(everything=True)
            self._dispatch(released, dropped)
            self.counters.set("pending_frames", 0)
            self.counters.add("idle_flushes")
            self._enqueue(_END)
        return True

    def _bad(self, topic: str, text: str) -> None:
        reason = dg.SKIP_MALFORMED.format(topic=topic)
        self.counters.skip(reason)
        self._warn("warn", reason, text)

    def _convert(self, topic: str, msg: Any, frame_id: str) -> Any:
        """Payload of a message, or None (counted) when it is malformed in any way."""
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
                intr = ma.camera_info_to_intrinsics(msg, self.config.intrinsics)
                if max(intr.width, intr.height) > MAX_IMAGE_SIDE or intr.width * intr.height > MAX_IMAGE_PIXELS:
                    raise ma.MessageError(f"CameraInfo: {intr.width}x{intr.height} is out of range (sides up to "
                                          f"{MAX_IMAGE_SIDE}, at most {MAX_IMAGE_PIXELS} pixels)")
                return (intr, frame_id)
            if topic == "image":
                if not self.config.use_image_support:
                    return Unused()
                return Framed(ma.image_to_gray(msg, max_pixels=MAX_IMAGE_PIXELS), frame_id)
            if topic == "depth":
                return Framed(ma.depth_image_to_metres(msg, max_pixels=MAX_IMAGE_PIXELS), frame_id)
        except Exception as exc:  # noqa: BLE001 - every conversion error (cv2, numpy, ...) is a counted skip
            self._bad(topic, f"{topic}: {str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__}")
        return None

    def _dispatch(self, released: list[Slot], dropped: list[Slot]) -> None:
        for slot in dropped:
            self.counters.skip(dg.SKIP_INCOMPLETE)
            missing = [t for t in REQUIRED_TOPICS if t not in slot.parts]
            self._warn("warn", dg.SKIP_INCOMPLETE, f"frame {slot.stamp} has no {' / '.join(missing)}, dropped")
        in_use = self._sync.in_use()
        for slot in released:
            for t in in_use:
                if t not in slot.seen and t != "camera_info":
                    reason = dg.SKIP_LATE_OPTIONAL.format(topic=t)
                    self.counters.skip(reason)
                    self._warn("warn", reason, f"frame {slot.stamp} went on without {t}")
            if slot.cached_camera_info:
                self.counters.event(dg.EVENT_CAMERA_INFO_CACHED)
            for t, matched in slot.match.items():
                if matched != slot.stamp:
                    self.counters.event(dg.EVENT_SLOP_MATCH.format(topic=t))
            work = self._assemble(slot)
            if work is not None:
                self._enqueue(work)

    @staticmethod
    def _confirmed_by_images(slot: Slot, hw: tuple[int, int]) -> bool:
        """The frame's depth or image has size `hw` (and none has another size)."""
        sizes = [a.data.shape[:2] for a in (slot.parts.get("depth"), slot.parts.get("image"))
                 if isinstance(a, Framed)]
        return bool(sizes) and all(tuple(sz) == hw for sz in sizes)

    def _assemble(self, slot: Slot) -> Work | None:
        intr, frame_id = slot.parts["camera_info"]
        self._camera.intrinsics(intr)
        h, w = int(intr.height), int(intr.width)
        if self._resolution is None:
            self._resolution = (h, w)
        elif self._resolution != (h, w) and self._confirmed_by_images(slot, (h, w)):
            # the frame's own image / depth have the new size: a new camera mode, adopted at once
            self._log("warn", f"camera_info: resolution changed from {self._resolution[1]}x{self._resolution[0]} "
                      f"to {w}x{h}, as the frame's images: adopted, chaining restarts")
            self._resolution, self._res_streak, self._res_candidate = (h, w), 0, None
            with self._cond:
                self._chain_broken = True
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
        if depth is not None and depth_use(depth, h, w, other_size=False) is None:
            self.counters.skip(dg.SKIP_DEPTH_SIZE)
            self._warn("warn", dg.SKIP_DEPTH_SIZE, f"depth: {depth.shape[1]}x{depth.shape[0]} differs from "
                       f"camera_info {w}x{h}, ignored")
            depth = None
        for topic, used in (("support_tracks", support), ("image", gray), ("depth", depth)):
            if used is not None:
                self.counters.used(topic)
        return Work(slot.stamp, slot.arrival, frame_id, intr.K, h, w, ids, uv, vis, support, gray, depth)

    def _registered(self, slot: Slot, topic: str, camera_frame: str) -> np.ndarray | None:
        """The image / depth array of a frame, None where absent or (strict_frame_id) in another frame (counted)."""
        part = slot.parts.get(topic)
        if not isinstance(part, Framed):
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

    def _enqueue(self, work: Any) -> None:
        self._stream_open = not isinstance(work, _Marker)
        if self._worker is None:  # inline: the caller's thread does the work now (nothing queues up)
            if not isinstance(work, _Marker):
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
                victim = next((w for w in self._queue if not isinstance(w, _Marker)), None)
                if victim is not None:
                    self._queue.remove(victim)
                    self._chain_broken = True
                    self.counters.add("dropped_work")
                    self._warn("warn", "dropped_work", "the model falls behind: oldest queued frame dropped, "
                               "chaining restarts at the next window")
            self._queue.append(work)
            if not isinstance(work, _Marker):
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
            if isinstance(work, _Marker):
                self._new_lifter()
                return
            if reset:
                self._reset_chain()
            self._process(work)
        except Exception as exc:  # noqa: BLE001 - the worker must survive anything
            self.counters.skip(dg.SKIP_WORKER_ERROR)
            at = work.why if isinstance(work, _Marker) else f"frame {work.stamp}"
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
            self._inside = 0

    def _reset_chain(self) -> None:
        self.lifter.reset_chain()
        self._lk.reset()
        self.counters.add("chain_resets")

    def _safe_reset(self) -> None:
        try:
            self._reset_chain()
        except Exception as exc:  # noqa: BLE001
            self._log("error", f"reset_chain failed: {type(exc).__name__}: {exc}")

    def _support_of(self, work: Work) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None]:
        """The frame's supporting tracks: support_tracks, else LK on the image (`use_image_support`),
        else none: the lifter's query fallback (`seurat_ros.model.lifting.support.queries_as_support`)."""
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
        return None, None, None

    def _set_source(self, src: str) -> None:
        if src != self._support_source:
            self._support_source = src
            self.counters.set("support_source", src)

    def _frame_input(self, work: Work) -> Any:
        s_ids, s_uv, s_vis = self._support_of(work)
        return FrameInput(stamp_ns=work.stamp, K=work.K, height=work.height, width=work.width,
                          ids=work.ids, uv=work.uv, vis=work.vis, support_ids=s_ids, support_uv=s_uv,
                          support_vis=s_vis, depth=work.depth, meta=FrameMeta(work.arrival, work.frame_id))

    def _process(self, work: Work) -> None:
        fi = self._frame_input(work)
        self._inside += 1
        t0 = time.perf_counter()
        outs = self.lifter.push(fi)
        if outs:
            self.counters.window_latency((time.perf_counter() - t0) * 1e3)
        self._emit(outs)

    def _emit(self, outs: list) -> None:
        for out in outs:
            stamp = int(out.stamp_ns)
            self._inside = max(0, self._inside - 1)
            meta = out.meta if isinstance(out.meta, FrameMeta) else FrameMeta(None, "")
            arrival, frame_id = meta.arrival, meta.frame_id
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
                report.pending_dropped += sum(1 for w in self._queue if not isinstance(w, _Marker))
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
        report.pending_dropped += self._inside
        self._inside = 0
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        return report


class _Marker:
    """Work-queue marker: the lifter's stream ends here (its frames are output) and a fresh one begins."""

    def __init__(self, why: str) -> None:
        self.why = why


_RESTART = _Marker("a stream restart")     # stamps went back (a looping bag, a restarted camera)
_END = _Marker("an end of stream")         # no input for flush_after seconds
