"""`seurat eval OUT --gt IN [--json FILE]` — score a prediction bag against /gt/points (CONTRACT §3).

OUT's `/points` (metric 3D tracks) are scored under every scaling mode (none, per-trajectory,
median, scale-and-shift); OUT's `/depth_ratios` are scored under per-trajectory scaling (the
ratio is the up-to-scale depth; xyz unprojected from u, v with IN's intrinsics). Frames are
matched by stamp: OUT must hold exactly IN's frames.
"""
from __future__ import annotations

import argparse
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from seurat_ros import metrics as M
from seurat_ros.errors import SeuratError

#: (table title, metric key, percent)
TABLE_COLUMNS: tuple[tuple[str, str, bool], ...] = (
    ("APD", "apd", True), ("3D-AJ", "aj", True), ("OA", "oa", True),
    ("TC", "tc", False), ("AbsRel", "absrel", False), ("δ1", "delta1", True),
)
POINT_SCALINGS: tuple[str, ...] = ("none", "per_trajectory", "median", "scale_and_shift")
#: largest number of distinct track ids eval accepts (dense (T, N) arrays are allocated)
MAX_TRACKS = 200_000
MAX_CELLS = 200_000_000


@dataclass
class CloudFrames:
    """One cloud topic, frame by frame: stamps (T,) int64 and per frame ids (n,) u32 + columns."""

    stamps: np.ndarray
    ids: list[np.ndarray]
    vis: list[np.ndarray]
    xyz: list[np.ndarray] | None = None    # (n, 3) per frame (points topics)
    uv: list[np.ndarray] | None = None     # (n, 2) per frame (ratio topics)
    ratio: list[np.ndarray] | None = None  # (n,) per frame (ratio topics)
    topic: str = ""


@dataclass
class GtArrays:
    stamps: np.ndarray       # (T,) int64
    ids: np.ndarray          # (N,) uint32, sorted
    xyz: np.ndarray          # (T, N, 3) float64, NaN where absent
    vis: np.ndarray          # (T, N) bool
    query_frame: np.ndarray  # (N,) int64: the first frame each track appears in
    extra: dict = field(default_factory=dict)


def _check_unique_stamps(frames: CloudFrames, what: str) -> None:
    s = np.asarray(frames.stamps, dtype=np.int64)
    if s.size and np.unique(s).size != s.size:
        raise SeuratError(f"{what}: {s.size - np.unique(s).size} duplicate stamps")


def gt_to_arrays(gt: CloudFrames) -> GtArrays:
    """Dense arrays of the ground truth; frames sorted by stamp, tracks by id."""
    if gt.xyz is None:
        raise SeuratError(f"{gt.topic or 'ground truth'} has no x, y, z")
    if len(gt.stamps) == 0:
        raise SeuratError(f"{gt.topic or 'ground truth'} holds no messages")
    _check_unique_stamps(gt, gt.topic or "ground truth")
    order = np.argsort(np.asarray(gt.stamps, dtype=np.int64), kind="stable")
    stamps = np.asarray(gt.stamps, dtype=np.int64)[order]
    all_ids = np.unique(np.concatenate([np.asarray(i, np.uint32) for i in gt.ids])) if gt.ids else np.zeros(0, np.uint32)
    T, N = len(stamps), len(all_ids)
    if N == 0:
        raise SeuratError(f"{gt.topic or 'ground truth'} holds no tracks")
    if N > MAX_TRACKS or T * N > MAX_CELLS:
        raise SeuratError(f"ground truth too large to score: {T} frames x {N} tracks")
    xyz = np.full((T, N, 3), np.nan)
    vis = np.zeros((T, N), bool)
    present = np.zeros((T, N), bool)
    for t, src in enumerate(order):
        cols = _columns(all_ids, gt.ids[src], f"{gt.topic} frame {t}")
        xyz[t, cols] = gt.xyz[src]
        vis[t, cols] = np.asarray(gt.vis[src], bool)
        present[t, cols] = True
    query = np.argmax(present, axis=0).astype(np.int64)  # every id is present somewhere
    return GtArrays(stamps, all_ids, xyz, vis & np.all(np.isfinite(xyz), axis=-1), query)


