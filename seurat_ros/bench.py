"""`seurat bench` logic: every registered method over held-out synthetic scenes, scored.

- `score_depth(scene, depth)`      metrics of one method's (T, N) depth on one scene, all scalings
- `run_bench(scenes, methods)`     {method: {family | "all": {scaling: metrics}}} (mean over scenes);
                                   groups of families, and the tracks of some families in bins of
                                   their true depth change (`change_bins`)
- `format_tables(results)`         the text tables (one per family and the average)
- `summary_rows(results, family)`  the headline numbers per method (the bench columns)
- `paired_rows(results, a, b)`     method a against method b scene by scene (mean difference of
                                   per-trajectory APD, its standard error, wins), per family

A method is `Scene -> (T, N) depth` (`seurat_ros.model.baselines.METHODS`); its 3D tracks are
`lift(tracker uv, depth, K)` and its visibility is the tracker's, for every method alike.
"""
from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence

import numpy as np
from tqdm import tqdm

from seurat_ros.model.baselines import lift, started_mask, track_start
from seurat_ros.model.scene import Scene
from seurat_ros import metrics as M

SCALINGS: tuple[str, ...] = ("per_trajectory", "median", "scale_and_shift")
#: (column title, scaling, metric key, higher is better) of the headline table
COLUMNS: tuple[tuple[str, str, str, bool], ...] = (
    ("APD(traj)", "per_trajectory", "apd", True),
    ("3D-AJ(traj)", "per_trajectory", "aj", True),
    ("TC(traj)", "per_trajectory", "tc", False),
    ("APD(med)", "median", "apd", True),
    ("APD(s&s)", "scale_and_shift", "apd", True),
    ("AbsRel(s&s)", "scale_and_shift", "absrel", False),
    ("d1(s&s)", "scale_and_shift", "delta1", True),
)


