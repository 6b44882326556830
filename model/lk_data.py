"""Training windows whose supporting tracks come from the node's own Lucas-Kanade grid.

When no `support_tracks` topic is published, the lifter tracks its supporting grid on `/image`
(`seurat_ros.lk_support.LKSupportTracker`): grid-cell centres seeded at every window start,
pyramidal LK with a forward-backward check, a lost point reported occluded at its last good
position. Those tracks are not the synthetic world's dense tracks: LK slides on weak texture,
stops at occlusions, loses points at edges. For part of the training data (`DataConfig.p_lk`)
the window's supports are made the lifter's way, on the rendered images of the scene:

- images: rendering costs ~12 s a scene on a CPU against 0.1 s for the tracks-only scene, so
  the grey images of training scenes are rendered once into a cache directory
  (`build_cache`; `python -m seurat_ros.model.lk_data --out DIR --scenes N`), one
  `scene_<seed>.npz` per scene, and the tracks-only scene is made again from its seed at
  training time (the geometry does not depend on rendering);
- supports: one `LKSupportTracker` generation seeded at the window's first frame and tracked
  over the window, exactly what the lifter's grid gives that window;
- targets: the surface point each seed pixel sees at the window's first frame
  (`synth.surface_tracks`), followed over the window: its log depth ratio, its true position
  (auxiliary loss) and occlusion; not scored where LK has left it (visible LK position more
  than `LK_DEVIATION_PX` from the truth: LK follows another surface, as the tracker-noise
  family's sticking does for queries).

Shapes: W window, M = grid*grid supports, (T, H, W) grey images.
"""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

#: an LK support whose visible position is further than this from its true point is not scored
LK_DEVIATION_PX = 3.0
CACHE_VERSION = 1


def cache_key(num_frames: int, families: tuple | list) -> dict:
    """What the cached images depend on besides the seed (the varied world's SceneConfig)."""
    return {"version": CACHE_VERSION, "num_frames": int(num_frames), "families": sorted(families or ())}


@dataclass(frozen=True)
class LKCache:
    """A directory of rendered grey training scenes (`build_cache`)."""

    root: Path

    @classmethod
    def open(cls, root: str | Path, num_frames: int, families: tuple | list = ()) -> "LKCache":
        """The cache at `root`, checked against the training data's scene config."""
        root = Path(root)
        meta = root / "cache.json"
        if not meta.is_file():
            raise ValueError(f"{root}: not an LK image cache (no cache.json; build it with "
                             "python -m seurat_ros.model.lk_data)")
        have = json.loads(meta.read_text())
        want = cache_key(num_frames, families)
        if {k: have.get(k) for k in want} != want:
            raise ValueError(f"{root}: cached for {have}, the training data needs {want}")
        cache = cls(root)
        if not cache.seeds().size:
            raise ValueError(f"{root}: no cached scene")
        return cache

    def path(self, seed: int) -> Path:
        return self.root / f"scene_{int(seed)}.npz"

    def seeds(self) -> np.ndarray:
        """(S,) int64 cached seeds, sorted."""
        return np.array(sorted(int(p.stem.split("_", 1)[1]) for p in self.root.glob("scene_*.npz")), np.int64)

    def load(self, seed: int) -> np.ndarray:
        """(T, H, W) uint8 grey images of a cached scene."""
        with np.load(self.path(seed), allow_pickle=False) as z:
            gray = z["gray"]
        if gray.dtype != np.uint8 or gray.ndim != 3:
            raise ValueError(f"{self.path(seed)}: expected (T, H, W) uint8 grey images, got {gray.shape} {gray.dtype}")
        return gray


def scene_config(num_frames: int, families: tuple | list = ()):
    """The SceneConfig of the varied world's training scenes (`seurat_ros.model.data.scene_config`)."""
    from seurat_ros.model.data import DataConfig, scene_config as training_scene_config

    return training_scene_config(DataConfig(num_frames=int(num_frames), families=tuple(families or ())))


def _render_one(job: tuple) -> None:
    """Render one scene's grey images into its cache file (a worker process's job)."""
    import cv2

    from seurat_ros.model.synth import scene_images

    path, seed, num_frames, families = job
    rgb = scene_images(seed, scene_config(num_frames, families))                # (T, H, W, 3)
    gray = np.stack([cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) for im in rgb])     # (T, H, W)
    tmp = Path(path).with_suffix(".tmp.npz")
    np.savez_compressed(tmp, gray=gray)
    tmp.replace(path)


def build_cache(root: str | Path, seeds, num_frames: int, families: tuple | list = (), progress: bool = True,
                workers: int = 1) -> int:
    """Render the grey images of training scenes `seeds` into `root` (scenes already there are
    kept), in `workers` processes. Returns the number of scenes rendered now."""
    from tqdm import tqdm

    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    key = cache_key(num_frames, families)
    meta = root / "cache.json"
    if meta.is_file() and {k: json.loads(meta.read_text()).get(k) for k in key} != key:
        raise ValueError(f"{root} holds scenes of another config: {meta.read_text()}")
    meta.write_text(json.dumps(key) + "\n")
    cache = LKCache(root)
    jobs = [(cache.path(s), int(s), int(num_frames), tuple(families or ())) for s in seeds
            if not cache.path(s).is_file()]
    bar = tqdm(total=len(jobs), desc="lk-cache", unit="scene", disable=not progress)
    if workers > 1 and len(jobs) > 1:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=int(workers)) as pool:
            for _ in pool.map(_render_one, jobs):
                bar.update()
    else:
        for job in jobs:
            _render_one(job)
            bar.update()
    bar.close()
    return len(jobs)


