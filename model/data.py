"""Training windows from the synthetic world (tracks-only fast path).

A training sample is one window of W frames of one scene, cut at a random start s:

* input tracks: the ground-truth tracks (or, with probability `p_tracker`, the scene's simulated
  tracker output), with occluded positions replaced by the last visible position (before the
  first visible frame: the first visible position) exactly as inference fills them, then a
  tracker-noise augmentation (jitter, slow drift, visibility flips);
* supporting tracks re-chosen at the window start: one dense track per cell of a grid x grid
  partition, the one visible at the window's first frame nearest to the cell centre
  (`seurat_ros.model.lifting.support.select_support_grid`); cells without one are filled by repeating chosen
  tracks (`fill_empty_cells`, as the lifter does) so that a batch has a fixed M;
* positions outside the image are not visible (the contract's /tracks never carries them, so the
  lifter never sees them; `framed`);
* targets: the true log depth of every frame minus the log depth at the reference frame, scored
  only where the true track is alive (in front of the camera, not ended) and depth >= MIN_DEPTH.
  Supports: reference = window frame 0. Queries: reference = max(0, first visible frame - s),
  i.e. a query that starts inside the window is scored from its first frame on, relative to
  that frame — what chaining does at inference (its ratio is 1 at its first frame); the loss
  compares pred[t] - pred[ref] to target[t] - target[ref] for t >= ref.

Shapes: T frames of the scene, W window, N queries, M supports (= grid*grid).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Callable, Iterator

import numpy as np
import torch

from seurat_ros.model.scene import Scene, Tracks


MIN_DEPTH = 0.1   # metres: targets closer than this (or of frames where the true track is not alive) are not scored


@dataclass
class DataConfig:
    window: int = 8               # W; 0 = the whole sequence (Table 5 ablation "no sliding window")
    num_frames: int = 32          # T of a generated scene
    num_queries: int = 128        # N per window
    grid: int = 16                # supporting grid side (M = grid*grid); inference uses 24
    grid_max: int = 0             # > grid: each batch draws its side from [grid, grid_max]
    scene_queries: int = 256      # query tracks generated per scene
    p_tracker: float = 0.5        # probability of using the scene's simulated tracker output
    jitter_px: float = 0.6        # max std of the per-frame Gaussian jitter (pixels)
    drift_px: float = 0.4         # max std of the per-frame random-walk drift step (pixels)
    flip_prob: float = 0.04       # max probability of flipping a visibility flag
    pool: int = 8                 # scenes kept in memory by a stream
    refresh: int = 4              # windows drawn before one pooled scene is replaced
    p_reverse: float = 0.0        # probability of playing a scene backwards (time-reversal augmentation)
    world: str = "varied"         # "varied": every image shape, frame rate, tracker noise (SceneConfig.varied);
                                  # "room": the 256x256, 30 Hz world with one tracker-noise setting
    families: tuple = ()          # camera families the training scenes draw from; () = all
    chain: int = 1                # windows per sample; > 1 adds the loss on their chained ratio (Eq. 9)
    stride: int = 4               # S between the chained windows
    lk_cache: str = ""            # directory of rendered training scenes (seurat_ros.model.lk_data)
    p_lk: float = 0.0             # share of scenes whose supports are the lifter's LK grid on their images

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "DataConfig":
        return cls(**{k: v for k, v in d.items() if k in cls.__dataclass_fields__})

    def window_len(self) -> int:
        return self.num_frames if self.window <= 0 else self.window

    def span(self) -> int:
        """Frames one sample covers: W, or W + (chain - 1) S for chained windows."""
        return self.window_len() + max(0, self.chain - 1) * self.stride


# --------------------------------------------------------------------------------------------
# pure helpers


def in_frame(uv: np.ndarray, height: int, width: int) -> np.ndarray:
    """(...,) bool: where a position is in the contract's /tracks (finite, inside the image, the
    far edge excluded: `seurat_ros.model.geometry.frame_tracks`). uv (..., 2)."""
    from seurat_ros.model.geometry import inside_image

    return inside_image(uv, height, width, far_edge=False)


def framed(tracks: Tracks, height: int, width: int) -> np.ndarray:
    """(T, K) bool: where a track is in the input at inference, alive and inside the image. A
    position outside the image (a simulated tracker drifts or flips visibility there) is never
    published, so training treats it as not visible, as the lifter does (train/inference parity)."""
    return np.asarray(tracks.alive, bool) & in_frame(tracks.uv, height, width)


def fill_occluded(uv: np.ndarray, vis: np.ndarray) -> np.ndarray:
    """Replace positions of non-visible frames by the last visible position.

    uv (T, K, 2) (NaN allowed where not visible), vis (T, K) bool -> (T, K, 2) float32.
    Before a track's first visible frame: its first visible position. A track never visible
    keeps its own finite positions forward/back-filled (0 if it has none).
    """
    uv = np.asarray(uv, dtype=np.float32)
    vis = np.asarray(vis, dtype=bool) & np.isfinite(uv).all(-1)
    t, k = vis.shape
    ar = np.arange(t)[:, None]
    idx = np.where(vis, ar, -1)
    idx = np.maximum.accumulate(idx, axis=0)                       # (T, K) last visible index
    first = np.where(vis.any(0), vis.argmax(0), -1)                # (K,)
    idx = np.where(idx < 0, first[None, :], idx)
    out = np.take_along_axis(uv, np.clip(idx, 0, t - 1)[..., None], axis=0)
    never = first < 0
    if never.any():
        fin = np.isfinite(uv[:, never]).all(-1)                    # (T, K')
        sub = uv[:, never]
        j = np.maximum.accumulate(np.where(fin, ar, -1), axis=0)
        f0 = np.where(fin.any(0), fin.argmax(0), 0)
        j = np.where(j < 0, f0[None, :], j)
        filled = np.take_along_axis(sub, j[..., None], axis=0)
        out[:, never] = np.nan_to_num(filled, nan=0.0)
    return out.astype(np.float32)


def augment_tracks(uv: np.ndarray, vis: np.ndarray, rng: np.random.Generator, cfg: DataConfig,
                   protect_first: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Tracker-noise augmentation of one window: jitter, drift and visibility flips.

    uv (W, K, 2) filled positions, vis (W, K) -> noisy copies. Noise strengths are drawn per
    window (a tracker is uniformly good or bad over a clip). With protect_first, frame 0
    visibility is not flipped (supports are chosen visible there).
    """
    w, k, _ = uv.shape
    sj = rng.uniform(0, cfg.jitter_px)
    sd = rng.uniform(0, cfg.drift_px)
    pf = rng.uniform(0, cfg.flip_prob)
    noise = rng.normal(0, sj, size=(w, k, 2)) + np.cumsum(rng.normal(0, sd, size=(w, k, 2)), axis=0)
    flips = rng.random((w, k)) < pf
    if protect_first:
        flips[0] = False
    return (uv + noise).astype(np.float32), vis ^ flips


