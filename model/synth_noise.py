"""What a point tracker does to true tracks: the tracker-noise family of the synthetic world.

`TrackerNoise` holds the strengths; with `randomize` each scene draws its own strengths
uniformly from [0, value] (`TrackerNoise.draw`), so the world covers good and bad trackers
rather than one setting. The effects, each optional:

- jitter: per-frame Gaussian position noise (x3 while occluded);
- drift: a per-track random walk from the query / spawn frame;
- region drift: a random walk shared by all tracks that start in the same cell of a 3 x 3
  partition of the image (a tracker's error is correlated in space: low texture, motion blur);
- jumps at occlusion: a track that re-appears after an occlusion carries a new, lasting offset;
- sticking / identity swaps (`stick_to_neighbours`): a track that gets occluded (or, rarely, at
  any frame) goes on following the surface that is visible nearest to it: the occluder, or a
  neighbour; its truth stays the original point;
- visibility flips and track loss (alive false for good from the loss on).

Shapes: T frames, M tracks; uv (T, M, 2) pixels, vis / alive (T, M) bool.
"""
from __future__ import annotations

from dataclasses import dataclass, fields, replace

import numpy as np

REGION_CELLS = 3


@dataclass
class TrackerNoise:
    """Tracker-noise strengths. `TrackerNoise.oracle()` disables all; `family()` is the training mix."""

    jitter_px: float = 0.5
    drift_px_per_frame: float = 0.05
    vis_flip_prob: float = 0.02
    lost_prob_per_frame: float = 0.003
    region_drift_px_per_frame: float = 0.0
    occlusion_jump_px: float = 0.0
    swap_prob: float = 0.0            # per track: probability of sticking to another surface
    randomize: bool = False           # each scene draws every strength uniformly from [0, value]
    enabled: bool = True

    @classmethod
    def oracle(cls) -> "TrackerNoise":
        return cls(enabled=False)

    @classmethod
    def family(cls) -> "TrackerNoise":
        """The family the model is trained and benchmarked on: every effect, strengths per scene."""
        return cls(jitter_px=1.2, drift_px_per_frame=0.15, vis_flip_prob=0.05, lost_prob_per_frame=0.006,
                   region_drift_px_per_frame=0.1, occlusion_jump_px=3.0, swap_prob=0.08, randomize=True)

    def strengths(self) -> dict[str, float]:
        return {f.name: float(getattr(self, f.name)) for f in fields(self) if f.name not in ("randomize", "enabled")}

    def draw(self, rng: np.random.Generator) -> "TrackerNoise":
        """The concrete strengths of one scene (itself when not randomized)."""
        if not self.randomize or not self.enabled:
            return self
        return replace(self, randomize=False, **{k: v * float(rng.uniform()) for k, v in self.strengths().items()})


def validate_noise(n: TrackerNoise) -> None:
    for name, v in n.strengths().items():
        if not (np.isfinite(v) and v >= 0.0):
            raise ValueError(f"tracker_noise.{name} must be finite and >= 0, got {v}")
    if n.vis_flip_prob > 1.0 or n.lost_prob_per_frame > 1.0 or n.swap_prob > 1.0:
        raise ValueError("tracker_noise probabilities must be <= 1")


