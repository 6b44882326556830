"""Frame synchronisation of the lifter's inputs (CONTRACT §1): which messages make up a frame.

A frame is the `tracks` message of one stamp. The other topics are matched to it:

- `support_tracks`: exact stamp (the same tracker makes both);
- `depth`, `image`: the nearest stamp within `slop` ns (0: exact);
- `camera_info`: its own stamp if it came, else the cached one: the latest received with a stamp
  not after the frame (the earliest when all are later), so a driver that publishes it once, or a
  lost camera_info, is served.

Waiting. A frame is released, once and in stamp order, when every topic *in use* has settled
for it: it has that topic's message, or the topic has already delivered a stamp beyond it (one
publisher delivers in order, so its match will not come). An optional topic is in use while it
has delivered anything (also a late or unmatched message) within the last `max_pending` frames;
`camera_info` is in use while it comes per frame (one of the last three frames released had its
own, or one came late): a frame then waits for its own until a newer one or the next frame's
`tracks` arrive, and takes the cached one after. So a topic that starts late, pauses, or lags its tracks by a few frames is
waited for again as soon as it delivers, and a message for a frame still pending is used. Until
the first release a frame also waits for a newer stamp on any topic and for every topic of
`expected()` (topics with a publisher, or with messages in the bag) to deliver once, while at
most `START_WAIT_FRAMES` frames wait (a topic up to three frames behind its tracks). At most
`max_pending` frames wait: beyond that the oldest is released with what it has.

Skips (reported through `skip(reason, topic, stamp)`): `duplicate_stamp` (a second message of a
topic for a frame that has one), `late_{topic}` (for a frame already released without it; the
topic is back in use), `out_of_order_stamp` (older than the last released frame and matching
none), `unmatched_{topic}` (an optional message no frame took), `stamp_jump` (a frame far ahead of
the stream that nothing confirmed). A frame released without `tracks` data (malformed) or without
any camera_info is returned in `dropped`.

Restarts. `tracks` stamps that go back and keep advancing are a new pass of the stream (a looping
bag, a restarted camera): `RESTART_AFTER` of them, or two when they go back to before the
stream's first frame (a loop shorter than `RESTART_AFTER` frames). The old-stamped messages seen
meanwhile are held; `add` then answers "restart" and `restart()` hands them back, to be fed to the
fresh stream, so no frame of the new pass is lost. A single frame far ahead of the stream (more
than `FORWARD_JUMP_FRAMES` frame intervals and `FORWARD_JUMP_MIN_NS`) is held aside until a later
frame confirms the jump; otherwise it is dropped (`stamp_jump`) after `max_pending` frames.

Not thread-safe: the pipeline holds its lock around every call.
"""
from __future__ import annotations

import bisect
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable

from seurat_ros.diagnostics import (
    SKIP_DUPLICATE, SKIP_LATE, SKIP_OUT_OF_ORDER, SKIP_STAMP_JUMP, SKIP_UNMATCHED,
)

REQUIRED_TOPICS: tuple[str, ...] = ("tracks", "camera_info")
OPTIONAL_TOPICS: tuple[str, ...] = ("support_tracks", "image", "depth")
INPUT_TOPICS: tuple[str, ...] = REQUIRED_TOPICS + OPTIONAL_TOPICS
SLOP_TOPICS: tuple[str, ...] = ("image", "depth")   # matched within `slop`; the others exactly

RESTART_AFTER = 5                # advancing old `tracks` stamps that make a new pass of the stream
START_WAIT_FRAMES = 4            # the first frame waits for an expected topic while at most this many frames wait
FORWARD_JUMP_FRAMES = 20         # a stamp this many frame intervals ahead is held until confirmed ...
FORWARD_JUMP_MIN_NS = 1_000_000_000  # ... and at least this far ahead
CAMERA_INFO_HISTORY = 64         # camera_info messages kept for the cache
RECENT_FRAMES = 256              # released frames remembered (late / duplicate messages)
HOLD_MESSAGES = 16 * len(INPUT_TOPICS)  # old-stamped messages held while a restart may be under way



