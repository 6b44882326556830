"""Sliding windows and Eq. 9: per-window log ratios chained into the ratio to a track's first frame.

Shapes: N tracks, W window length, S stride, T frames.
"""
from __future__ import annotations

import numpy as np

from seurat_ros.config import DEFAULTS


def check_window_stride(window: int, stride: int) -> tuple[int, int]:
    window, stride = int(window), int(stride)
    if window < 1:
        raise ValueError(f"window={window} must be >= 1")
    if not 1 <= stride <= window:
        raise ValueError(f"stride={stride} must be in 1..window ({window})")
    return window, stride


def check_anchor(window: int, stride: int, anchor: int) -> int:
    """The chain anchor in effect: `anchor` within 0..W-1-S (the frames that two windows S apart
    share), so 0 when the windows do not overlap by more than one frame."""
    if int(anchor) < 0:
        raise ValueError(f"chain anchor={anchor} must be >= 0")
    return min(int(anchor), max(0, int(window) - 1 - int(stride)))


def link_index(window: int, stride: int, anchor: int = 0) -> int:
    """Local frame of window k through which the chain passes to window k+1.

    Frame S + a of window k is frame a of window k+1, a = `anchor` (`check_anchor`); a = 0 is
    the paper's Eq. 9 (frame S of window k is frame 0 of window k+1). With S == W the windows
    do not overlap: the link goes through the last frame, i.e. the one-frame step between
    windows is taken as no depth change (the only approximation; use S < W for exact chaining)."""
    return stride + check_anchor(window, stride, anchor) if stride < window else window - 1


def rereference(lr: np.ndarray, anchor: int) -> np.ndarray:
    """(N, W) log ratios to a window's frame 0 -> to its frame `anchor`.

    Why an anchor: the model's answer for a window's first frame may carry a bias of its own (the
    shipped weights of 2026-12-16: on static points of the static-camera test scenes about -0.0004
    in log ratio per window, the same whether the chain passes through frame 4, 6 or 7). Linked through frame 0 of every
    window it adds up window after window; linked through frames a and S + a, both away from the
    window's start, it cancels. The price: under camera motion the model's answers a few frames
    from its reference frame are noisier than the reference itself, and each join of two windows
    shows that (model/ablations/README.md, "Chain anchor")."""
    lr = np.asarray(lr, dtype=np.float32)
    return lr - lr[:, anchor:anchor + 1] if anchor else lr


def num_windows(num_frames: int, window: int, stride: int) -> int:
    """Windows a stream of T frames runs: the full windows k (kS + W <= T), plus one last
    window (padded by repeating the last frame) when frames after the last full window remain."""
    t = int(num_frames)
    if t <= 0:
        return 0
    full = (t - window) // stride + 1 if t >= window else 0
    if full == 0 or t > (full - 1) * stride + window:
        return full + 1
    return full


def decided_window(t: np.ndarray | int, stride: int, windows: int) -> np.ndarray:
    """The window that decides frame t: the last window containing it (Eq. 9's k)."""
    return np.minimum(np.asarray(t) // stride, windows - 1)


def chain_windows(
    log_ratios: list[np.ndarray],
    first: np.ndarray,
    known: np.ndarray,
    window: int,
    stride: int,
    anchor: int = DEFAULTS.chain_anchor,
) -> np.ndarray:
    """Eq. 9 offline: per-window log ratios -> (T, N) ratio of each track to its first frame.

    log_ratios[k] (N, W): window k (starting at frame k*S; the last one may be padded) predicted
    for all N tracks relative to its frame 0; K = len(log_ratios) must be
    `num_windows(T, W, S)`. first (N,) int: the track's first frame (ratio 1 there).
    known (T, N) bool: frames at which a ratio is wanted (NaN elsewhere and before `first`).

    Frame t is decided by window k = min(t // S, K-1): log r(t) = base_k + l^k[t - kS], where a
    track starts in window k0 = min(first // S, K-1) with base = -l^k0[first - k0 S] and
    base_{k+1} = base_k + l^k[link_index(W, S, a)], l^k re-referenced to its frame a
    (`rereference`, a = `check_anchor(W, S, anchor)`).
    """
    window, stride = check_window_stride(window, stride)
    known = np.asarray(known, dtype=bool)
    t_all, n = known.shape
    k_all = num_windows(t_all, window, stride)
    if len(log_ratios) != k_all:
        raise ValueError(f"{t_all} frames with W={window}, S={stride} need {k_all} windows, got {len(log_ratios)}")
    first = np.asarray(first, dtype=np.int64)
    if first.shape != (n,):
        raise ValueError(f"first must be ({n},), got {first.shape}")
    out = np.full((t_all, n), np.nan, np.float32)
    if t_all == 0 or n == 0:
        return out
    k0 = decided_window(np.clip(first, 0, t_all - 1), stride, k_all)  # (N,)
    base = np.full(n, np.nan, np.float64)
    anchor = check_anchor(window, stride, anchor)
    link = link_index(window, stride, anchor)
    ar = np.arange(n)
    for k in range(k_all):
        lr = np.asarray(log_ratios[k])
        if lr.shape != (n, window):
            raise ValueError(f"log_ratios[{k}] must be {(n, window)}, got {lr.shape}")
        lr = rereference(lr, anchor)            # float32, to frame a
        start = k0 == k
        base = start_chain(base, lr, start, first - k * stride)
        lo = k * stride
        hi = t_all if k == k_all - 1 else min(lo + stride, t_all)
        for t in range(lo, hi):
            sel = known[t] & (first <= t)
            out[t, sel] = ratio_at(base[sel], lr[ar[sel], t - lo])
        if k < k_all - 1:
            base = advance_chain(base, lr[:, link])
    return out


def start_chain(base: np.ndarray, lr: np.ndarray, start: np.ndarray, local_first: np.ndarray) -> np.ndarray:
    """Tracks `start` (N,) begin in this window at local frame `local_first` (N,): base = -l[first]."""
    base = base.copy()
    idx = np.flatnonzero(start)
    j = np.clip(local_first[idx], 0, lr.shape[1] - 1)
    base[idx] = -lr[idx, j].astype(np.float64)
    return base


def advance_chain(base: np.ndarray, lr_link: np.ndarray) -> np.ndarray:
    """base_{k+1} = base_k + l^k[link] (NaN bases, tracks not started yet, stay NaN)."""
    return base + lr_link.astype(np.float64)


def ratio_at(base: np.ndarray, lr: np.ndarray) -> np.ndarray:
    return np.exp(base + lr.astype(np.float64)).astype(np.float32)
