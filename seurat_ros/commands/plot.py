"""`seurat plot REPLAYED_BAG [--input IN_BAG] [--gt GT_BAG] --out DIR`: pictures of a replay.

Writes into DIR (and prints each path):
- `depth_over_time.png`  depth of chosen tracks over time: ours (`/points` z, or the ratio when the
  replay has no `/points`), the truth (`/gt/points`) and the per-frame lift (the input's `/depth`
  sampled bilinearly at the track);
- `tracks_3d.png`        the lifted tracks in the optical frame (`/points`; without it each track
                          is drawn at ratio x 1 m, a relative picture);
- `tracks.mp4`           the input video with the tracks drawn, coloured by depth ratio
                          (<1 approaching, >1 receding), and `tracks_last.png`, its last frame;
- `summary.json`         the numbers: tracks, and quantiles of each track's last visible ratio.
"""
from __future__ import annotations

import argparse
import json
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from seurat_ros.errors import SeuratError

DEFAULT_NUM_TRACKS = 6
MAX_TRACKS_3D = 200      # the longest tracks drawn in the 3D view


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("replayed", metavar="REPLAYED_BAG", help="output of `seurat replay` (/depth_ratios, /points)")
    p.add_argument("--input", default=None, metavar="IN_BAG", help="the replay's input bag (/image, /depth, /camera_info)")
    p.add_argument("--gt", default=None, metavar="GT_BAG",
                   help="ground truth (/gt/points); default: the input bag when it has /gt/points")
    p.add_argument("--out", required=True, metavar="DIR", help="directory for the PNG and MP4 files")
    p.add_argument("--tracks", default=None, metavar="IDS", help="comma-separated track ids to plot over time "
                   f"(default: the {DEFAULT_NUM_TRACKS} most varying long tracks)")
    p.add_argument("--num-tracks", type=int, default=DEFAULT_NUM_TRACKS, metavar="K",
                   help=f"how many tracks to choose automatically (default {DEFAULT_NUM_TRACKS})")
    p.add_argument("--color-by", choices=("track", "time"), default="track", help="3D view colours (default track)")
    p.add_argument("--max-ratio", type=float, default=2.0,
                   help="ratio at which the video colours saturate (and 1/it), default 2")
    p.add_argument("--no-video", action="store_true", help="skip the MP4")


@dataclass
class InputStream:
    """What `seurat plot` takes from the input bag, per frame of the replay (T = replay frames)."""

    K: np.ndarray | None              # (3, 3)
    lift_z: np.ndarray | None         # (T, N) per-frame lift: /depth at the replayed uv, NaN invalid
    video: Path | None                # the MP4 written, if any
    snapshot: Path | None             # its last frame as PNG


def parse_ids(text: str | None) -> list[int] | None:
    if text is None:
        return None
    try:
        ids = [int(x) for x in text.replace(" ", "").split(",") if x]
    except ValueError:
        raise SeuratError(f"--tracks {text!r}: expected comma-separated integer ids") from None
    if not ids or any(i < 0 or i > 0xFFFF_FFFF for i in ids):
        raise SeuratError(f"--tracks {text!r}: expected comma-separated uint32 ids")
    return ids


def choose_tracks(ratio: np.ndarray, k: int, min_frames: int | None = None) -> np.ndarray:
    """Column indices of the `k` most varying tracks: ratio (T, N), NaN where absent.

    Variation = spread (max - min) of log ratio over the track's frames; only tracks present at
    >= min_frames frames (default: a quarter of the frames, at least 2) compete, unless too few are.
    """
    T, N = ratio.shape
    with np.errstate(invalid="ignore", divide="ignore"):
        lr = np.log(np.where(ratio > 0, ratio, np.nan))
    n_frames = np.isfinite(lr).sum(axis=0)
    need = max(2, T // 4) if min_frames is None else min_frames
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)          # all-NaN columns
        spread = np.nanmax(lr, axis=0) - np.nanmin(lr, axis=0)
    spread = np.where(n_frames >= 2, spread, -np.inf)
    eligible = n_frames >= need
    if eligible.sum() < k:
        eligible = n_frames >= 2
    score = np.where(eligible, spread, -np.inf)
    order = np.argsort(-score, kind="stable")
    return order[: min(k, int(np.isfinite(score).sum()))]