def _columns(all_ids: np.ndarray, ids: np.ndarray, what: str) -> np.ndarray:
    ids = np.asarray(ids, np.uint32)
    if np.unique(ids).size != ids.size:
        raise SeuratError(f"{what}: duplicate track ids")
    return np.searchsorted(all_ids, ids)


def match_frames(gt_stamps: np.ndarray, pred: CloudFrames) -> np.ndarray:
    """(T,) index into pred's frames for each gt frame; SeuratError unless the stamps are the same set."""
    _check_unique_stamps(pred, pred.topic or "prediction")
    ps = np.asarray(pred.stamps, dtype=np.int64)
    if ps.size != gt_stamps.size or not np.array_equal(np.sort(ps), gt_stamps):
        missing = np.setdiff1d(gt_stamps, ps)
        extra = np.setdiff1d(ps, gt_stamps)
        detail = []
        if missing.size:
            detail.append(f"{missing.size} ground-truth frames missing (first stamp {int(missing[0])})")
        if extra.size:
            detail.append(f"{extra.size} frames not in the ground truth (first stamp {int(extra[0])})")
        raise SeuratError(f"stamps of {pred.topic or 'the prediction'} do not match the ground truth: " + ", ".join(detail))
    return np.argsort(ps, kind="stable")


def pred_to_arrays(gt: GtArrays, pred: CloudFrames, values: str) -> tuple[np.ndarray, np.ndarray, int]:
    """Dense prediction aligned with gt: (values (T, N, C), visible (T, N), ignored ids).

    values: "xyz" (C = 3) or "uvr" (u, v, ratio; C = 3). A track missing from a frame is
    predicted occluded there with NaN values; ids that the ground truth lacks are ignored
    (their number is returned).
    """
    idx = match_frames(gt.stamps, pred)
    T, N = len(gt.stamps), len(gt.ids)
    out = np.full((T, N, 3), np.nan)
    vis = np.zeros((T, N), bool)
    unknown: set[int] = set()
    for t, src in enumerate(idx):
        ids = np.asarray(pred.ids[src], np.uint32)
        if np.unique(ids).size != ids.size:
            raise SeuratError(f"{pred.topic} at stamp {int(gt.stamps[t])}: duplicate track ids")
        pos = np.searchsorted(gt.ids, ids)
        known = (pos < N) & (gt.ids[np.minimum(pos, N - 1)] == ids)
        unknown |= set(ids[~known].tolist())
        cols = pos[known]
        if values == "xyz":
            if pred.xyz is None:
                raise SeuratError(f"{pred.topic} has no x, y, z")
            v = np.asarray(pred.xyz[src], np.float64)[known]
        elif values == "uvr":
            if pred.uv is None or pred.ratio is None:
                raise SeuratError(f"{pred.topic} has no u, v, ratio")
            v = np.concatenate([np.asarray(pred.uv[src], np.float64), np.asarray(pred.ratio[src], np.float64)[:, None]], 1)[known]
        else:
            raise ValueError(f"unknown values {values!r}")
        out[t, cols] = v
        vis[t, cols] = np.asarray(pred.vis[src], bool)[known]
    return out, vis, len(unknown)


def score_points(gt: GtArrays, pred: CloudFrames, K: np.ndarray, scalings: Sequence[str] = POINT_SCALINGS) -> dict[str, dict[str, float]]:
    """{scaling: metrics} of metric 3D tracks (/points) against the truth."""
    xyz, vis, _ = pred_to_arrays(gt, pred, "xyz")
    return {s: M.evaluate(xyz, vis, gt.xyz, gt.vis, gt.query_frame, K, s) for s in scalings}


