"""`StreamingLifter`: the online state machine shared by the node, replay and bench
(frames in, decided frames out; Eq. 9 chaining and causal metric depth as it goes).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from seurat_ros.config import DEFAULTS
from seurat_ros.model.lifting.fusion import CausalFusion, FusionParams, lookahead_init
from seurat_ros.model.geometry import bilinear_sample, lift_points
from seurat_ros.model.lifting.chaining import (advance_chain, check_anchor, check_window_stride, link_index,
                                               ratio_at, rereference, start_chain)
from seurat_ros.model.lifting.predictor import Predictor
from seurat_ros.model.lifting.rotation import check_intrinsics
from seurat_ros.model.lifting.scale import CausalScaler, scale_offline
from seurat_ros.model.lifting.support import (fill_empty_cells, prepare_window, queries_as_support,
                                              select_support_grid, sorted_unique)


METRICS = ("causal", "causal_median", "offline", "none")
MAX_TRACKS = 1 << 20
MAX_PIXELS = 1 << 26


@dataclass
class FrameInput:
    """One frame for `StreamingLifter.push` (arrays are validated and converted by `validate_frame`)."""

    stamp_ns: int
    K: np.ndarray                      # (3, 3)
    height: int
    width: int
    ids: np.ndarray                    # (N,) uint32 query track ids
    uv: np.ndarray                     # (N, 2) float32 pixels (tracker's estimate also when occluded)
    vis: np.ndarray                    # (N,) bool
    support_ids: np.ndarray | None = None  # (M,) uint32 dense tracks; None: queries serve (queries_as_support)
    support_uv: np.ndarray | None = None   # (M, 2)
    support_vis: np.ndarray | None = None  # (M,)
    depth: np.ndarray | None = None        # (H, W) float32 metres (NaN invalid), any resolution
    meta: object = None                    # opaque: carried untouched to this frame's FrameOutput.meta


@dataclass
class FrameOutput:
    stamp_ns: int
    ids: np.ndarray                    # (N,) uint32, every query track known at the frame, ascending
    uv: np.ndarray                     # (N, 2) float32 the tracker's position (last known if missing)
    ratio: np.ndarray                  # (N,) float32 d(t) / d(first frame of the track)
    visible: np.ndarray                # (N,) bool
    xyz: np.ndarray | None = None      # (N, 3) float32 metres (NaN: no estimate yet); None without depth
    meta: object = None                # the frame's FrameInput.meta, untouched

    def finite_points(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(ids (n,), xyz (n, 3), visible (n,)) of the tracks with a finite point: what `points`
        publishes (a track without a depth estimate yet is left out)."""
        if self.xyz is None:
            raise ValueError("this frame has no metric points (no depth)")
        ok = np.isfinite(self.xyz).all(axis=1)
        return self.ids[ok], self.xyz[ok], self.visible[ok]


def depth_use(depth: np.ndarray | None, height: int, width: int, metric: str = "causal",
              other_size: bool = True) -> str | None:
    """The one depth-resolution policy: how the metric step uses a frame's depth image. "same" -
    sampled at the tracks' (u, v); "scaled" - an image of another resolution, sampled at (u, v)
    scaled to it (the lifter's own rule, `other_size`); None - not used (no depth, metric "none",
    or another resolution where `other_size` is false: the node's pipeline ignores a depth that is
    not the size of camera_info's image, since it cannot be registered to it)."""
    if depth is None or metric == "none":
        return None
    if tuple(depth.shape[:2]) == (int(height), int(width)):
        return "same"
    return "scaled" if other_size else None


def _as_ids(x, name: str) -> np.ndarray:
    a = np.asarray(x)
    if a.ndim != 1:
        raise ValueError(f"{name} must be 1-D, got shape {a.shape}")
    if a.size and a.dtype.kind not in "ui":
        raise ValueError(f"{name} must be integers, got {a.dtype}")
    if a.size and (int(a.min()) < 0 or int(a.max()) > 0xFFFFFFFF):
        raise ValueError(f"{name} must fit in uint32")
    a = a.astype(np.uint32)
    if sorted_unique(a).size != a.size:
        raise ValueError(f"{name} has duplicate ids")
    return a