def prediction_of(scene: Scene, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(xyz (T, N, 3), visible (T, N)) of a method's depth: lifted tracker uv, tracker visibility."""
    T, N = scene.query.vis.shape
    depth = np.asarray(depth, dtype=np.float64)
    if depth.shape != (T, N):
        raise ValueError(f"a method must return depth of shape {(T, N)}, got {depth.shape}")
    xyz = lift(scene.query.uv, depth, scene.K)
    vis = np.asarray(scene.query.vis, bool) & started_mask(T, track_start(scene))
    return xyz, vis


def score_depth(scene: Scene, depth: np.ndarray, scalings: Sequence[str] = SCALINGS) -> dict[str, dict[str, float]]:
    """{scaling: metrics} of one method's depth on one scene against the scene's truth."""
    xyz, vis = prediction_of(scene, depth)
    gt_vis = np.asarray(scene.query_gt.vis, bool)
    return M.evaluate_all(xyz, vis, scene.query_xyz, gt_vis, track_start(scene), scene.K, tuple(scalings))


GROUP_PREFIX = "group: "
CHANGE_PREFIX = "change: "
#: edges of the bins of a track's true depth change: the range of its true log depth over the
#: frames it is evaluated and visible (0.003: a third of a percent, below the smallest APD threshold
#: of most cameras)
CHANGE_EDGES: tuple[float, ...] = (0.0, 0.003, 0.03, 0.1, np.inf)


def change_label(i: int) -> str:
    """Name of bin i of `CHANGE_EDGES`: the depth change in percent of the log depth range."""
    lo, hi = CHANGE_EDGES[i], CHANGE_EDGES[i + 1]
    return f"{CHANGE_PREFIX}< {100 * hi:g} %" if lo == 0 else (
        f"{CHANGE_PREFIX}> {100 * lo:g} %" if not np.isfinite(hi) else f"{CHANGE_PREFIX}{100 * lo:g}-{100 * hi:g} %")


def change_bins(scene: Scene) -> np.ndarray:
    """(N,) int bin of `CHANGE_EDGES` of each query track's true depth change (-1: under 2 frames)."""
    T = scene.query.vis.shape[0]
    z = np.asarray(scene.query_xyz[..., 2], np.float64)
    ok = np.asarray(scene.query_gt.vis, bool) & started_mask(T, track_start(scene)) & (z > 0)
    lz = np.log(np.where(ok, z, 1.0))
    span = np.where(ok.sum(0) >= 2, np.where(ok, lz, -np.inf).max(0) - np.where(ok, lz, np.inf).min(0), np.nan)
    out = np.full(span.shape, -1)
    fin = np.isfinite(span)
    out[fin] = np.searchsorted(np.asarray(CHANGE_EDGES), span[fin], side="right") - 1
    return out


def score_by_change(scene: Scene, depth: np.ndarray, bins: np.ndarray) -> dict[str, dict[str, dict[str, float]]]:
    """{change bin label: {"per_trajectory": metrics}} of one method on one scene's tracks, split by
    their true depth change (`bins`: `change_bins(scene)`; bins with no track are left out)."""
    xyz, vis = prediction_of(scene, depth)
    gt_vis = np.asarray(scene.query_gt.vis, bool)
    start = track_start(scene)
    out = {}
    for i in range(len(CHANGE_EDGES) - 1):
        sel = bins == i
        if sel.any():
            out[change_label(i)] = {"per_trajectory": M.evaluate(xyz[:, sel], vis[:, sel], scene.query_xyz[:, sel],
                                                                 gt_vis[:, sel], start[sel], scene.K)}
    return out


def run_bench(
    scenes: Iterable[Scene],
    methods: Mapping[str, Callable[[Scene], np.ndarray]],
    total: int | None = None,
    progress: bool = True,
    groups: Mapping[str, Sequence[str]] | None = None,
    change_families: Sequence[str] = (),
) -> dict[str, dict[str, dict[str, dict[str, float]]]]:
    """Score every method on every scene; means per camera family, per group of families
    (`groups`: {name: families}, keys "group: NAME") and over all scenes; the tracks of the
    scenes of `change_families` also by their true depth change (keys "change: ...", per-trajectory
    scaling only, the mean over scenes that have tracks in the bin).

    Returns results[method][family, "group: NAME" or "all"][scaling] = mean metrics, plus
    results[method][...]["_scenes"] = number of scenes and ["_apd_traj"] = [[scene, APD], ...]
    (per-trajectory APD of each scene by its index in `scenes`: `paired_rows`). Scenes are
    consumed one at a time (nothing is kept but the scores).
    """
    per: dict[str, dict[str, list[tuple[int, dict[str, dict[str, float]]]]]] = {m: {} for m in methods}
    bar = tqdm(scenes, total=total, desc="bench", unit="scene", disable=not progress)
    for i, scene in enumerate(bar):
        bins = change_bins(scene) if scene.family in change_families else None   # once per scene
        for name, fn in methods.items():
            bar.set_postfix_str(f"{scene.family}/{name}")
            depth = fn(scene)
            per[name].setdefault(scene.family, []).append((i, score_depth(scene, depth)))
            if bins is not None:
                for label, scores in score_by_change(scene, depth, bins).items():
                    per[name].setdefault(label, []).append((i, scores))
    results: dict = {}
    for name, fams in per.items():
        results[name] = {}
        all_rows: list[tuple[int, dict[str, dict[str, float]]]] = []
        for fam, rows in sorted(fams.items()):
            results[name][fam] = _cell(rows)
            if fam.startswith(CHANGE_PREFIX):
                results[name][fam]["_families"] = list(change_families)
            else:
                all_rows += rows
        for g, members in (groups or {}).items():
            rows = [r for f in members for r in fams.get(f, [])]
            if rows:
                results[name][GROUP_PREFIX + g] = _cell(rows)
        results[name]["all"] = _cell(all_rows)
    return results


def _cell(rows: list[tuple[int, dict[str, dict[str, float]]]]) -> dict:
    """One results cell from (scene index, {scaling: metrics}) rows: the mean metrics per
    scaling, the number of scenes and each scene's per-trajectory APD."""
    if not rows:
        return {"_scenes": 0, "_apd_traj": []}
    scores = [r for _, r in rows]
    out: dict = {s: M.mean_metrics([r[s] for r in scores]) for s in scores[0]}
    out["_scenes"] = len(rows)
    out["_apd_traj"] = [[int(i), float(r.get("per_trajectory", {}).get("apd", np.nan))] for i, r in rows]
    return out


def families_of(results: Mapping) -> list[str]:
    """Camera families present in `results`, sorted, then the groups, then "all", then the depth
    change bins (in the order of `CHANGE_EDGES`)."""
    fams: set[str] = set()
    groups: list[str] = []
    changes: set[str] = set()
    for per_fam in results.values():
        fams |= {f for f in per_fam if f != "all" and not f.startswith((GROUP_PREFIX, CHANGE_PREFIX))}
        groups += [g for g in per_fam if g.startswith(GROUP_PREFIX) and g not in groups]
        changes |= {f for f in per_fam if f.startswith(CHANGE_PREFIX)}
    ordered = [change_label(i) for i in range(len(CHANGE_EDGES) - 1)]
    return sorted(fams) + groups + ["all"] + [c for c in ordered if c in changes]


def is_family(key: str) -> bool:
    """Whether a key of `results[method]` is a camera family (not a group, a change bin or "all")."""
    return key != "all" and not key.startswith((GROUP_PREFIX, CHANGE_PREFIX))


def summary_rows(results: Mapping, family: str = "all") -> dict[str, dict[str, float]]:
    """{method: {column title: value}} of the headline table for one family."""
    out: dict[str, dict[str, float]] = {}
    for name, per_fam in results.items():
        if family not in per_fam:
            continue
        cell = per_fam[family]
        out[name] = {title: float(cell.get(s, {}).get(k, np.nan)) for title, s, k, _ in COLUMNS}
    return out


def format_table(rows: Mapping[str, Mapping[str, float]], title: str) -> str:
    """A fixed-width text table: one row per method, the bench columns."""
    heads = [c[0] for c in COLUMNS]
    namew = max([len("method")] + [len(n) for n in rows])
    lines = [title, "  ".join(["method".ljust(namew)] + [h.rjust(11) for h in heads])]
    for name, vals in rows.items():
        cells = []
        for (h, _, key, _) in COLUMNS:
            v = vals.get(h, np.nan)
            pct = key in ("apd", "aj", "delta1")
            cells.append(("n/a" if not np.isfinite(v) else (f"{100 * v:.1f}" if pct else f"{v:.4f}")).rjust(11))
        lines.append("  ".join([name.ljust(namew)] + cells))
    return "\n".join(lines)


def format_tables(results: Mapping) -> str:
    """One table per camera family and the average over all scenes (APD, AJ, d1 in %)."""
    blocks = []
    for fam in families_of(results):
        n = max((int(r.get(fam, {}).get("_scenes", 0)) for r in results.values()), default=0)
        if fam.startswith(CHANGE_PREFIX):
            fams = ", ".join(next(r[fam]["_families"] for r in results.values() if fam in r))
            blocks.append(format_table(summary_rows(results, fam), f"== tracks of {fams} whose true depth changes by "
                                       f"{fam[len(CHANGE_PREFIX):]} ({n} scenes; per-trajectory columns) =="))
            continue
        label = ("average over all scenes" if fam == "all" else
                 f"{fam.replace(GROUP_PREFIX, 'group ')}" if fam.startswith(GROUP_PREFIX) else f"family {fam}")
        blocks.append(format_table(summary_rows(results, fam), f"== {label} ({n} scenes) =="))
    return "\n\n".join(blocks)


# ----------------------------------------------------------------------------------------------
# paired comparison of two rows


def paired_rows(results: Mapping, a: str, b: str) -> list[dict]:
    """Row `a` against row `b` scene by scene: for every family, group, "all" and change bin that
    both have, the mean over their common scenes of the difference of per-trajectory APD (a - b),
    its standard error (the scenes' differences, ddof 1; NaN with one scene), and on how many
    scenes a scored higher. Both rows see the same scenes, so the scene-to-scene spread that
    dominates one row's mean (one hard scene, a few easy ones) cancels: a difference several
    standard errors from 0 is one the test split agrees on."""
    def per_scene(row: str, fam: str) -> dict[int, float]:
        return {int(i): v for i, v in results.get(row, {}).get(fam, {}).get("_apd_traj", [])}

    rows = []
    for fam in families_of(results):
        pa, pb = per_scene(a, fam), per_scene(b, fam)
        common = sorted(i for i in set(pa) & set(pb) if np.isfinite(pa[i]) and np.isfinite(pb[i]))
        if not common:
            continue
        d = np.array([pa[i] - pb[i] for i in common])
        se = float(np.std(d, ddof=1) / np.sqrt(d.size)) if d.size > 1 else float("nan")
        rows.append({"family": fam, "scenes": int(d.size), "mean_a": float(np.mean([pa[i] for i in common])),
                     "mean_b": float(np.mean([pb[i] for i in common])), "difference": float(d.mean()),
                     "standard_error": se, "wins": int((d > 0).sum()), "losses": int((d < 0).sum())})
    return rows


def format_paired(rows: Sequence[Mapping], a: str, b: str) -> str:
    """The paired table (per-trajectory APD in %; difference ± standard error)."""
    lines = [f"== paired: {a} against {b}, scene by scene; per-trajectory APD, difference +- standard error ==",
             f"{'family':<28}{'scenes':>7}{a[:16]:>17}{b[:16]:>17}{'difference':>18}{'wins':>8}"]
    for r in rows:
        se = r["standard_error"]
        diff = f"{100 * r['difference']:+.1f}" + (f" +- {100 * se:.1f}" if np.isfinite(se) else "")
        lines.append(f"{r['family'].replace(GROUP_PREFIX, 'group '):<28}{r['scenes']:>7}{100 * r['mean_a']:>17.1f}"
                     f"{100 * r['mean_b']:>17.1f}{diff:>18}{r['wins']:>5}/{r['scenes']:<2}")
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------
# leave-family-out study

#: a held-out family passes when its score is at least this fraction of the in-family one (issue 11)
HELD_OUT_TARGET = 0.85


def held_out_rows(results: Mapping, out_row: str, in_row: str, held_out: Sequence[str],
                  scaling: str = "per_trajectory", key: str = "apd") -> list[dict]:
    """The leave-family-out comparison of two rows trained alike but for the families `held_out`
    (`out_row` never saw them, `in_row` did): one row per family present in both, with the two
    scores side by side (`key` under `scaling`, per-trajectory APD by default), their ratio and
    whether the family was held out; then the mean over the families that both were trained on
    ("trained in by both": the two runs' in-family parity)."""
    rows, shared = [], []
    fams = [f for f in families_of(results) if is_family(f)]
    for fam in fams:
        a = results.get(in_row, {}).get(fam, {}).get(scaling, {}).get(key)
        b = results.get(out_row, {}).get(fam, {}).get(scaling, {}).get(key)
        if a is None or b is None:
            continue
        row = {"family": fam, "held_out": fam in held_out, "in_family": float(a), "held_out_score": float(b),
               "ratio": float(b / a) if a > 0 else float("nan")}
        (rows if row["held_out"] else shared).append(row)
    if shared:
        a = float(np.mean([r["in_family"] for r in shared]))
        b = float(np.mean([r["held_out_score"] for r in shared]))
        rows.append({"family": "trained in by both", "held_out": False, "in_family": a, "held_out_score": b,
                     "ratio": b / a if a > 0 else float("nan")})
    return rows


def format_held_out(rows: Sequence[Mapping], out_row: str, in_row: str, held_out: Sequence[str]) -> str:
    """The leave-family-out table (per-trajectory APD in %)."""
    lines = [f"== leave-family-out: {out_row} (trained without {', '.join(held_out)}) against {in_row} "
             f"(trained on every family); per-trajectory APD, target ratio >= {HELD_OUT_TARGET} ==",
             f"{'family':<20}{'held out':>9}{in_row[:14]:>15}{out_row[:14]:>15}{'ratio':>8}"]
    for r in rows:
        mark = "yes" if r["held_out"] else ""
        lines.append(f"{r['family']:<20}{mark:>9}{100 * r['in_family']:>15.1f}{100 * r['held_out_score']:>15.1f}"
                     f"{r['ratio']:>8.2f}")
    return "\n".join(lines)