def log_depth(depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """depth (T, K) metres -> (log depth (T, K) float32 with 0 where invalid, valid mask (T, K))."""
    d = np.asarray(depth, dtype=np.float64)
    ok = np.isfinite(d) & (d > 1e-6)
    return np.where(ok, np.log(np.where(ok, d, 1.0)), 0.0).astype(np.float32), ok


def reverse_scene(scene: Scene) -> Scene:
    """The same scene played backwards (tracks-only fields; images and depth maps are dropped).

    Time-reversal augmentation: every depth change appears as often receding as approaching, so
    the model cannot learn a preferred direction (e.g. from forward-dolly scenes) and drift on
    near-static cameras. A query's first frame becomes its first visible frame in reversed time.
    """
    import dataclasses

    def rev(tr: Tracks) -> Tracks:
        return Tracks(uv=tr.uv[::-1].copy(), vis=tr.vis[::-1].copy(), alive=tr.alive[::-1].copy(), ids=tr.ids)

    q_gt = rev(scene.query_gt)
    vis = np.asarray(q_gt.vis, dtype=bool)                                       # (T, N)
    first = np.where(vis.any(0), vis.argmax(0), scene.num_frames - 1).astype(np.int64)
    meta = {**scene.meta, "reversed": True}
    if "query_tracked_own" in meta:
        meta["query_tracked_own"] = np.asarray(meta["query_tracked_own"])[::-1].copy()
    if meta.get("lk_gray") is not None:                   # LK supports (seurat_ros.model.lk_data)
        meta["lk_gray"] = np.ascontiguousarray(meta["lk_gray"][::-1])
    return dataclasses.replace(
        scene, query=rev(scene.query), query_gt=q_gt, query_first=first,
        query_depth=scene.query_depth[::-1].copy(), query_xyz=scene.query_xyz[::-1].copy(),
        support=rev(scene.support), support_gt=rev(scene.support_gt),
        support_depth=scene.support_depth[::-1].copy(), images=None, depth=None, mono_depth=None,
        stamps_ns=None, meta=meta)


def choose_supports(tracks: Tracks, s: int, height: int, width: int, grid: int) -> np.ndarray:
    """Indices (grid*grid,) of supporting tracks for a window starting at frame s: the grid of
    the lifter (`select_support_grid` over the tracks in the frame at s), empty cells filled as
    the lifter fills them (`fill_empty_cells`), so M is fixed. Raises ValueError when no dense
    track is visible at frame s.
    """
    from seurat_ros.model.lifting.support import fill_empty_cells, select_support_grid

    present = np.asarray(tracks.alive[s], bool) & in_frame(tracks.uv[s], height, width)
    idx = fill_empty_cells(select_support_grid(tracks.uv[s], tracks.vis[s], present, height, width, grid))
    if not (idx >= 0).any():
        raise ValueError(f"no supporting track visible at frame {s}")
    return idx


def choose_queries(first: np.ndarray, vis: np.ndarray, s: int, w: int, n: int,
                   rng: np.random.Generator) -> np.ndarray:
    """Indices (n,) of query tracks for the window [s, s+w).

    Candidates started at least two frames before the window ends and are visible somewhere in
    the window; sampled without replacement when there are enough, else with replacement.
    vis (T, K) the input visibility, first (K,) first visible frame.
    """
    started = first <= s + w - 2
    seen = vis[s:s + w].any(0)
    cand = np.flatnonzero(started & seen)
    if cand.size == 0:
        cand = np.flatnonzero(started)
    if cand.size == 0:
        raise ValueError("no query track is known in this window")
    return rng.choice(cand, size=n, replace=cand.size < n)


# --------------------------------------------------------------------------------------------
# one window


def tracked_own(scene: Scene) -> np.ndarray:
    """(T, N) bool: frames where the reported query track still follows its own point (False
    after the simulated tracker stuck it to another surface; `seurat_ros.model.synth_noise`)."""
    own = scene.meta.get("query_tracked_own")
    return np.ones(scene.query.vis.shape, bool) if own is None else np.asarray(own, bool)


def make_window(scene: Scene, s: int, cfg: DataConfig, rng: np.random.Generator,
                use_tracker: bool | None = None, grid: int | None = None,
                qi: np.ndarray | None = None) -> dict[str, torch.Tensor]:
    """Cut the training window [s, s+W) of `scene`. Returns tensors (no batch axis):

    q_uv (N, W, 2), q_vis (N, W), q_ref (N,) long, q_lr (N, W) target log depth minus log depth
    at frame 0 (0 where invalid), q_mask (N, W) bool loss mask (t >= ref and depth valid at t and
    ref), q_gt_uv (N, W, 2), q_occ (N, W) bool (truly occluded: auxiliary position loss);
    s_* likewise for M supports (ref 0); image_hw (2,).
    """
    w = cfg.window_len()
    t_all = scene.num_frames
    if w > t_all:
        raise ValueError(f"window {w} longer than the scene ({t_all} frames)")
    if not 0 <= s <= t_all - w:
        raise ValueError(f"window start {s} out of range for {t_all} frames and W={w}")
    if use_tracker is None:
        use_tracker = bool(rng.random() < cfg.p_tracker)
    q_in = scene.query if use_tracker else scene.query_gt
    s_in = scene.support if use_tracker else scene.support_gt
    e = s + w
    out: dict[str, torch.Tensor] = {}

    # -- queries -------------------------------------------------------------------------------
    first = np.asarray(scene.query_first, dtype=np.int64)
    qvis_in = np.asarray(q_in.vis, dtype=bool) & (np.arange(t_all)[:, None] >= first[None, :])
    qvis_in &= framed(q_in, scene.height, scene.width)                         # as /tracks carries them
    if qi is None:
        qi = choose_queries(first, qvis_in, s, w, cfg.num_queries, rng)
    q_uv = fill_occluded(q_in.uv[:e, qi], qvis_in[:e, qi])[s:]                # (W, N, 2)
    q_vis = qvis_in[s:e, qi]
    if not use_tracker:
        q_uv, q_vis = augment_tracks(q_uv, q_vis, rng, cfg, protect_first=False)
        q_vis &= (np.arange(s, e)[:, None] >= first[None, qi]) & in_frame(q_uv, scene.height, scene.width)
    ld, ok = log_depth(scene.query_depth[s:e, qi])                              # (W, N)
    ok &= np.asarray(scene.query_gt.alive[s:e, qi], dtype=bool)                 # the point exists there
    ok &= np.asarray(scene.query_depth[s:e, qi]) >= MIN_DEPTH
    if use_tracker:                                  # not scored where the track follows another surface
        ok &= tracked_own(scene)[s:e, qi]
    ref = np.clip(first[qi] - s, 0, w - 1)                                      # (N,)
    ok_ref = np.take_along_axis(ok, ref[None, :], axis=0)[0]                    # (N,)
    q_mask = ok & ok_ref[None, :] & (np.arange(w)[:, None] >= ref[None, :])
    q_gt = np.asarray(scene.query_gt.uv[s:e, qi], dtype=np.float32)
    q_occ = ~np.asarray(scene.query_gt.vis[s:e, qi], dtype=bool) & np.isfinite(q_gt).all(-1)
    q_occ &= np.arange(w)[:, None] >= ref[None, :]
    out.update(
        q_uv=q_uv.transpose(1, 0, 2), q_vis=q_vis.T, q_ref=ref,
        q_lr=(ld - ld[:1]).T * q_mask.T, q_mask=q_mask.T,
        q_gt_uv=np.nan_to_num(q_gt).transpose(1, 0, 2), q_occ=q_occ.T,
    )

    # -- supports ------------------------------------------------------------------------------
    if grid is None:
        grid = draw_grid(cfg, rng)
    if scene.meta.get("lk_gray") is not None:          # the lifter's LK grid on the scene's images
        from seurat_ros.model.lk_data import lk_support_part

        out.update(lk_support_part(scene, s, w, grid), image_hw=np.array([scene.height, scene.width], np.float32))
        return _tensors(out)
    si = choose_supports(s_in, s, scene.height, scene.width, grid)         # (M,)
    svis_all = np.asarray(s_in.vis[:e, si], dtype=bool) & framed(s_in, scene.height, scene.width)[:e, si]
    s_uv = fill_occluded(s_in.uv[:e, si], svis_all)[s:]                         # (W, M, 2)
    s_vis = svis_all[s:]
    if not use_tracker:
        s_uv, s_vis = augment_tracks(s_uv, s_vis, rng, cfg, protect_first=True)
        s_vis &= in_frame(s_uv, scene.height, scene.width)
    ld, ok = log_depth(scene.support_depth[s:e, si])
    ok &= np.asarray(scene.support_gt.alive[s:e, si], dtype=bool)
    ok &= np.asarray(scene.support_depth[s:e, si]) >= MIN_DEPTH
    s_mask = ok & ok[:1]
    s_gt = np.asarray(scene.support_gt.uv[s:e, si], dtype=np.float32)
    s_occ = ~np.asarray(scene.support_gt.vis[s:e, si], dtype=bool) & np.isfinite(s_gt).all(-1)
    out.update(
        s_uv=s_uv.transpose(1, 0, 2), s_vis=s_vis.T, s_ref=np.zeros(len(si), np.int64),
        s_lr=(ld - ld[:1]).T * s_mask.T, s_mask=s_mask.T,
        s_gt_uv=np.nan_to_num(s_gt).transpose(1, 0, 2), s_occ=s_occ.T,
        image_hw=np.array([scene.height, scene.width], dtype=np.float32),
    )
    return _tensors(out)


def _tensors(out: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    res = {}
    for k, v in out.items():
        v = np.ascontiguousarray(v)
        if v.dtype == np.float64:
            v = v.astype(np.float32)
        res[k] = torch.from_numpy(v)
    return res


def collate(samples: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Stack samples of equal N, M, W into a batch (B, ...)."""
    return {k: torch.stack([s[k] for s in samples]) for k in samples[0]}


def draw_grid(cfg: DataConfig, rng: np.random.Generator) -> int:
    """The supporting grid side of one batch: cfg.grid, or drawn from [grid, grid_max]."""
    return cfg.grid if cfg.grid_max <= cfg.grid else int(rng.integers(cfg.grid, cfg.grid_max + 1))


def make_chain(scene: Scene, s: int, cfg: DataConfig, rng: np.random.Generator,
               grid: int | None = None) -> dict[str, torch.Tensor]:
    """`cfg.chain` windows at s, s+S, ... with the same queries, each with its own supports (as
    inference re-initialises them), and the targets of their chained ratio (drift control).

    Returns the window tensors of `make_window` with a leading window axis K, plus
    c_lr (N, F) true log depth at span frame f minus that at c_ref, c_ref (N,) long the query's
    first frame in the span (0 for a query known before it), c_mask (N, F) bool, F = cfg.span().
    """
    k_win, stride, w, span = cfg.chain, cfg.stride, cfg.window_len(), cfg.span()
    if not 1 <= stride <= w - 1:
        raise ValueError(f"chained windows need 1 <= stride < window, got S={stride}, W={w}")
    use_tracker = bool(rng.random() < cfg.p_tracker)
    grid = draw_grid(cfg, rng) if grid is None else grid
    first = np.asarray(scene.query_first, dtype=np.int64)
    q_in = scene.query if use_tracker else scene.query_gt
    qvis_in = np.asarray(q_in.vis, dtype=bool) & (np.arange(scene.num_frames)[:, None] >= first[None, :])
    qi = choose_queries(first, qvis_in, s, span, cfg.num_queries, rng)
    wins = [make_window(scene, s + k * stride, cfg, rng, use_tracker=use_tracker, grid=grid, qi=qi)
            for k in range(k_win)]
    out = collate(wins)
    e = s + span
    ld, ok = log_depth(scene.query_depth[s:e, qi])                              # (F, N)
    ok &= np.asarray(scene.query_gt.alive[s:e, qi], dtype=bool) & (np.asarray(scene.query_depth[s:e, qi]) >= MIN_DEPTH)
    if use_tracker:
        ok &= tracked_own(scene)[s:e, qi]
    ref = np.clip(first[qi] - s, 0, span - 1)
    ok_ref = np.take_along_axis(ok, ref[None, :], axis=0)[0]
    ld_ref = np.take_along_axis(ld, ref[None, :], axis=0)[0]
    mask = ok & ok_ref[None, :] & (np.arange(span)[:, None] >= ref[None, :])
    out.update(c_lr=torch.from_numpy(np.ascontiguousarray(((ld - ld_ref[None]) * mask).T.astype(np.float32))),
               c_ref=torch.from_numpy(ref.astype(np.int64)), c_mask=torch.from_numpy(np.ascontiguousarray(mask.T)))
    return out


# --------------------------------------------------------------------------------------------
# scene source and streams


def scene_factory(cfg: DataConfig, oracle: bool = False) -> Callable[[int], Scene]:
    """seed -> tracks-only synthetic scene (the synthetic world's fast path)."""
    from seurat_ros.model.synth import make_scene

    sc = scene_config(cfg, oracle)

    def make(seed: int) -> Scene:
        return make_scene(int(seed), sc)

    return make


def scene_config(cfg: DataConfig, oracle: bool = False):
    """The SceneConfig (tracks only) of the training world `cfg.world`."""
    from seurat_ros.model.synth import SceneConfig, TrackerNoise

    kw = dict(render=False, num_frames=cfg.num_frames, num_queries=cfg.scene_queries, families=tuple(cfg.families))
    if cfg.world == "varied":
        return SceneConfig.varied(**kw, **({"tracker_noise": TrackerNoise.oracle()} if oracle else {}))
    if cfg.world == "room":
        return SceneConfig(**kw, tracker_noise=TrackerNoise.oracle() if oracle else TrackerNoise())
    raise ValueError(f"unknown training world {cfg.world!r} (varied | room)")


def split_seeds(split: str, n: int) -> np.ndarray:
    from seurat_ros.model.synth import scene_seeds

    return np.asarray(scene_seeds(split, n), dtype=np.int64)


class WindowStream(torch.utils.data.IterableDataset):
    """Endless random training windows: random train scenes, random starts.

    Keeps a pool of `cfg.pool` scenes and replaces one every `cfg.refresh` windows. Each
    (rank, worker) draws from its own RNG stream and its own slice of the seed list. A worker
    yields whole batches (DataLoader over an IterableDataset), so the supporting grid side is
    drawn once every `batch` samples and a batch stacks.
    """

    def __init__(self, cfg: DataConfig, seeds: np.ndarray, make: Callable[[int], Scene],
                 rng_seed: int = 0, rank: int = 0, world: int = 1, batch: int = 1):
        super().__init__()
        if len(seeds) == 0:
            raise ValueError("no training seeds")
        self.cfg, self.seeds, self.make = cfg, np.asarray(seeds), make
        self.rng_seed, self.rank, self.world = int(rng_seed), int(rank), int(world)
        self.batch = max(1, int(batch))
        self.lk = None
        if cfg.p_lk > 0:                                   # LK supports on cached images (lk_data)
            from seurat_ros.model.lk_data import LKCache

            if cfg.world != "varied":
                raise ValueError("LK-support windows (p_lk > 0) need the varied world")
            self.lk = LKCache.open(cfg.lk_cache, cfg.num_frames, cfg.families)

    def __iter__(self) -> Iterator[dict[str, torch.Tensor]]:
        info = torch.utils.data.get_worker_info()
        wid, nw = (info.id, info.num_workers) if info is not None else (0, 1)
        stream = self.rank * nw + wid
        rng = np.random.default_rng([self.rng_seed, stream])
        seeds = self.seeds[stream::self.world * nw]
        if len(seeds) == 0:
            seeds = self.seeds
        order = rng.permutation(len(seeds))
        pos = 0

        lk_seeds = self.lk.seeds() if self.lk is not None else None
        if lk_seeds is not None:
            from seurat_ros.model.lk_data import lk_scene

            lk_world_cfg = scene_config(self.cfg)

        def next_scene() -> Scene:
            nonlocal pos, order
            if lk_seeds is not None and rng.random() < self.cfg.p_lk:
                sc = lk_scene(self.lk, int(rng.choice(lk_seeds)), self.make, lk_world_cfg)
                if sc.num_frames >= self.cfg.span():
                    return sc
            while True:
                if pos >= len(order):
                    order, pos = rng.permutation(len(seeds)), 0
                seed = int(seeds[order[pos]])
                pos += 1
                sc = self.make(seed)
                if sc.num_frames >= self.cfg.span():
                    return sc

        pool = [next_scene() for _ in range(max(1, self.cfg.pool))]
        drawn = 0
        grid = draw_grid(self.cfg, rng)
        while True:
            j = int(rng.integers(len(pool)))
            sc = pool[j]
            if self.cfg.p_reverse > 0 and rng.random() < self.cfg.p_reverse:
                sc = reverse_scene(sc)
            s = int(rng.integers(0, sc.num_frames - self.cfg.span() + 1))
            try:
                yield (make_chain(sc, s, self.cfg, rng, grid=grid) if self.cfg.chain > 1
                       else make_window(sc, s, self.cfg, rng, grid=grid))
            except ValueError:
                pool[j] = next_scene()
                continue
            drawn += 1
            if drawn % self.batch == 0:
                grid = draw_grid(self.cfg, rng)
            if drawn % max(1, self.cfg.refresh) == 0:
                pool[int(rng.integers(len(pool)))] = next_scene()


def fixed_windows(cfg: DataConfig, seeds: np.ndarray, make: Callable[[int], Scene],
                  per_scene: int = 2, rng_seed: int = 1234) -> list[dict[str, torch.Tensor]]:
    """A deterministic validation set: `per_scene` evenly spaced windows of each scene.

    Validation uses the simulated tracker output (what the model will see), no augmentation,
    and the largest supporting grid of the config (inference uses 24 x 24).
    """
    rng = np.random.default_rng(rng_seed)
    out = []
    w = cfg.window_len()
    for seed in seeds:
        sc = make(int(seed))
        if sc.num_frames < w:
            continue
        starts = np.linspace(0, sc.num_frames - w, num=per_scene).round().astype(int)
        for s in sorted(set(starts.tolist())):
            try:
                out.append(make_window(sc, int(s), cfg, rng, use_tracker=True,
                                       grid=max(cfg.grid, cfg.grid_max)))
            except ValueError:
                continue
    if not out:
        raise ValueError("no validation window could be made")
    return out