@dataclass
class Slot:
    """One frame: its `tracks` stamp, the monotonic time of its first message, the parts matched."""

    stamp: int
    arrival: float
    parts: dict[str, Any] = field(default_factory=dict)
    seen: set[str] = field(default_factory=set)       # topics that delivered (also malformed ones)
    match: dict[str, int] = field(default_factory=dict)  # topic -> stamp of the message matched
    cached_camera_info: bool = False                 # camera_info came from the cache


@dataclass
class _Msg:
    topic: str
    stamp: int
    payload: Any
    now: float
    counted: str | None = None   # skip reason it was counted under (held messages)


class FrameSync:
    """See the module docstring. `add` returns (status, released, dropped)."""

    def __init__(self, max_pending: int = 8, slop_ns: int = 0,
                 skip: Callable[[str, str, int], None] | None = None,
                 expected: Callable[[], Iterable[str]] | None = None) -> None:
        self.max_pending = int(max_pending)
        self.slop_ns = max(0, int(slop_ns))
        self._skip_cb = skip
        self._expected = expected
        self._reset()

    def _reset(self) -> None:
        self.pending: dict[int, Slot] = {}
        self.last_released: int | None = None
        self.first_released: int | None = None
        self.released_any = False
        self._recent: dict[int, set[str]] = {}             # released stamp -> topics it had
        self._recent_order: deque[int] = deque()
        self._buffers: dict[str, list[_Msg]] = {t: [] for t in OPTIONAL_TOPICS}  # before their tracks
        self._ci: list[tuple[int, Any]] = []               # camera_info history, sorted by stamp
        self._ci_stamps_seen: set[int] = set()
        self.max_stamp: dict[str, int] = {}                # per topic, newest stamp delivered
        self._last_seen_index: dict[str, int] = {}         # per topic, frame counter when it last delivered
        self._ci_own: deque[bool] = deque(maxlen=3)        # whether the last frames released had their own camera_info
        self._frames = 0                                    # tracks frames created so far
        self._last_tracks: int | None = None
        self._intervals: deque[int] = deque(maxlen=16)
        self._back_streak = 0
        self._back_first: int | None = None
        self._back_last: int | None = None
        self._held: deque[_Msg] = deque(maxlen=HOLD_MESSAGES)
        self._jump: list[_Msg] = []                        # a forward-jumped frame's messages
        self._jump_age = 0

    def _skip(self, reason: str, topic: str, stamp: int) -> str:
        if self._skip_cb is not None:
            self._skip_cb(reason, topic, stamp)
        return reason

    def _slop(self, topic: str) -> int:
        return self.slop_ns if topic in SLOP_TOPICS else 0

    # ------------------------------------------------------------------------------ queries
    def in_use(self) -> tuple[str, ...]:
        """Topics a pending frame waits for (tracks always; camera_info while it comes per frame)."""
        out = ["tracks"]
        if any(self._ci_own):
            out.append("camera_info")
        out += [t for t in OPTIONAL_TOPICS
                if t in self._last_seen_index and self._frames - self._last_seen_index[t] <= self.max_pending]
        return tuple(out)

    def restart(self) -> list[_Msg]:
        """Forget the stream (a new pass begins); returns the held messages to feed to the new one.

        Pending frames must have been released first (`release(everything=True)`)."""
        held = list(self._held)
        self._reset()
        return held

    # ------------------------------------------------------------------------------ input
    def add(self, topic: str, stamp: int, payload: Any, now: float) -> tuple[str, list[Slot], list[Slot]]:
        """Status is ok | late | duplicate | out_of_order | unmatched | held | restart."""
        msg = _Msg(topic, int(stamp), payload, now)
        if self._jump and self._belongs_to_jump(msg):
            self._jump.append(msg)
            return "held", [], []
        if topic == "tracks":
            return self._add_tracks(msg)
        status = self._add_other(msg)
        released, dropped = self.release()
        return status, released, dropped

    def _belongs_to_jump(self, m: _Msg) -> bool:
        return m.topic != "tracks" and abs(m.stamp - self._jump[0].stamp) <= self._slop(m.topic)

    def _old(self, m: _Msg, status: str, counted: str | None) -> tuple[str, list[Slot], list[Slot]]:
        m.counted = counted
        self._held.append(m)
        return status, [], []

    def _add_tracks(self, m: _Msg) -> tuple[str, list[Slot], list[Slot]]:
        if self.last_released is not None and m.stamp <= self.last_released:
            advancing = self._back_last is not None and m.stamp > self._back_last
            if advancing:
                self._back_streak += 1
            else:
                self._back_streak, self._back_first = 1, m.stamp
            self._back_last = m.stamp
            before_start = self.first_released is not None and self._back_first <= self.first_released
            if self._back_streak >= RESTART_AFTER or (self._back_streak >= 2 and before_start):
                self._held.append(m)
                return "restart", [], []
            if m.stamp in self._recent:
                return self._old(m, "duplicate", self._skip(SKIP_DUPLICATE, "tracks", m.stamp))
            return self._old(m, "out_of_order", self._skip(SKIP_OUT_OF_ORDER, "tracks", m.stamp))
        if m.stamp in self.pending and "tracks" in self.pending[m.stamp].seen:
            self._skip(SKIP_DUPLICATE, "tracks", m.stamp)
            return "duplicate", [], []
        # a new frame: the stream goes on (old-stamped messages held so far were stale)
        self._back_streak, self._back_first, self._back_last = 0, None, None
        self._held.clear()
        if self._jump:
            if m.stamp > self._jump[0].stamp:          # the jump is confirmed: that frame is real
                jumped, self._jump = self._jump, []
                for j in jumped:
                    if j.topic == "tracks":
                        self._new_frame(j)
                    else:
                        self._add_other(j)
            else:
                self._jump_age += 1
                if self._jump_age >= self.max_pending:
                    self._skip(SKIP_STAMP_JUMP, "tracks", self._jump[0].stamp)
                    self._jump = []
        elif self._is_forward_jump(m.stamp):
            self._jump, self._jump_age = [m], 0
            return "held", [], []
        self._new_frame(m)
        return ("ok", *self.release())

    def _is_forward_jump(self, stamp: int) -> bool:
        if self._last_tracks is None or len(self._intervals) < 4:
            return False
        ivs = sorted(self._intervals)
        median = ivs[len(ivs) // 2]
        return stamp - self._last_tracks > max(FORWARD_JUMP_MIN_NS, FORWARD_JUMP_FRAMES * median)

    def _new_frame(self, m: _Msg) -> None:
        slot = self.pending.get(m.stamp)
        if slot is None:
            slot = self.pending[m.stamp] = Slot(m.stamp, m.now)
        slot.seen.add("tracks")
        if m.stamp in self._ci_stamps_seen:
            slot.seen.add("camera_info")
        if m.payload is not None:
            slot.parts["tracks"] = m.payload
        if self._last_tracks is not None and m.stamp > self._last_tracks:
            self._intervals.append(m.stamp - self._last_tracks)
        self._last_tracks = m.stamp if self._last_tracks is None else max(self._last_tracks, m.stamp)
        self._frames += 1
        self._delivered("tracks", m.stamp)
        for topic in OPTIONAL_TOPICS:   # messages that came before their tracks
            buf = self._buffers[topic]
            best = self._nearest([b.stamp for b in buf], m.stamp, self._slop(topic))
            if best is not None:
                b = buf.pop(best)
                self._put(slot, b)
            # what is older than this frame (beyond the slop) will never be matched: tracks come in order
            keep = []
            for b in buf:
                if b.stamp < m.stamp - self._slop(topic):
                    self._skip(SKIP_UNMATCHED.format(topic=topic), topic, b.stamp)
                else:
                    keep.append(b)
            self._buffers[topic] = keep

    @staticmethod
    def _nearest(stamps: list[int], stamp: int, slop: int) -> int | None:
        best, best_d = None, None
        for i, s in enumerate(stamps):
            d = abs(s - stamp)
            if d <= slop and (best_d is None or d < best_d):
                best, best_d = i, d
        return best

    def _put(self, slot: Slot, m: _Msg) -> None:
        slot.seen.add(m.topic)
        slot.match[m.topic] = m.stamp
        if m.payload is not None:
            slot.parts[m.topic] = m.payload

    def _delivered(self, topic: str, stamp: int) -> None:
        self.max_stamp[topic] = max(stamp, self.max_stamp.get(topic, stamp))
        self._last_seen_index[topic] = self._frames

    def _add_other(self, m: _Msg) -> str:
        if m.topic == "camera_info":
            return self._add_camera_info(m)
        slop = self._slop(m.topic)
        old = self.last_released is not None and m.stamp <= self.last_released
        self._delivered(m.topic, m.stamp)
        # 1. a pending frame within the slop that lacks this topic (the nearest)
        cands = [s for s in self.pending if abs(s - m.stamp) <= slop]
        free = [s for s in cands if m.topic not in self.pending[s].seen]
        if free:
            self._put(self.pending[min(free, key=lambda s: (abs(s - m.stamp), s))], m)
            return "ok"
        if any(self.pending[s].match.get(m.topic) == m.stamp for s in cands):
            self._skip(SKIP_DUPLICATE, m.topic, m.stamp)
            return "duplicate"
        # 2. a released frame within the slop
        near = [s for s in self._recent if abs(s - m.stamp) <= slop]
        if near:
            s = min(near, key=lambda s: (abs(s - m.stamp), s))
            if m.topic not in self._recent[s]:
                self._recent[s].add(m.topic)
                reason = self._skip(SKIP_LATE.format(topic=m.topic), m.topic, m.stamp)
                return self._old(m, "late", reason)[0] if old else "late"
            if old:
                return self._old(m, "duplicate", self._skip(SKIP_DUPLICATE, m.topic, m.stamp))[0]
        if old:
            return self._old(m, "out_of_order", self._skip(SKIP_OUT_OF_ORDER, m.topic, m.stamp))[0]
        # 3. before its tracks: wait for them
        buf = self._buffers[m.topic]
        if any(b.stamp == m.stamp for b in buf):
            self._skip(SKIP_DUPLICATE, m.topic, m.stamp)
            return "duplicate"
        buf.append(m)
        limit = 2 * self.max_pending + 4
        while len(buf) > limit:
            b = buf.pop(0)
            self._skip(SKIP_UNMATCHED.format(topic=m.topic), m.topic, b.stamp)
        return "ok"

    def _add_camera_info(self, m: _Msg) -> str:
        if self.last_released is not None and m.stamp <= self.last_released:
            if m.stamp in self._ci_stamps_seen:
                return self._old(m, "duplicate", self._skip(SKIP_DUPLICATE, "camera_info", m.stamp))[0]
            if m.stamp in self._recent:   # its frame went on with the cached one: wait for it from now on
                self._ci_stamps_seen.add(m.stamp)
                self._ci_own.append(True)
                if m.payload is not None:
                    self._remember_ci(m)
                reason = self._skip(SKIP_LATE.format(topic="camera_info"), "camera_info", m.stamp)
                return self._old(m, "late", reason)[0]
            return self._old(m, "out_of_order", self._skip(SKIP_OUT_OF_ORDER, "camera_info", m.stamp))[0]
        if m.stamp in self._ci_stamps_seen:
            self._skip(SKIP_DUPLICATE, "camera_info", m.stamp)
            return "duplicate"
        self._ci_stamps_seen.add(m.stamp)
        if len(self._ci_stamps_seen) > 2 * RECENT_FRAMES:   # bounded: the newest RECENT_FRAMES stamps stay
            self._ci_stamps_seen = set(sorted(self._ci_stamps_seen)[-RECENT_FRAMES:])
        self._delivered("camera_info", m.stamp)
        slot = self.pending.get(m.stamp)
        if slot is not None:
            slot.seen.add("camera_info")
        if m.payload is not None:
            self._remember_ci(m)
        return "ok"

    def _remember_ci(self, m: _Msg) -> None:
        bisect.insort(self._ci, (m.stamp, m.payload), key=lambda e: e[0])
        if len(self._ci) > CAMERA_INFO_HISTORY:
            self._ci.pop(0)

    def _camera_info_for(self, stamp: int) -> tuple[Any, bool]:
        """(payload, cached) of the camera_info that applies to a frame; (None, False) when none came."""
        if not self._ci:
            return None, False
        i = bisect.bisect_right(self._ci, stamp, key=lambda e: e[0])
        if i and self._ci[i - 1][0] == stamp:
            return self._ci[i - 1][1], False
        return (self._ci[i - 1][1] if i else self._ci[0][1]), True

    # ------------------------------------------------------------------------------ output
    def _settled(self, slot: Slot, topics: Iterable[str]) -> bool:
        for t in topics:
            if t in slot.seen:
                continue
            if t == "camera_info" and self._last_tracks is not None and self._last_tracks > slot.stamp:
                continue   # its own camera_info is waited for until the next frame's tracks; then the cache
            if self.max_stamp.get(t, None) is None or self.max_stamp[t] <= slot.stamp + self._slop(t):
                return False
        return True

    def _start_ready(self, slot: Slot) -> bool:
        """Before the first release: a newer stamp somewhere, and every expected topic delivered once."""
        if not (max(self.pending) > slot.stamp or any(s > slot.stamp for s in self.max_stamp.values())):
            return False
        if self._expected is None or len(self.pending) > START_WAIT_FRAMES:
            return True
        want = [t for t in self._expected() if t in OPTIONAL_TOPICS or t == "camera_info"]
        return all(t in self.max_stamp for t in want) and self._settled(
            slot, [t for t in want if t != "camera_info"])

    def release(self, everything: bool = False) -> tuple[list[Slot], list[Slot]]:
        released: list[Slot] = []
        dropped: list[Slot] = []
        while self.pending:
            stamp = min(self.pending)
            slot = self.pending[stamp]
            ready = self._settled(slot, self.in_use()) and bool(self._ci)
            if ready and not self.released_any:
                ready = self._start_ready(slot)
            if not (ready or everything or len(self.pending) > self.max_pending):
                break
            del self.pending[stamp]
            self._finish(slot)
            if "tracks" in slot.parts and "camera_info" in slot.parts:
                self.released_any = True
                if self.first_released is None:
                    self.first_released = stamp
                released.append(slot)
            else:
                dropped.append(slot)
        if everything:
            for topic, buf in self._buffers.items():
                for b in buf:
                    self._skip(SKIP_UNMATCHED.format(topic=topic), topic, b.stamp)
                buf.clear()
            if self._jump:
                self._skip(SKIP_STAMP_JUMP, "tracks", self._jump[0].stamp)
            self._jump = []
        return released, dropped

    def _finish(self, slot: Slot) -> None:
        ci, cached = self._camera_info_for(slot.stamp)
        if ci is not None:
            slot.parts["camera_info"] = ci
            slot.cached_camera_info = cached
        self._ci_own.append(ci is not None and not cached)
        self.last_released = slot.stamp
        self._recent[slot.stamp] = set(slot.seen) | ({"camera_info"} if ci is not None else set())
        self._recent_order.append(slot.stamp)
        while len(self._recent_order) > RECENT_FRAMES:
            self._recent.pop(self._recent_order.popleft(), None)