def _as_uv(x, n: int, name: str) -> np.ndarray:
    a = np.asarray(x)
    if a.shape != (n, 2):
        raise ValueError(f"{name} must be ({n}, 2), got {a.shape}")
    if a.size and a.dtype.kind not in "fiu":
        raise ValueError(f"{name} must be numeric, got {a.dtype}")
    a = a.astype(np.float32)
    if not np.isfinite(a).all():
        raise ValueError(f"{name} must be finite")
    return a


def _as_vis(x, n: int, name: str) -> np.ndarray:
    a = np.asarray(x)
    if a.shape != (n,):
        raise ValueError(f"{name} must be ({n},), got {a.shape}")
    if a.size and a.dtype.kind not in "biu":
        raise ValueError(f"{name} must be bool, got {a.dtype}")
    return a.astype(bool)


def validate_frame(f: FrameInput) -> FrameInput:
    """A checked copy of `f` with canonical dtypes; ValueError with a one-line reason otherwise."""
    if not isinstance(f, FrameInput):
        raise ValueError(f"expected a FrameInput, got {type(f).__name__}")
    try:
        stamp = int(f.stamp_ns)
        height, width = int(f.height), int(f.width)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"stamp_ns, height and width must be integers: {exc}") from None
    if not (0 < height <= 1 << 16 and 0 < width <= 1 << 16):
        raise ValueError(f"image size {width}x{height} out of range")
    K = check_intrinsics(f.K)
    ids = _as_ids(f.ids, "ids")
    n = ids.size
    if n > MAX_TRACKS:
        raise ValueError(f"{n} query tracks exceed the limit {MAX_TRACKS}")
    uv = _as_uv(f.uv, n, "uv")
    vis = _as_vis(f.vis, n, "vis")
    given = [x is not None for x in (f.support_ids, f.support_uv, f.support_vis)]
    s_ids = s_uv = s_vis = None
    if any(given):
        if not all(given):
            raise ValueError("support_ids, support_uv and support_vis must be given together")
        s_ids = _as_ids(f.support_ids, "support_ids")
        if s_ids.size > MAX_TRACKS:
            raise ValueError(f"{s_ids.size} supporting tracks exceed the limit {MAX_TRACKS}")
        s_uv = _as_uv(f.support_uv, s_ids.size, "support_uv")
        s_vis = _as_vis(f.support_vis, s_ids.size, "support_vis")
    depth = None
    if f.depth is not None:
        d = np.asarray(f.depth)
        if d.ndim != 2 or d.shape[0] < 1 or d.shape[1] < 1 or d.size > MAX_PIXELS:
            raise ValueError(f"depth must be a non-empty (H, W) image, got shape {d.shape}")
        if d.dtype.kind != "f":
            raise ValueError(f"depth must be float metres (convert 16UC1 millimetres first), got {d.dtype}")
        depth = d.astype(np.float32, copy=False)
    return FrameInput(stamp, K, height, width, ids, uv, vis, s_ids, s_uv, s_vis, depth, f.meta)


@dataclass
class _Frame:
    """A buffered frame (internal)."""

    t: int                      # frame index since the last reset
    stamp: int
    K: np.ndarray
    height: int
    width: int
    slots: np.ndarray           # (n,) slots of the tracks present in the input
    uv: np.ndarray              # (n, 2)
    vis: np.ndarray             # (n,)
    s_ids: np.ndarray | None    # (m,) sorted support ids
    s_uv: np.ndarray | None
    s_vis: np.ndarray | None
    known: np.ndarray           # (k,) slots known at this frame, by ascending id
    out_ids: np.ndarray         # (k,)
    out_uv: np.ndarray          # (k, 2)
    out_vis: np.ndarray         # (k,)
    samples: np.ndarray | None  # (k,) metric depth at out_uv (NaN invalid / not visible)
    ratio: np.ndarray | None = None  # (k,) once decided
    meta: object = None              # FrameInput.meta


