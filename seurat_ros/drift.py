"""Static drift: how far the chained ratio of a point that does not move wanders from 1.

A static point has a true ratio of 1 for as long as it is tracked; the chained ratio (Eq. 9)
accumulates every window's error, so |log ratio| after many frames measures drift directly.

- `synthetic_static_drift(method, ...)`: static-camera scenes of the synthetic world's test
  split (families "static" and "studio", tracks only, the tracker-noise family), long enough
  for `after` frames; static points are the query tracks on the room (not on an object) seen
  from frame 0 whose reported track never sticks to another surface. The figure is |log ratio|
  at frame `after`.
- `bag_static_drift(path, ...)`: a replay bag of a real clip (no truth): static points are the
  tracks whose image position stays within `max_motion_px` of their first position for at
  least `min_frames` frames; the figure is |log ratio| at their last frame.

`python -m seurat_ros.drift OUT.mcap` prints the bag figure (docs/real_clips.md);
`seurat bench --static-drift` prints the synthetic one.
"""
from __future__ import annotations

import argparse
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

STATIC_FAMILIES = ("static", "studio")


@dataclass
class Drift:
    """|log ratio| of static points: median, 90th percentile, how many points, over how many frames."""

    median: float
    p90: float
    points: int
    frames: int
    signed_median: float = float("nan")   # median log ratio: > 0 drifts away, < 0 towards the camera

    def row(self) -> str:
        signed = f", signed median {self.signed_median:+.4f}" if np.isfinite(self.signed_median) else ""
        return (f"median |log ratio| {self.median:.4f}, 90th percentile {self.p90:.4f}{signed} "
                f"({self.points} static points, after {self.frames} frames)")


def summarise(log_ratio: np.ndarray, frames: int) -> Drift:
    """Drift of static points from their log ratios (signed)."""
    a = np.asarray(log_ratio, dtype=np.float64)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return Drift(float("nan"), float("nan"), 0, frames)
    return Drift(float(np.median(np.abs(a))), float(np.percentile(np.abs(a), 90)), int(a.size), frames,
                 float(np.median(a)))


def static_mask(scene) -> np.ndarray:
    """(N,) bool: queries on the static room, seen from frame 0, never stuck to another surface."""
    obj = np.asarray(scene.meta["query_obj"])
    swap = np.asarray(scene.meta.get("query_swap_frame", np.full(obj.shape, -1)))
    return (obj == -1) & (np.asarray(scene.query_first) == 0) & (swap < 0)


def synthetic_static_drift(ratio_of: Callable, n_scenes: int = 6, after: int = 100,
                           progress: bool = True) -> Drift:
    """`ratio_of(scene) -> (T, N) ratio` on `n_scenes` static-camera test scenes of after+1 frames."""
    from seurat_ros.model.synth import SceneConfig, make_scene, scene_seeds

    seeds = scene_seeds("test", n_scenes)
    vals = []
    for i, seed in enumerate(tqdm(seeds, desc="static drift", unit="scene", disable=not progress)):
        fam = STATIC_FAMILIES[i % len(STATIC_FAMILIES)]
        sc = make_scene(seed, SceneConfig.varied(render=False, num_frames=after + 1, num_queries=256, family=fam))
        ratio = np.asarray(ratio_of(sc), dtype=np.float64)
        keep = static_mask(sc) & np.asarray(sc.query.alive[after], bool)
        vals.append(np.log(ratio[after, keep]))
    return summarise(np.concatenate(vals) if vals else np.zeros(0), after)


def bag_static_drift(path, min_frames: int = 100, max_motion_px: float = 1.5) -> Drift:
    """Static points of a replay bag: image position within `max_motion_px` of the first one for
    at least `min_frames` frames; |log ratio| at their last frame."""
    from seurat_ros.scene_bag import read_predictions

    pred = read_predictions(path)
    present = np.isfinite(pred.ratio)                                 # (T, N)
    vals, spans = [], []
    for n in range(pred.ids.shape[0]):
        t = np.flatnonzero(present[:, n])
        if t.size < min_frames or t[-1] - t[0] + 1 < min_frames:
            continue
        uv = pred.uv[t, n]
        if np.max(np.linalg.norm(uv - uv[0], axis=-1)) > max_motion_px:
            continue
        vals.append(float(np.log(pred.ratio[t[-1], n])))
        spans.append(int(t[-1] - t[0]))
    return summarise(np.asarray(vals), int(np.median(spans)) if spans else 0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m seurat_ros.drift",
                                 description="static drift of a replay bag (points that do not move in the image)")
    ap.add_argument("bag", help="output of seurat replay (/depth_ratios)")
    ap.add_argument("--min-frames", type=int, default=100, help="frames a static track lasts at least (default 100)")
    ap.add_argument("--max-motion", type=float, default=1.5, help="pixels it moves at most (default 1.5)")
    args = ap.parse_args(argv)
    from seurat_ros.cli import run_guarded

    def report() -> int:
        print(bag_static_drift(args.bag, args.min_frames, args.max_motion).row())
        return 0

    return run_guarded("seurat_ros.drift", report)


if __name__ == "__main__":
    raise SystemExit(main())