def attach(scene, gray: np.ndarray, world):
    """`scene` with its grey images and world, so that its windows take LK supports."""
    import dataclasses

    if gray.shape != (scene.num_frames, scene.height, scene.width):
        raise ValueError(f"cached images {gray.shape} do not fit the scene "
                         f"({scene.num_frames}, {scene.height}, {scene.width})")
    return dataclasses.replace(scene, meta={**scene.meta, "lk_gray": gray, "lk_world": world})


def lk_scene(cache: LKCache, seed: int, make, cfg):
    """The training scene `make(seed)` with its cached images and its world (SceneConfig `cfg`)."""
    from seurat_ros.model.synth import scene_world

    return attach(make(seed), cache.load(seed), scene_world(seed, cfg))


def lk_window_tracks(gray: np.ndarray, grid: int) -> tuple[np.ndarray, np.ndarray]:
    """The lifter's supporting grid over one window of grey images (W, H, W): one LK generation
    seeded at frame 0. Returns uv (W, M, 2) float32, vis (W, M) bool."""
    from seurat_ros.lk_support import LKSupportTracker

    w = gray.shape[0]
    trk = LKSupportTracker(grid=grid, window=w, stride=w)
    g2 = grid * grid
    uv, vis = [], []
    for t in range(w):
        f = trk.step(gray[t])
        uv.append(f.uv[:g2])
        vis.append(f.vis[:g2])
    return np.stack(uv), np.stack(vis)


def lk_support_part(scene, s: int, w: int, grid: int) -> dict[str, np.ndarray]:
    """The supports of the window [s, s+w) of an `attach`ed scene, as `make_window` lays them
    out: s_uv (M, W, 2), s_vis (M, W), s_ref (M,), s_lr (M, W), s_mask (M, W), s_gt_uv (M, W, 2),
    s_occ (M, W). A reversed scene (`data.reverse_scene`) reverses its images too; its truth is
    read from the world at the original frames."""
    from seurat_ros.model.data import MIN_DEPTH, log_depth
    from seurat_ros.model.synth import surface_tracks

    gray, world = scene.meta["lk_gray"], scene.meta["lk_world"]
    T = scene.num_frames
    uv, vis = lk_window_tracks(gray[s:s + w], grid)                              # (W, M, 2), (W, M)
    frames = np.arange(s, s + w)
    orig = T - 1 - frames if scene.meta.get("reversed") else frames
    # played backwards, the window's later frames come before the seed frame in the world's time
    tr = surface_tracks(world, int(orig[0]), uv[0], both_ways=bool(scene.meta.get("reversed")))
    alive = tr.alive[orig]
    z = tr.xyz[orig, :, 2]                                                       # (W, M)
    gt_uv = tr.uv[orig].astype(np.float32)                                      # (W, M, 2), NaN where not alive
    ld, ok = log_depth(z)
    ok &= alive & (z >= MIN_DEPTH)
    off = vis & (np.linalg.norm(uv - np.nan_to_num(gt_uv, nan=1e9), axis=-1) > LK_DEVIATION_PX)
    ok &= ~np.cumsum(off, axis=0).astype(bool)                  # from where LK left its point on
    mask = ok & ok[:1]
    occ = ~tr.vis[orig] & np.isfinite(gt_uv).all(-1)
    return dict(s_uv=uv.transpose(1, 0, 2), s_vis=vis.T, s_ref=np.zeros(uv.shape[1], np.int64),
                s_lr=((ld - ld[:1]) * mask).T, s_mask=mask.T, s_gt_uv=np.nan_to_num(gt_uv).transpose(1, 0, 2),
                s_occ=occ.T)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m seurat_ros.model.lk_data",
                                 description="render training scenes' grey images for LK-support training windows")
    ap.add_argument("--out", required=True, help="cache directory (seurat train --lk-cache)")
    ap.add_argument("--scenes", type=int, default=200, help="training scenes to render (default 200)")
    ap.add_argument("--first", type=int, default=0, help="index of the first scene in the train split (default 0)")
    ap.add_argument("--frames", type=int, default=32, help="frames per scene: seurat train --frames (default 32)")
    ap.add_argument("--workers", type=int, default=1, help="rendering processes (default 1)")
    ap.add_argument("--exclude-family", action="append", default=[], metavar="NAME",
                    help="as seurat train --exclude-family (the cache must match the run's families)")
    args = ap.parse_args(argv)
    from seurat_ros.model.synth import CAMERA_FAMILIES, scene_seeds

    fams = tuple(f for f in CAMERA_FAMILIES if f not in args.exclude_family) if args.exclude_family else ()
    seeds = scene_seeds("train", args.first + args.scenes)[args.first:]
    n = build_cache(args.out, seeds, args.frames, fams, workers=max(1, args.workers))
    print(f"{args.out}: {n} scenes rendered, {len(LKCache(Path(args.out)).seeds())} in the cache")
    return 0


if __name__ == "__main__":
    sys.exit(main())