def frame_numbers(stamps: np.ndarray) -> np.ndarray:
    return np.arange(len(stamps))


def depth_curves(cols: np.ndarray, ids: np.ndarray, t: np.ndarray, ours: np.ndarray,
                 truth: np.ndarray | None, lift: np.ndarray | None, as_ratio: bool,
                 ours_name: str = "ours") -> dict[int, dict]:
    """{track id: {ours_name|"truth"|"per-frame lift": (t, y)}}; ours/truth/lift (T, N).
    With `as_ratio`, truth and lift are divided by their value at the track's first frame of ours."""
    curves: dict[int, dict] = {}
    for c in cols:
        first = np.flatnonzero(np.isfinite(ours[:, c]))
        named = {ours_name: (t, ours[:, c])}
        for name, arr in (("truth", truth), ("per-frame lift", lift)):
            if arr is None or not np.isfinite(arr[:, c]).any():
                continue
            y = arr[:, c].astype(np.float64)
            if as_ratio:
                base = y[first[0]] if len(first) and np.isfinite(y[first[0]]) else np.nan
                y = y / base
            named[name] = (t, y)
        curves[int(ids[c])] = named
    return curves


def align_gt(gt: Any, stamps: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """(T, N, 3) truth xyz for the replay's stamps and ids (NaN where unknown)."""
    out = np.full((len(stamps), len(ids), 3), np.nan, np.float32)
    t_idx = {int(s): i for i, s in enumerate(gt.stamps)}
    rows = np.array([t_idx.get(int(s), -1) for s in stamps])
    _, a, b = np.intersect1d(ids, gt.ids, return_indices=True)
    if len(a) == 0:
        return out
    have = rows >= 0
    out[np.ix_(np.flatnonzero(have), a)] = gt.xyz[np.ix_(rows[have], b)]
    return out


def stream_input(path: str, preds: Any, out_dir: Path, with_video: bool, max_ratio: float,
                 progress: bool = True) -> InputStream:
    """One pass over the input bag: per-frame lift from /depth, the MP4 from /image."""
    from tqdm import tqdm

    import seurat_ros.msg_adapters as ma
    from seurat_ros.model.geometry import sample_depth
    from seurat_ros.bagio import open_bag
    from seurat_ros.plotting import RatioVideoWriter, save_image

    index = {int(s): i for i, s in enumerate(preds.stamps)}
    T, N = preds.ratio.shape
    K = None
    lift = None
    video = snapshot = None
    writer: RatioVideoWriter | None = None
    last_frame = None
    with open_bag(path) as bag:
        topics = bag.topics
        want = [t for t in ("/camera_info", "/depth", "/image") if t in topics]
        if "/image" not in topics and "/depth" not in topics and "/camera_info" not in topics:
            raise SeuratError(f"{path}: the input bag has none of /image, /depth, /camera_info")
        fps = 30.0
        if len(preds.stamps) > 1:
            dt = float(np.median(np.diff(preds.stamps))) / 1e9
            fps = 1.0 / dt if dt > 0 else 30.0
        fps = float(np.clip(fps, 1.0, 120.0))
        total = sum(topics[t].count for t in want)
        try:
            for topic, _, msg in tqdm(bag.messages(want), total=total, desc="plot", unit="msg", disable=not progress):
                stamp = ma.stamp_to_ns(msg.header.stamp)
                t = index.get(stamp)
                if topic == "/camera_info":
                    if K is None:
                        try:
                            K = ma.camera_info_to_intrinsics(msg).K
                        except ma.MessageError as exc:
                            raise SeuratError(f"{path} /camera_info: {exc}") from None
                    continue
                if t is None:
                    continue                                  # a frame the replay did not publish
                if topic == "/depth":
                    try:
                        d = ma.depth_image_to_metres(msg, max_pixels=8192 * 8192)
                    except ma.MessageError as exc:
                        raise SeuratError(f"{path} /depth at {stamp}: {exc}") from None
                    if lift is None:
                        lift = np.full((T, N), np.nan, np.float32)
                    lift[t] = sample_depth(d, preds.uv[t], holes="strict")[0]
                elif topic == "/image" and with_video:
                    try:
                        rgb = ma.image_to_rgb(msg, max_pixels=8192 * 8192)
                    except ma.MessageError as exc:
                        raise SeuratError(f"{path} /image at {stamp}: {exc}") from None
                    if writer is None:
                        writer = RatioVideoWriter(out_dir / "tracks.mp4", fps, (rgb.shape[1], rgb.shape[0]),
                                                  max_ratio=max_ratio)
                    present = np.isfinite(preds.ratio[t])
                    writer.add(rgb, preds.ids[present], preds.uv[t][present], preds.ratio[t][present],
                               preds.visible[t][present])
                    last_frame = (rgb, t, present)
        except BaseException:
            if writer is not None:
                writer.close(ok=False)
            raise
    if writer is not None:
        video = writer.close(ok=True)
        rgb, t, present = last_frame
        from seurat_ros.plotting import colorbar_strip, draw_tracks

        frame = draw_tracks(rgb, preds.uv[t][present], preds.ratio[t][present], preds.visible[t][present],
                            max_ratio=max_ratio)
        strip = colorbar_strip(frame.shape[0], max_ratio)
        snapshot = save_image(out_dir / "tracks_last.png", np.concatenate([frame, strip], axis=1))
    return InputStream(K=K, lift_z=lift, video=video, snapshot=snapshot)


def ratio_summary(preds: Any) -> dict:
    """Numbers behind the pictures: per track, the ratio at its last visible published frame."""
    T, N = preds.ratio.shape
    ok = np.isfinite(preds.ratio) & preds.visible                         # (T, N)
    has = ok.any(axis=0)
    last = T - 1 - np.argmax(ok[::-1], axis=0)                            # (N,)
    r = preds.ratio[last[has], np.flatnonzero(has)].astype(np.float64)
    span = (last - np.argmax(ok, axis=0))[has]
    out = {"frames": int(T), "tracks": int(N), "tracks_with_ratio": int(has.sum()),
           "mean_track_frames": float(span.mean() + 1) if len(span) else 0.0}
    if len(r):
        q = np.quantile(r, [0.1, 0.25, 0.5, 0.75, 0.9])
        out.update({"last_ratio_quantiles_10_25_50_75_90": [float(x) for x in q],
                    "fraction_receding_gt_1.05": float((r > 1.05).mean()),
                    "fraction_approaching_lt_0.95": float((r < 0.95).mean()),
                    "all_ratios_finite": bool(np.isfinite(preds.ratio[np.isfinite(preds.uv[..., 0])]).all())})
    return out


def make_plots(replayed: str | Path, out_dir: str | Path, input_bag: str | Path | None = None,
               gt_bag: str | Path | None = None, track_ids: list[int] | None = None,
               num_tracks: int = DEFAULT_NUM_TRACKS, color_by: str = "track", max_ratio: float = 2.0,
               video: bool = True, progress: bool = True) -> list[Path]:
    """Every picture of `seurat plot`; returns the paths written."""
    from seurat_ros.model.baselines import lift
    from seurat_ros.plotting import plot_depth_over_time, plot_tracks_3d
    from seurat_ros.scene_bag import read_gt, read_predictions

    if num_tracks < 1 or num_tracks > 60:
        raise SeuratError(f"--num-tracks {num_tracks}: must be in 1..60")
    if not (max_ratio > 1.0 and np.isfinite(max_ratio)):
        raise SeuratError(f"--max-ratio {max_ratio}: must be > 1")
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise SeuratError(f"--out {out_dir}: exists and is not a directory")
    preds = read_predictions(replayed)
    T, N = preds.ratio.shape
    if T == 0 or N == 0:
        raise SeuratError(f"{replayed}: /depth_ratios holds no tracks")
    gt = None
    if gt_bag is not None:
        gt = read_gt(gt_bag)
    elif input_bag is not None:
        from seurat_ros.bagio import open_bag

        with open_bag(input_bag) as bag:
            has_gt = "/gt/points" in bag.topics
        gt = read_gt(input_bag) if has_gt else None
    out_dir.mkdir(parents=True, exist_ok=True)
    stream = stream_input(str(input_bag), preds, out_dir, video, max_ratio, progress) if input_bag else None
    written: list[Path] = []

    # (1) depth over time
    t = frame_numbers(preds.stamps)
    if track_ids is not None:
        pos = {int(i): c for c, i in enumerate(preds.ids.tolist())}
        missing = [i for i in track_ids if i not in pos]
        if missing:
            raise SeuratError(f"--tracks: id {missing[0]} is not in {replayed}")
        cols = np.array([pos[i] for i in track_ids])
    else:
        cols = choose_tracks(preds.ratio, num_tracks)
    truth_xyz = align_gt(gt, preds.stamps, preds.ids) if gt is not None else None
    lift_z = stream.lift_z if stream is not None else None
    metric = preds.xyz is not None and np.isfinite(preds.xyz[..., 2]).any()
    if metric:
        ours = preds.xyz[..., 2]
        curves = depth_curves(cols, preds.ids, t, ours, None if truth_xyz is None else truth_xyz[..., 2], lift_z,
                              as_ratio=False, ours_name="ours: node /points")
        ylabel, title = "depth z (m)", "depth over time: the node's /points (causal fusion) against the truth"
    else:
        curves = depth_curves(cols, preds.ids, t, preds.ratio, None if truth_xyz is None else truth_xyz[..., 2],
                              lift_z, as_ratio=True)
        ylabel, title = "depth ratio d(t)/d(first)", "depth ratio over time (no /points in the replay)"
    written.append(plot_depth_over_time(out_dir / "depth_over_time.png", curves, ylabel=ylabel, title=title))

    # (2) 3D view
    if metric:
        xyz = preds.xyz
        title3 = f"lifted tracks (/points), {N} tracks"
    else:
        K = stream.K if stream is not None and stream.K is not None else (gt.K if gt is not None else None)
        if K is None:
            raise SeuratError("no /points in the replay and no camera_info (pass --input) for the 3D view")
        xyz = lift(preds.uv, preds.ratio, K).astype(np.float32)
        title3 = "tracks at depth = ratio x 1 m (relative; no /points in the replay)"
    length = np.isfinite(xyz[..., 2]).sum(axis=0)                       # (N,)
    longest = [c for c in np.argsort(-length, kind="stable")[:MAX_TRACKS_3D] if length[c] >= 2]
    tracks3d = {int(preds.ids[c]): (t, xyz[:, c]) for c in sorted(longest)}
    if tracks3d:
        written.append(plot_tracks_3d(out_dir / "tracks_3d.png", tracks3d, color_by=color_by, title=title3))
    if stream is not None:
        written += [p for p in (stream.video, stream.snapshot) if p is not None]
    summary = out_dir / "summary.json"
    tmp = summary.with_name(".summary.json.tmp")
    tmp.write_text(json.dumps(ratio_summary(preds), indent=2))
    tmp.replace(summary)
    written.append(summary)
    return written


def run(args: argparse.Namespace) -> int:
    for p in (args.replayed, args.input, args.gt):
        if p is not None and not Path(p).exists():
            raise SeuratError(f"{p}: no such file or directory")
    paths = make_plots(args.replayed, args.out, args.input, args.gt, parse_ids(args.tracks), args.num_tracks,
                       args.color_by, args.max_ratio, video=not args.no_video)
    for p in paths:
        print(p)
    return 0