def score_ratios(gt: GtArrays, pred: CloudFrames, K: np.ndarray) -> dict[str, float]:
    """Metrics of depth ratios (/depth_ratios) under per-trajectory scaling (depth = ratio)."""
    uvr, vis, _ = pred_to_arrays(gt, pred, "uvr")
    xyz = M.unproject(uvr[..., :2], uvr[..., 2], K)
    return M.evaluate(xyz, vis, gt.xyz, gt.vis, gt.query_frame, K, "per_trajectory")


def format_table(rows: Mapping[str, Mapping[str, float]]) -> str:
    """Rows: scaling modes (or topic/scaling); columns APD, 3D-AJ, OA (%), TC (m), AbsRel, δ1 (%)."""
    namew = max([len("scaling")] + [len(r) for r in rows])
    lines = ["  ".join(["scaling".ljust(namew)] + [c[0].rjust(8) for c in TABLE_COLUMNS])]
    for name, m in rows.items():
        cells = []
        for _, key, pct in TABLE_COLUMNS:
            v = float(m.get(key, math.nan))
            cells.append(("n/a" if not math.isfinite(v) else (f"{100 * v:.2f}" if pct else f"{v:.4f}")).rjust(8))
        lines.append("  ".join([name.ljust(namew)] + cells))
    return "\n".join(lines)


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def write_json(path: str | Path, data: Mapping) -> None:
    """Atomic JSON write (NaN as null)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        tmp.write_text(json.dumps(_jsonable(dict(data)), indent=2, sort_keys=False) + "\n")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


# ----------------------------------------------------------------------------------------------
# reading bags (seurat_ros.bagio + msg_adapters)

#: largest cloud eval reads from a bag (points per message)
MAX_POINTS = 1_000_000
_KINDS = {"points": ("x", "y", "z", "track_id", "visible"), "ratios": ("track_id", "u", "v", "ratio", "visible")}


def _cloud_columns(msg, kind: str, where: str) -> tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """(stamp_ns, ids, vis, values, uv) of one cloud; values (n, 3) xyz or (n,) ratio."""
    from seurat_ros.msg_adapters import MessageError, cloud_to_array, stamp_to_ns

    try:
        stamp = stamp_to_ns(msg.header.stamp)
        arr = cloud_to_array(msg, _KINDS[kind], max_points=MAX_POINTS)
    except MessageError as exc:
        raise SeuratError(f"{where}: {exc}") from None
    except AttributeError:
        raise SeuratError(f"{where}: not a sensor_msgs/PointCloud2") from None
    for name in _KINDS[kind]:
        dt = arr.dtype[name]
        want = "iu" if name in ("track_id", "visible") else "f"
        if dt.shape != () or dt.kind not in want + ("b" if name == "visible" else ""):
            raise SeuratError(f"{where}: field '{name}' has an unusable type {dt}")
    tid = arr["track_id"]
    if tid.dtype.kind == "i" and tid.size and int(tid.min()) < 0:
        raise SeuratError(f"{where}: negative track_id")
    ids = tid.astype(np.uint32)
    if np.unique(ids).size != ids.size:
        raise SeuratError(f"{where}: duplicate track ids")
    vis = arr["visible"] != 0
    if kind == "points":
        vals = np.stack([arr["x"], arr["y"], arr["z"]], 1).astype(np.float64)
        return stamp, ids, vis, vals, None
    uv = np.stack([arr["u"], arr["v"]], 1).astype(np.float64)
    return stamp, ids, vis, arr["ratio"].astype(np.float64), uv


def read_cloud_frames(bag, topic: str, kind: str) -> CloudFrames:
    """Every message of a cloud topic of an open `bagio.BagReader`, as CloudFrames."""
    frames = CloudFrames(stamps=np.zeros(0, np.int64), ids=[], vis=[], topic=topic)
    stamps: list[int] = []
    vals: list[np.ndarray] = []
    uvs: list[np.ndarray] = []
    for i, (_, _, msg) in enumerate(bag.messages([topic])):
        st, ids, vis, v, uv = _cloud_columns(msg, kind, f"{bag.path} {topic} message {i}")
        stamps.append(st)
        frames.ids.append(ids)
        frames.vis.append(vis)
        vals.append(v)
        if uv is not None:
            uvs.append(uv)
    frames.stamps = np.asarray(stamps, dtype=np.int64)
    if kind == "points":
        frames.xyz = vals
    else:
        frames.ratio, frames.uv = vals, uvs
    return frames


def read_gt(path: str, gt_topic: str = "/gt/points", camera_info_topic: str = "/camera_info") -> tuple[np.ndarray, CloudFrames]:
    """(K (3, 3), ground-truth frames) of a contract bag."""
    from seurat_ros.msg_adapters import MessageError, camera_info_to_intrinsics
    from seurat_ros.bagio import open_bag

    with open_bag(path) as bag:
        bag.require([gt_topic, camera_info_topic])
        K = None
        for _, _, msg in bag.messages([camera_info_topic]):
            try:
                K = camera_info_to_intrinsics(msg).K
            except MessageError as exc:
                raise SeuratError(f"{path} {camera_info_topic}: {exc}") from None
            break
        if K is None:
            raise SeuratError(f"{path}: {camera_info_topic} holds no messages")
        gt = read_cloud_frames(bag, gt_topic, "points")
    return K, gt


def read_predictions(path: str, points_topic: str = "/points", ratios_topic: str = "/depth_ratios") -> tuple[CloudFrames | None, CloudFrames | None]:
    """(points, ratios) frames of a prediction bag; None for a topic the bag lacks."""
    from seurat_ros.bagio import open_bag

    with open_bag(path) as bag:
        have = bag.topics
        points = read_cloud_frames(bag, points_topic, "points") if points_topic in have else None
        ratios = read_cloud_frames(bag, ratios_topic, "ratios") if ratios_topic in have else None
    return points, ratios


# ----------------------------------------------------------------------------------------------
# command


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("out", metavar="OUT", help="prediction bag (/points and/or /depth_ratios)")
    p.add_argument("--gt", metavar="IN", required=True, help="bag with /gt/points and /camera_info")
    p.add_argument("--json", metavar="FILE", help="also write the table as JSON")
    p.add_argument("--points-topic", default="/points")
    p.add_argument("--ratios-topic", default="/depth_ratios")
    p.add_argument("--gt-topic", default="/gt/points")
    p.add_argument("--camera-info-topic", default="/camera_info")


def evaluate_bags(out: str, gt_path: str, points_topic: str = "/points", ratios_topic: str = "/depth_ratios",
                  gt_topic: str = "/gt/points", camera_info_topic: str = "/camera_info") -> dict:
    """Read both bags and score: {"points": {scaling: metrics}, "ratios": metrics, "info": {...}}."""
    K, gt_frames = read_gt(gt_path, gt_topic, camera_info_topic)
    gt = gt_to_arrays(gt_frames)
    points, ratios = read_predictions(out, points_topic, ratios_topic)
    if points is None and ratios is None:
        raise SeuratError(f"bag {out}: missing topic {points_topic} and {ratios_topic} (nothing to score)")
    res: dict = {"info": {"frames": int(len(gt.stamps)), "tracks": int(len(gt.ids)),
                          "gt_visible_points": int(gt.vis.sum())}}
    if points is not None:
        res["points"] = score_points(gt, points, K)
    if ratios is not None:
        res["ratios"] = score_ratios(gt, ratios, K)
    return res


def run(args: argparse.Namespace) -> int:
    res = evaluate_bags(args.out, args.gt, args.points_topic, args.ratios_topic, args.gt_topic, args.camera_info_topic)
    rows: dict[str, Mapping[str, float]] = {}
    for s, m in res.get("points", {}).items():
        rows[f"points/{s}"] = m
    if "ratios" in res:
        rows["ratios/per_trajectory"] = res["ratios"]
    info = res["info"]
    print(f"{info['frames']} frames, {info['tracks']} tracks, {info['gt_visible_points']} visible ground-truth points")
    print(format_table(rows))
    if args.json:
        write_json(args.json, res)
    return 0