def _region_of(uv0: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """(M,) index of the 3 x 3 image cell of first positions uv0 (M, 2)."""
    H, W = hw
    cx = np.clip((np.nan_to_num(uv0[:, 0]) + 0.5) * REGION_CELLS // max(W, 1), 0, REGION_CELLS - 1)
    cy = np.clip((np.nan_to_num(uv0[:, 1]) + 0.5) * REGION_CELLS // max(H, 1), 0, REGION_CELLS - 1)
    return (cy * REGION_CELLS + cx).astype(np.int64)


def apply_tracker_noise(uv: np.ndarray, vis: np.ndarray, alive: np.ndarray, first: np.ndarray,
                        noise: TrackerNoise, rng: np.random.Generator, hw: tuple[int, int] | None = None
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """True tracks -> what a point tracker would report (see the module docstring).

    first (M,) the query / spawn frame (kept exact and visible); `noise` must be concrete (drawn).
    Returns noisy (uv, vis, alive).
    """
    if not noise.enabled:
        return uv.copy(), vis.copy(), alive.copy()
    T, M = vis.shape
    t = np.arange(T)[:, None]
    after = t > first[None]                                             # (T, M)
    steps = rng.standard_normal(size=(T, M, 2), dtype=np.float32) * (noise.drift_px_per_frame * after[..., None])
    drift = np.cumsum(steps, axis=0)
    jit = rng.standard_normal(size=(T, M, 2), dtype=np.float32) * (noise.jitter_px * np.where(vis, 1.0, 3.0)[..., None])
    offset = drift + jit
    if noise.region_drift_px_per_frame > 0 and hw is not None:
        f0 = np.clip(first, 0, T - 1)
        region = _region_of(uv[f0, np.arange(M)], hw)
        walk = np.cumsum(rng.standard_normal(size=(T, REGION_CELLS ** 2, 2)) * noise.region_drift_px_per_frame, 0)
        shared = walk[:, region] - walk[f0, region][None]                # 0 at each track's first frame
        offset = offset + shared.astype(np.float32)
    if noise.occlusion_jump_px > 0:
        reappear = vis & ~np.concatenate([np.ones((1, M), bool), vis[:-1]], 0) & after
        jumps = rng.standard_normal(size=(T, M, 2)).astype(np.float32) * noise.occlusion_jump_px * reappear[..., None]
        offset = offset + np.cumsum(jumps, 0)
    uv_n = uv + offset * after[..., None]
    lost_ev = (rng.random((T, M), dtype=np.float32) < noise.lost_prob_per_frame) & after & alive
    lost = np.cumsum(lost_ev, axis=0) > 0
    alive_n = alive & ~lost
    flip = (rng.random((T, M), dtype=np.float32) < noise.vis_flip_prob) & after
    vis_n = (vis ^ flip) & alive_n
    uv_n = np.where(alive_n[..., None], uv_n, np.nan).astype(np.float32)
    return uv_n, vis_n, alive_n


def stick_to_neighbours(uv: np.ndarray, vis: np.ndarray, alive: np.ndarray, first: np.ndarray,
                        other_uv: np.ndarray, other_vis: np.ndarray, prob: float, rng: np.random.Generator
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Tracks that stick to the surface visible nearest to them (occluders, neighbours).

    With probability `prob` a track swaps: at the frame it first gets occluded after its first
    frame (or, when it never is, at a random frame), it takes the nearest track of `other_*`
    visible there and from then on moves (and is seen) as that one does. Returns the reported
    (uv, vis) and swap (M,) int: the frame of the swap, -1 for tracks that never swap.
    """
    T, M = vis.shape
    uv, vis = uv.copy(), vis.copy()
    swap = np.full(M, -1, dtype=np.int64)
    if prob <= 0 or M == 0 or other_uv.shape[1] == 0:
        return uv, vis, swap
    t = np.arange(T)[:, None]
    occl = alive & ~vis & (t > first[None])
    cand = np.flatnonzero(rng.random(M) < prob)
    for m in cand:
        occ_t = np.flatnonzero(occl[:, m])
        if occ_t.size:
            ts = int(occ_t[0])
        else:
            live = np.flatnonzero(alive[:, m] & (np.arange(T) > first[m]))
            if live.size == 0:
                continue
            ts = int(rng.choice(live))
        ok = other_vis[ts] & np.isfinite(other_uv[ts]).all(-1)
        if not ok.any() or not np.isfinite(uv[ts, m]).all():
            continue
        d = np.linalg.norm(other_uv[ts] - uv[ts, m], axis=-1)
        d[~ok] = np.inf
        j = int(np.argmin(d))
        if d[j] > 12.0:
            continue
        anchor = uv[ts, m].copy()
        follow = other_uv[ts:, j] - other_uv[ts, j]
        live = alive[ts:, m] & np.isfinite(follow).all(-1)
        uv[ts:, m] = np.where(live[:, None], anchor + np.nan_to_num(follow), uv[ts:, m])
        vis[ts:, m] = other_vis[ts:, j] & alive[ts:, m]
        swap[m] = ts
    return uv, vis, swap