class StreamingLifter:
    """Online Seurat: per-frame query tracks in, final per-frame ratios (and metric points) out.

    Windows of `window` frames start every `stride` frames (frame indices count from the
    first push, or from the last reset). Window k runs when frame kS+W-1 arrives; frames
    kS..kS+S-1 are then final (Eq. 9: the last window containing them decided them) and are
    returned, in order, once each: the latency is at most W-1 frames. `flush()` ends the
    stream: pending frames are decided by the last window that ran when it covers them, else by
    one last window padded by repeating the last frame (as `chain_windows` does offline).

    Tracks. A track is a query from the first frame it appears in (its ratio is 1 there). A
    track missing from a frame's input is occluded there (its last position is kept). A track
    not seen for more than `max_missing` frames is ended: it is no longer output, its state is
    freed once its frames are out, and its id, if it comes back, starts a new query.

    Support. Per window, `grid` x `grid` supporting tracks are chosen at the window's first
    frame from that frame's `support_*` tracks and followed through the window by id; without
    support tracks (None) the query tracks serve as support (`support.queries_as_support`, the
    one rule of that fallback, which the pipeline and the offline reference rely on too).

    Metric (`FrameOutput.xyz`, only for frames that carry `depth`; which depth: `depth_use`): "causal" - the chained
    ratios fused frame by frame with the depth samples (`seurat_ros.model.lifting.fusion.CausalFusion`
    with `fusion`, default the fitted "mono" preset), for the live node; "causal_median" -
    Eq. 10 on the visible run so far (latest `max_run` frames; the earlier node's estimator,
    for comparison); "offline" - Eq. 10 on whole runs: every frame is held until `flush()`
    (memory grows with the stream; for bench); "none" - no xyz. xyz is NaN for a track that
    has no estimate yet (`FrameOutput.finite_points` leaves it out).

    Window, stride, grid, metric and `anchor` (the chain passes through frame S + a of each window,
    `chaining.rereference`) default to the node's (`seurat_ros.config.LifterConfig`).
    `FrameInput.meta` (anything: the caller's metadata of the frame) comes back untouched as the
    frame's `FrameOutput.meta`.

    `reset_chain()` (after dropped frames): the pending frames are finished as by `flush()`
    and returned by the next `push`/`flush`; then everything restarts as a new stream: window
    indices restart at the next pushed frame and every track is a new query from its next
    appearance (ratio 1 there, new scale runs). Ids, positions and stamps carry on unchanged.
    """

    def __init__(self, predictor: Predictor, window: int = DEFAULTS.window, stride: int = DEFAULTS.stride,
                 grid: int = DEFAULTS.support_grid, metric: str = DEFAULTS.metric, max_missing: int = 150,
                 max_run: int = 256, fusion: "FusionParams | None" = None, anchor: int = DEFAULTS.chain_anchor):
        self.window, self.stride = check_window_stride(window, stride)
        if self.window < 2:
            raise ValueError("window must be >= 2")
        if not 1 <= int(grid) <= 256:
            raise ValueError(f"grid={grid} must be in 1..256")
        if metric not in METRICS:
            raise ValueError(f"metric must be one of {', '.join(METRICS)}, got {metric!r}")
        if int(max_missing) < self.window:
            raise ValueError(f"max_missing={max_missing} must be >= window ({self.window})")
        self.predictor = predictor
        self.grid = int(grid)
        self.metric = metric
        self.max_missing = int(max_missing)
        self.max_run = int(max_run)
        self.fusion = fusion if fusion is not None else FusionParams.preset("mono")
        self.anchor = check_anchor(self.window, self.stride, anchor)
        self.link = link_index(self.window, self.stride, self.anchor)
        self.windows_run = 0
        self._queued: list[FrameOutput] = []
        self._last_stamp: int | None = None
        self._new_stream()

    # -------------------------------------------------------------------------- public API
    def push(self, frame: FrameInput) -> list[FrameOutput]:
        f = validate_frame(frame)
        if self._last_stamp is not None and f.stamp_ns <= self._last_stamp:
            raise ValueError(f"stamp {f.stamp_ns} is not after the previous frame's {self._last_stamp}")
        self._last_stamp = f.stamp_ns
        self._buffer.append(self._ingest(f))
        out = self._take_queued()
        if self._t - 1 == self._win_start + self.window - 1:
            try:
                out += self._run_window(final=False)
            except Exception:
                # the model failed: the pending frames are lost, the stream restarts cleanly
                self._new_stream()
                raise
        return out

    def flush(self) -> list[FrameOutput]:
        out = self._take_queued()
        try:
            out += self._finish()
        finally:
            self._new_stream()
        return out

    def reset_chain(self) -> None:
        try:
            self._queued += self._finish()
        finally:
            self._new_stream()

    def state_size(self) -> dict[str, int]:
        """Sizes of the internal state (for memory checks and diagnostics)."""
        return {
            "buffered_frames": len(self._buffer),
            "held_frames": len(self._held),
            "slot_capacity": int(self._ids.size),
            "active_tracks": int(self._act_ids.size),
            "used_slots": int(self._used.sum()),
        }

    # ---------------------------------------------------------------------------- internals
    def _new_stream(self) -> None:
        self._t = 0                   # next frame index
        self._win_start = 0           # first frame of the next window (k*S)
        self._k = 0                   # index of the next window
        self._buffer: list[_Frame] = []
        self._held: list[tuple[_Frame, np.ndarray]] = []  # offline metric: (frame, uids)
        self._last_win: tuple[int, np.ndarray, np.ndarray, np.ndarray] | None = None
        self._act_ids = np.zeros(0, np.uint32)     # (K,) ids of the active tracks, ascending
        self._act_slots = np.zeros(0, np.int64)    # (K,) their slots
        cap = 0
        self._ids = np.zeros(cap, np.uint32)
        self._uid = np.zeros(cap, np.int64)
        self._first = np.zeros(cap, np.int64)
        self._last_seen = np.zeros(cap, np.int64)
        self._retired_at = np.zeros(cap, np.int64)
        self._used = np.zeros(cap, bool)
        self._last_uv = np.zeros((cap, 2), np.float32)
        self._carry_vis = np.zeros((cap, 2), np.float32)
        self._carry_known = np.zeros((cap, 2), np.float32)
        self._base = np.zeros(cap, np.float64)
        self._free: list[int] = []
        self._next_uid = 0
        if self.metric == "causal_median":
            self._scaler = CausalScaler(self.max_run, np.float32)   # ratios and samples are float32 here
        else:
            self._scaler = CausalFusion(self.fusion)

    def _take_queued(self) -> list[FrameOutput]:
        out, self._queued = self._queued, []
        return out

    def _grow(self) -> None:
        old = self._ids.size
        cap = max(64, 2 * old)
        def ext(a: np.ndarray, fill) -> np.ndarray:
            b = np.full((cap,) + a.shape[1:], fill, a.dtype)
            b[:old] = a
            return b
        self._ids = ext(self._ids, 0)
        self._uid = ext(self._uid, -1)
        self._first = ext(self._first, 0)
        self._last_seen = ext(self._last_seen, 0)
        self._retired_at = ext(self._retired_at, np.iinfo(np.int64).max)
        self._used = ext(self._used, False)
        self._last_uv = ext(self._last_uv, np.nan)
        self._carry_vis = ext(self._carry_vis, np.nan)
        self._carry_known = ext(self._carry_known, np.nan)
        self._base = ext(self._base, np.nan)
        self._free.extend(range(cap - 1, old - 1, -1))
        self._scaler.ensure(cap)

    def _new_slot(self, track_id: int, t: int) -> int:
        if not self._free:
            self._grow()
        s = self._free.pop()
        self._ids[s] = track_id
        self._uid[s] = self._next_uid
        self._next_uid += 1
        self._first[s] = t
        self._last_seen[s] = t
        self._retired_at[s] = np.iinfo(np.int64).max
        self._used[s] = True
        self._last_uv[s] = np.nan
        self._carry_vis[s] = np.nan
        self._carry_known[s] = np.nan
        self._base[s] = np.nan
        self._scaler.clear(np.array([s]))
        return s

    def _ingest(self, f: FrameInput) -> _Frame:
        t = self._t
        self._t += 1
        # slots of the frame's tracks: active ones by a sorted lookup, new ones get a slot
        pos = np.searchsorted(self._act_ids, f.ids)                     # (n,)
        hit = pos < self._act_ids.size
        hit[hit] = self._act_ids[pos[hit]] == f.ids[hit]
        slots = np.full(f.ids.size, -1, np.int64)
        slots[hit] = self._act_slots[pos[hit]]
        new = np.flatnonzero(~hit)
        for j in new.tolist():
            slots[j] = self._new_slot(int(f.ids[j]), t)
        if new.size:
            ids = np.concatenate([self._act_ids, f.ids[new]])
            order = np.argsort(ids, kind="stable")
            self._act_ids, self._act_slots = ids[order], np.concatenate([self._act_slots, slots[new]])[order]
        self._last_seen[slots] = t
        self._last_uv[slots] = f.uv
        # end tracks not seen for too long
        gone = t - self._last_seen[self._act_slots] > self.max_missing
        if gone.any():
            self._retired_at[self._act_slots[gone]] = t
            self._act_ids, self._act_slots = self._act_ids[~gone], self._act_slots[~gone]
        known = self._act_slots                                          # (k,) by ascending id
        out_vis = np.zeros(known.size, bool)
        pos = np.searchsorted(self._ids[known], f.ids)  # present tracks are known
        out_vis[pos] = f.vis
        out_uv = self._last_uv[known].copy()
        samples = None
        use = depth_use(f.depth, f.height, f.width, self.metric)
        if use is not None:
            samples = np.full(known.size, np.nan, np.float32)
            d = f.depth
            uv = out_uv[out_vis].astype(np.float64)
            if use == "scaled":  # a depth image of another resolution
                uv = (uv + 0.5) * np.array([d.shape[1] / f.width, d.shape[0] / f.height]) - 0.5
            samples[out_vis] = bilinear_sample(d, uv)
        s_ids = s_uv = s_vis = None
        if f.support_ids is not None:
            order = np.argsort(f.support_ids, kind="stable")
            s_ids, s_uv, s_vis = f.support_ids[order], f.support_uv[order], f.support_vis[order]
        return _Frame(t, f.stamp_ns, f.K, f.height, f.width, slots, f.uv, f.vis, s_ids, s_uv, s_vis,
                      known, self._ids[known].copy(), out_uv, out_vis, samples, meta=f.meta)

    # -- one window --------------------------------------------------------------------------
    def _window_inputs(self, frames: list[_Frame]):
        """Dense inputs of the window over `frames` (W frames; padding repeats the last)."""
        w = len(frames)
        q = sorted_unique(np.concatenate([fr.known for fr in frames]))  # (N,) slots, sorted
        n = q.size
        uv = np.zeros((w, n, 2), np.float32)
        vis = np.zeros((w, n), bool)
        present = np.zeros((w, n), bool)
        for j, fr in enumerate(frames):
            p = np.searchsorted(q, fr.slots)
            uv[j, p], vis[j, p], present[j, p] = fr.uv, fr.vis, True
        q_uv, q_vis = prepare_window(uv, vis, present, self._carry_vis[q], self._carry_known[q])
        f0 = frames[0]
        s_uv = s_vis = None
        if f0.s_ids is not None and f0.s_ids.size:
            sel = fill_empty_cells(select_support_grid(f0.s_uv, f0.s_vis, np.ones(f0.s_ids.size, bool),
                                                       f0.height, f0.width, self.grid))
            sel = sel[sel >= 0]
            if sel.size:
                sid = f0.s_ids[sel]                                         # (M,) ids to follow
                m = sid.size
                suv = np.zeros((w, m, 2), np.float32)
                svis = np.zeros((w, m), bool)
                skn = np.zeros((w, m), bool)
                for j, fr in enumerate(frames):
                    if fr.s_ids is None or fr.s_ids.size == 0:
                        continue
                    p = np.minimum(np.searchsorted(fr.s_ids, sid), fr.s_ids.size - 1)
                    hit = fr.s_ids[p] == sid
                    suv[j, hit], svis[j, hit], skn[j, hit] = fr.s_uv[p[hit]], fr.s_vis[p[hit]], True
                s_uv, s_vis = prepare_window(suv, svis, skn)
        if s_uv is None and n:
            s_uv, s_vis = queries_as_support(q_uv, q_vis, present[0], f0.height, f0.width, self.grid)
        return q, q_uv, q_vis, s_uv, s_vis, uv, vis, present

    def _run_window(self, final: bool) -> list[FrameOutput]:
        """Run window k over the buffer; decide its frames; advance the chain."""
        k, lo = self._k, self._win_start
        frames = self._buffer[: self.window]
        real = len(frames)
        frames = frames + [frames[-1]] * (self.window - real)
        q, q_uv, q_vis, s_uv, s_vis, uv, vis, present = self._window_inputs(frames)
        f0 = frames[0]
        if q.size:
            lr = np.asarray(self.predictor.predict(q_uv, q_vis, s_uv, s_vis, f0.height, f0.width, K=f0.K),
                            dtype=np.float32)
            if lr.shape != (q.size, self.window):
                raise ValueError(f"predictor returned {lr.shape}, expected {(q.size, self.window)}")
            lr = rereference(lr, self.anchor)
        else:
            lr = np.zeros((0, self.window), np.float32)
        self.windows_run += 1
        n_dec = real if final else self.stride
        base = self._start(q, lr, lo, lo + (real if final else self.stride))
        out = self._decide(frames[:n_dec], q, lr, base, lo, ahead=frames[:real])
        self._last_win = (lo, q, lr, base.copy())
        if not final:
            self._base[q] = advance_chain(base, lr[:, self.link])
            self._advance_carry(uv[: self.stride], vis[: self.stride], present[: self.stride], q)
            self._buffer = self._buffer[self.stride:]
            self._win_start += self.stride
            self._k += 1
            self._free_retired()
        else:
            self._buffer = []
        return out

    def _start(self, q: np.ndarray, lr: np.ndarray, lo: int, hi: int) -> np.ndarray:
        """Start the chain of tracks whose first frame is decided by this window ([lo, hi))."""
        first = self._first[q]
        start = np.isnan(self._base[q]) & (first < hi)
        base = start_chain(self._base[q], lr, start, first - lo)
        self._base[q] = base
        return base

    def _decide(self, frames: list[_Frame], q: np.ndarray, lr: np.ndarray, base: np.ndarray, lo: int,
                ahead: list[_Frame] | None = None) -> list[FrameOutput]:
        out: list[FrameOutput] = []
        for fr in frames:
            p = np.searchsorted(q, fr.known)
            fr.ratio = ratio_at(base[p], lr[p, fr.t - lo])
            out += self._emit(fr, *self._lookahead(fr, ahead or [], q, lr, base, lo))
        return out

    def _lookahead(self, fr: _Frame, ahead: list[_Frame], q: np.ndarray, lr: np.ndarray, base: np.ndarray,
                   lo: int) -> tuple[np.ndarray | None, ...]:
        """The causal fusion's look-ahead at `fr` (`fusion.lookahead_init`): samples at `fr` and at the
        window's later frames (already received), carried back by the window's ratios. Returns
        (init, init_var), the start of tracks without an estimate, and, with `publish_ahead`,
        (ahead, ahead_var), what the published depth of the others also weighs (later frames
        only); a pair is (None, None) when no track needs it."""
        none = (None, None, None, None)
        if self.metric != "causal":
            return none
        has = self._scaler.has(fr.known)
        need = np.ones_like(has) if self.fusion.publish_ahead else ~has      # the columns gathered
        cols = np.flatnonzero(need)
        if cols.size == 0:
            return none
        later = [fr] + [g for g in ahead if g.t > fr.t and g.samples is not None]  # row 0: this frame
        slots = fr.known[cols]
        p = np.searchsorted(q, slots)                                    # the window's tracks
        ratio = np.full((len(later), cols.size), np.nan)
        vis = np.zeros((len(later), cols.size), bool)
        samples = np.full((len(later), cols.size), np.nan)
        for i, g in enumerate(later):
            order = np.argsort(g.known, kind="stable")
            j = np.minimum(np.searchsorted(g.known, slots, sorter=order), g.known.size - 1)
            hit = g.known[order[j]] == slots
            j = order[j[hit]]
            if g.samples is not None:
                samples[i, hit], vis[i, hit] = g.samples[j], g.out_vis[j]
            ratio[i, hit] = ratio_at(base[p[hit]], lr[p[hit], g.t - lo])
        out: list[np.ndarray | None] = []
        for after, which in ((False, ~has[cols]), (True, has[cols] & self.fusion.publish_ahead)):
            sub = np.flatnonzero(which)                                  # lookahead_init is per column
            if sub.size == 0:
                out += [None, None]
                continue
            est, var = lookahead_init(ratio[:, sub], vis[:, sub], samples[:, sub], 0, len(later), self.fusion,
                                      after=after)
            full_est, full_var = np.full(fr.known.size, np.nan), np.full(fr.known.size, np.inf)
            full_est[cols[sub]], full_var[cols[sub]] = est, var
            out += [full_est, full_var]
        return tuple(out)

    def _advance_carry(self, uv: np.ndarray, vis: np.ndarray, present: np.ndarray, q: np.ndarray) -> None:
        """Last visible / known positions of the window's tracks after its first S frames."""
        for j in range(uv.shape[0]):
            v, p = vis[j] & present[j], present[j]
            self._carry_vis[q[v]] = uv[j, v]
            self._carry_known[q[p]] = uv[j, p]

    def _free_retired(self) -> None:
        """Free slots of ended tracks once none of their frames is pending."""
        done = np.flatnonzero(self._used & (self._retired_at <= self._win_start))
        if done.size == 0:
            return
        self._used[done] = False
        self._base[done] = np.nan
        self._scaler.clear(done)
        self._free.extend(done.tolist())

    def _finish(self) -> list[FrameOutput]:
        """End of stream: decide the pending frames (see class docstring)."""
        out: list[FrameOutput] = []
        if self._buffer:
            last = self._buffer[-1].t
            if self._last_win is not None and last <= self._last_win[0] + self.window - 1:
                lo, q, lr, base_prev = self._last_win
                # tracks first seen in the pending frames start in that window
                first = self._first[q]
                start = np.isnan(base_prev) & (first <= last)
                base = start_chain(base_prev, lr, start, first - lo)
                out += self._decide(self._buffer, q, lr, base, lo, ahead=self._buffer)
                self._buffer = []
            else:
                out += self._run_window(final=True)
        if self.metric == "offline":
            out += self._finish_offline()
        return out

    # -- outputs -------------------------------------------------------------------------------
    def _emit(self, fr: _Frame, init: np.ndarray | None = None, init_var: np.ndarray | None = None,
              ahead: np.ndarray | None = None, ahead_var: np.ndarray | None = None) -> list[FrameOutput]:
        if self.metric == "offline":
            self._held.append((fr, self._uid[fr.known].copy()))
            return []
        xyz = None
        if self.metric in ("causal", "causal_median"):
            samples = fr.samples if fr.samples is not None else np.full(fr.known.size, np.nan)
            est = (self._scaler.step(fr.known, fr.ratio, fr.out_vis, samples, init, init_var, ahead, ahead_var)
                   if self.metric == "causal" else self._scaler.step(fr.known, fr.ratio, fr.out_vis, samples))
            if fr.samples is not None:
                z = est if self.metric == "causal" else est * fr.ratio
                xyz = lift_points(fr.out_uv, z, fr.K)
        return [FrameOutput(fr.stamp, fr.out_ids, fr.out_uv, fr.ratio, fr.out_vis, xyz, fr.meta)]

    def _finish_offline(self) -> list[FrameOutput]:
        held, self._held = self._held, []
        if not held:
            return []
        uids = np.unique(np.concatenate([u for _, u in held]))
        t, n = len(held), uids.size
        ratio = np.full((t, n), np.nan)
        vis = np.zeros((t, n), bool)
        samples = np.full((t, n), np.nan)
        cols = []
        for i, (fr, u) in enumerate(held):
            c = np.searchsorted(uids, u)
            cols.append(c)
            ratio[i, c], vis[i, c] = fr.ratio, fr.out_vis
            if fr.samples is not None:
                samples[i, c] = fr.samples
        scale = scale_offline(ratio, vis, samples)
        out = []
        for i, (fr, _u) in enumerate(held):
            xyz = lift_points(fr.out_uv, scale[i, cols[i]] * fr.ratio, fr.K) if fr.samples is not None else None
            out.append(FrameOutput(fr.stamp, fr.out_ids, fr.out_uv, fr.ratio, fr.out_vis, xyz, fr.meta))
        return out
