"""`seurat bench` — accuracy of every registered method on held-out synthetic scenes (CONTRACT §3).

Scenes: `scene_seeds("test", ...)` of the synthetic world, `--scenes` per camera family, rendered
with monocular depth, tracker noise on (`--oracle-tracker` turns it off). Methods: the baselines
of `seurat_ros.model.baselines` and whatever else registered itself there (the model does so when
`seurat_ros.model.predict` is importable). `--depth`: the kind of depth source the methods get - "mono"
(the scene's monocular depth; rows under the method's name), "camera" (a simulated depth camera,
`seurat_ros.model.depth_sources`; rows named `METHOD@camera`) or both (default); `oracle` ignores the depth
source and is scored once. Prints one table per family and the average, writes JSON and a
PNG bar chart. `--method NAME --write-bag OUT --seed S` instead writes that method's prediction
for one scene of the world `seurat synth --seed S` writes, as a bag (/depth_ratios + /points) for
`seurat eval`.
"""
from __future__ import annotations

import argparse
import importlib
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from seurat_ros.errors import SeuratError

DEFAULT_FRAMES = 24
DEFAULT_SCENES = 5
MAX_FRAMES = 2000
MAX_SCENES = 1000
#: the group of families whose tracks are also scored by their true depth change: with a static
#: camera, a track's depth changes only when its point moves by itself
CHANGE_GROUP = "static camera"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenes", type=int, default=DEFAULT_SCENES, metavar="N", help="test scenes per camera family (default %(default)s)")
    p.add_argument("--frames", type=int, default=DEFAULT_FRAMES, metavar="T", help="frames per scene (default %(default)s)")
    p.add_argument("--family", action="append", metavar="NAME", help="only this camera family (repeatable)")
    p.add_argument("--method", action="append", metavar="NAME", help="only this method (repeatable)")
    p.add_argument("--oracle-tracker", action="store_true", help="true 2D tracks instead of the noisy tracker")
    p.add_argument("--static-drift", type=int, default=0, metavar="N",
                   help="also measure static drift: |log ratio| of static points after 100 frames on N static-camera "
                        "test scenes, for the model (--checkpoint) in the node's configuration, plain, symmetric and "
                        "with the held-still reference the other way")
    p.add_argument("--checkpoint", metavar="PATH", help="model weights for the \"seurat\" method (default: the shipped ones)")
    p.add_argument("--extra", action="append", default=[], metavar="NAME=CKPT[,window=W,stride=S,metric=M]",
                   help="another model row, e.g. an ablation: seurat_1branch=runs/abl/best.pt, "
                        "seurat_whole=runs/whole/best.pt,window=0 (window 0: the whole sequence at once), "
                        "seurat_causal=model/weights/seurat.pt,metric=causal, "
                        "seurat_bf16=model/weights/seurat.pt,precision=bf16_weights (precision fp32 | bf16 | "
                        "bf16_weights; also iters=K, symmetric=1: average with the time-reversed window, "
                        "still_reference=0|1: the held-still reference off/on, background_reference=0|1: the "
                        "background reference (still or turning camera) off/on, background_homography=0|1: its turning-"
                        "camera part off/on, background_queries=0|1: tracks that move as the background does "
                        "given its depth ratio off/on, background_rotation=0|1: the turning camera fitted as "
                        "rotations with the intrinsics (1) or as homographies (0), supports=lk: the supporting grid "
                        "tracked by Lucas-Kanade on the images, as the node does from /image, anchor=A: the window "
                        "frame the chain passes through, 0 the paper's, fusion=FILE: the causal fusion's presets from "
                        "this JSON, as `python -m seurat_ros.model.lifting.fusion_fit --out FILE` writes it) "
                        "(repeatable)")
    p.add_argument("--held-out", action="append", default=[], metavar="OUT=IN",
                   help="leave-family-out study: compare --extra row OUT, whose checkpoint was trained without some "
                        "families (seurat train --exclude-family), with row IN, trained alike on every family, on "
                        "each family side by side (repeatable)")
    p.add_argument("--paired", action="append", default=[], metavar="A=B",
                   help="compare row A with row B scene by scene: per family, the mean difference of their "
                        "per-trajectory APD, its standard error and on how many scenes A scored higher (repeatable; "
                        "e.g. accel_node=seurat_node)")
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda"), help="device of the model (default cpu)")
    p.add_argument("--json", default="out/bench.json", metavar="FILE", help="results as JSON (default %(default)s)")
    p.add_argument("--png", default="out/bench.png", metavar="FILE", help="bar chart (default %(default)s)")
    p.add_argument("--write-bag", metavar="OUT", help="with one --method and --seed: write its prediction bag")
    p.add_argument("--seed", type=int, metavar="S", help="scene seed for --write-bag")
    p.add_argument("--depth", default="both", choices=("mono", "camera", "both"),
                   help="depth source of the methods: the monocular network, a depth camera (rows METHOD@camera) "
                        "or both (default)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


# ----------------------------------------------------------------------------------------------
# methods and scenes


#: options of an --extra row: the lifter's, then the predictor's (seurat_ros.model.predict.PREDICTOR_OPTIONS)
EXTRA_KEYS = ("window", "stride", "anchor", "grid", "metric", "precision", "iters", "symmetric", "still_reference",
              "background_reference", "background_homography", "background_queries", "background_rotation", "supports",
              "fusion")


def parse_extra(specs: list[str]) -> dict[str, dict]:
    """`NAME=CKPT[,key=value...]` -> {NAME: {"checkpoint": CKPT, key: value}} for
    `seurat_ros.model.predict.register_seurat_methods` (window, stride, grid, iters, symmetric as int;
    metric; precision fp32 | bf16 | bf16_weights)."""
    out: dict[str, dict] = {}
    for spec in specs:
        name, sep, rest = spec.partition("=")
        parts = rest.split(",") if sep else []
        if not name or not parts or not parts[0]:
            raise SeuratError(f"--extra {spec!r}: expected NAME=CHECKPOINT[,window=W,stride=S,metric=M]")
        entry: dict = {"checkpoint": parts[0]}
        for kv in parts[1:]:
            k, eq, v = kv.partition("=")
            if not eq or k not in EXTRA_KEYS:
                raise SeuratError(f"--extra {spec!r}: unknown option {kv!r} ({', '.join(EXTRA_KEYS)})")
            try:
                entry[k] = v if k in ("metric", "precision", "supports", "fusion") else int(v)
            except ValueError:
                raise SeuratError(f"--extra {spec!r}: {k} must be an integer") from None
        out[name] = entry
    return out


def load_methods(checkpoint: str | None = None, device: str = "cpu", extra: dict[str, dict] | None = None) -> dict:
    """The registry, after the model registered itself ("seurat" from the shipped weights or
    `checkpoint`, when `seurat_ros.model.predict` is in this build and the weights exist)."""
    from seurat_ros.model import baselines

    try:
        predict = importlib.import_module("seurat_ros.model.predict")
    except ModuleNotFoundError as exc:
        if exc.name != "seurat_ros.model.predict":
            raise
        predict = None
    if checkpoint is not None and not Path(checkpoint).is_file():
        raise SeuratError(f"--checkpoint {checkpoint}: no such file")
    if predict is not None and hasattr(predict, "register_seurat_methods"):
        try:
            predict.register_seurat_methods(extra=extra, weights=checkpoint, device=device)
        except (ValueError, OSError) as exc:
            raise SeuratError(f"cannot load the model: {exc}") from None
    elif checkpoint is not None or extra:
        raise SeuratError("--checkpoint given but the model (seurat_ros.model.predict) is not in this build")
    return dict(baselines.METHODS)


def select_methods(methods: dict, names: list[str] | None) -> dict:
    if not names:
        return methods
    unknown = [n for n in names if n not in methods]
    if unknown:
        raise SeuratError(f"unknown method {unknown[0]!r} (known: {', '.join(sorted(methods))})")
    return {n: methods[n] for n in names}


def _synth():
    try:
        return importlib.import_module("seurat_ros.model.synth")
    except ModuleNotFoundError as exc:
        if exc.name == "seurat_ros.model.synth":
            raise SeuratError("the synthetic world (seurat_ros.model.synth) is not available in this build") from None
        raise


def scene_config(frames: int, oracle_tracker: bool, family: str | None = None, varied: bool = True):
    """A SceneConfig that renders mono depth, with the tracker noise on or off: the varied world
    (every image shape, frame rate and tracker-noise strength: the test split), or with
    varied=False the world `seurat synth` writes (256x256, 30 Hz, one tracker-noise setting)."""
    synth = _synth()
    varied = varied and hasattr(synth, "IMAGE_SIZES")
    noise = synth.TrackerNoise.oracle() if oracle_tracker else (
        synth.TrackerNoise.family() if varied else synth.TrackerNoise())
    kw = {"num_frames": int(frames), "tracker_noise": noise}
    if varied:
        kw.update(image_sizes=synth.IMAGE_SIZES, frame_rates=synth.FRAME_RATES)
    names = set(getattr(synth.SceneConfig, "__dataclass_fields__", {}))
    if "render" in names:
        kw["render"] = True
    for flag in ("mono_depth", "render_mono_depth"):
        if flag in names:
            kw[flag] = True
    if family is not None and "family" in names:
        kw["family"] = family
    return synth.SceneConfig(**kw)


def families() -> list[str]:
    return list(_synth().CAMERA_FAMILIES)


def bench_scene_list(n_per_family: int, fams: list[str]) -> list[tuple[str, int]]:
    """(family, seed) of the held-out test scenes: `n_per_family` test seeds per family."""
    synth = _synth()
    seeds = [int(s) for s in synth.scene_seeds("test", n_per_family * len(fams))]
    return [(fams[i % len(fams)], s) for i, s in enumerate(seeds)]


def make_bench_scene(family: str, seed: int, frames: int, oracle_tracker: bool):
    synth = _synth()
    scene = synth.make_scene(int(seed), scene_config(frames, oracle_tracker, family))
    if scene.mono_depth is None:
        raise SeuratError("the synthetic world rendered no mono depth (needed by the baselines)")
    return scene


def iter_scenes(plan: list[tuple[str, int]], frames: int, oracle_tracker: bool) -> Iterator:
    for fam, seed in plan:
        yield make_bench_scene(fam, seed, frames, oracle_tracker)


#: methods that do not read the depth source (scored once, not per kind)
DEPTH_FREE = ("oracle",)


def with_depth_kinds(methods: dict, depth: str) -> dict:
    """The rows of `methods` for the kinds of depth source in `depth` ("mono", "camera",
    "both"): camera rows are named METHOD@camera and see the scene with a depth camera's maps
    (`seurat_ros.model.depth_sources.scene_with_depth`, computed once per scene)."""
    from seurat_ros.model.depth_sources import scene_with_depth

    memo: dict = {}

    def camera_scene(scene):
        if memo.get("id") is not scene:
            memo["id"], memo["scene"] = scene, scene_with_depth(scene, "camera")
        return memo["scene"]

    out = {}
    if depth in ("mono", "both"):
        out.update(methods)
    if depth in ("camera", "both"):
        for name, fn in methods.items():
            if name in DEPTH_FREE:
                out.setdefault(name, fn)
                continue
            out[f"{name}@camera"] = (lambda scene, fn=fn: fn(camera_scene(scene)))
    return out


# ----------------------------------------------------------------------------------------------
# writing a prediction bag


def write_prediction_bag(out: str, scene, depth: np.ndarray, frame_id: str = "camera_optical_frame") -> int:
    """/depth_ratios and /points of one method on one scene (stamps of the scene); returns messages written."""
    from seurat_ros.model.baselines import depth_to_ratio, lift, started_mask, track_start
    from seurat_ros.msg_adapters import ROSBAGS, make_points_cloud, make_ratio_cloud
    from seurat_ros.bagio import BagWriter

    T, N = scene.query.vis.shape
    start = track_start(scene)
    ratio = depth_to_ratio(depth, start)  # (T, N)
    xyz = lift(scene.query.uv, depth, scene.K)  # (T, N, 3)
    known = started_mask(T, start) & np.isfinite(ratio) & np.all(np.isfinite(xyz), -1)
    stamps = scene.frame_stamps()
    frame_id = str(scene.meta.get("frame_id", frame_id))
    with BagWriter(out) as bw:
        bw.add_topic("/depth_ratios", "sensor_msgs/msg/PointCloud2")
        bw.add_topic("/points", "sensor_msgs/msg/PointCloud2")
        for t in range(T):
            sel = known[t]
            hdr = ROSBAGS.header(int(stamps[t]), frame_id)
            ids, vis = scene.query.ids[sel], scene.query.vis[t, sel]
            bw.write("/depth_ratios", make_ratio_cloud(ROSBAGS, hdr, ids, scene.query.uv[t, sel], ratio[t, sel].astype(np.float32), vis), int(stamps[t]))
            bw.write("/points", make_points_cloud(ROSBAGS, hdr, ids, xyz[t, sel].astype(np.float32), vis), int(stamps[t]))
        return bw.count


# ----------------------------------------------------------------------------------------------
# command


def _check_args(args: argparse.Namespace) -> None:
    if not 1 <= args.scenes <= MAX_SCENES:
        raise SeuratError(f"--scenes must be in [1, {MAX_SCENES}], got {args.scenes}")
    if not 3 <= args.frames <= MAX_FRAMES:
        raise SeuratError(f"--frames must be in [3, {MAX_FRAMES}], got {args.frames}")
    if args.write_bag is not None:
        if not args.method or len(args.method) != 1:
            raise SeuratError("--write-bag needs exactly one --method")
        if args.seed is None:
            raise SeuratError("--write-bag needs --seed")
    elif args.seed is not None:
        raise SeuratError("--seed is only used with --write-bag")


def run(args: argparse.Namespace) -> int:
    from seurat_ros import bench as B
    from seurat_ros.commands.eval import write_json
    from seurat_ros.model.lifting.predictor import keep_freed_memory

    _check_args(args)
    keep_freed_memory()  # process-wide, as the node and replay run (docs/perf.md)
    methods = select_methods(load_methods(args.checkpoint, args.device, parse_extra(args.extra)), args.method)
    fams = families()
    if args.family:
        bad = [f for f in args.family if f not in fams]
        if bad:
            raise SeuratError(f"unknown camera family {bad[0]!r} (known: {', '.join(fams)})")
        fams = list(args.family)

    if args.write_bag is not None:
        name = next(iter(methods))
        synth = _synth()
        scene = synth.make_scene(int(args.seed), scene_config(args.frames, args.oracle_tracker, varied=False))
        n = write_prediction_bag(args.write_bag, scene, methods[name](scene))
        print(f"wrote {args.write_bag}: {name} on scene {args.seed} ({scene.family}), {scene.num_frames} frames, {n} messages")
        return 0

    plan = bench_scene_list(args.scenes, fams)
    t0 = time.perf_counter()
    methods = with_depth_kinds(methods, args.depth)
    pairs = held_out_pairs(args)
    missing = [n for o, i, _ in pairs for n in (o, i) if n not in methods]
    if missing:
        raise SeuratError(f"--held-out: row {missing[0]!r} is not benched (add it with --method / --extra)")
    paired = paired_specs(args.paired, methods)
    groups = dict(getattr(_synth(), "FAMILY_GROUPS", None) or {})
    results = B.run_bench(iter_scenes(plan, args.frames, args.oracle_tracker), methods, total=len(plan),
                          progress=not args.no_progress, groups=groups,
                          change_families=groups.get(CHANGE_GROUP, ()))
    seconds = time.perf_counter() - t0
    tracker = "oracle tracker" if args.oracle_tracker else "noisy tracker"
    kinds = {"mono": "monocular depth", "camera": "depth camera (rows @camera)",
             "both": "monocular depth and a depth camera (rows @camera)"}[args.depth]
    print(f"seurat bench: {len(plan)} test scenes, {args.frames} frames, {tracker}, {kinds}; "
          f"APD, 3D-AJ, δ1 in %, TC in m; {seconds:.0f} s")
    print(B.format_tables(results))
    meta = {"scenes": len(plan), "frames": args.frames, "oracle_tracker": bool(args.oracle_tracker),
            "depth": args.depth, "families": fams, "methods": list(methods), "plan": [[f, s] for f, s in plan],
            "seconds": round(seconds, 1)}
    if args.json:
        write_json(args.json, {"meta": meta, "results": results, "summary": B.summary_rows(results, "all")})
        print(f"wrote {args.json}")
    if args.png:
        from seurat_ros.plotting import plot_bar_chart

        cols = [c[0] for c in B.COLUMNS]
        plot_bar_chart(args.png, B.summary_rows(results, "all"), cols, title=f"seurat bench ({len(plan)} scenes, {tracker})",
                       higher_is_better={c[0]: c[3] for c in B.COLUMNS})
        print(f"wrote {args.png}")
    held = {}
    for out_row, in_row, fams_out in pairs:
        rows = B.held_out_rows(results, out_row, in_row, fams_out)
        print("\n" + B.format_held_out(rows, out_row, in_row, fams_out))
        held[out_row] = {"in_family_row": in_row, "families": list(fams_out), "rows": rows}
    compared = {}
    for a, b in paired:
        compared[f"{a}={b}"] = rows = B.paired_rows(results, a, b)
        print("\n" + B.format_paired(rows, a, b))
    sections = {k: v for k, v in (("held_out", held), ("paired", compared)) if v}
    if args.json and sections:
        extend_json(args.json, sections)
    if args.static_drift > 0:
        drift = static_drift_rows(args)
        print("\n== static drift: static points of static-camera test scenes (node configuration) ==")
        for name, d in drift.items():
            print(f"{name}: {d.row()}")
        if args.json:
            extend_json(args.json, {"static_drift": {n: vars(d) for n, d in drift.items()}})
    return 0


def extend_json(path: str, sections: dict) -> None:
    """Add `sections` to the bench JSON already written at `path` (the tables come first, so a
    long static-drift run that fails leaves them)."""
    import json

    from seurat_ros.commands.eval import write_json

    doc = json.loads(Path(path).read_text())
    doc.update(sections)
    write_json(path, doc)


def paired_specs(specs: list[str], methods: dict) -> list[tuple[str, str]]:
    """(A, B) of every --paired A=B, both rows of this bench."""
    out = []
    for spec in specs:
        a, sep, b = spec.partition("=")
        if not sep or not a or not b or a == b:
            raise SeuratError(f"--paired {spec!r}: expected A=B, two different rows")
        for n in (a, b):
            if n not in methods:
                raise SeuratError(f"--paired {spec!r}: row {n!r} is not benched (add it with --method / --extra)")
        out.append((a, b))
    return out


def held_out_pairs(args: argparse.Namespace) -> list[tuple[str, str, tuple[str, ...]]]:
    """(OUT row, IN row, families OUT's checkpoint was not trained on) of every --held-out."""
    from seurat_ros.model.run_files import trained_families

    extra = parse_extra(args.extra)
    out = []
    for spec in args.held_out:
        o, sep, i = spec.partition("=")
        if not sep or o not in extra or not i:
            raise SeuratError(f"--held-out {spec!r}: expected OUT=IN with OUT an --extra row")
        trained = trained_families(extra[o]["checkpoint"])
        held = tuple(f for f in _synth().CAMERA_FAMILIES if trained and f not in trained)
        if not held:
            raise SeuratError(f"--held-out {spec!r}: {extra[o]['checkpoint']} was trained on every family")
        out.append((o, i, held))
    return out


def static_drift_rows(args: argparse.Namespace) -> dict:
    """{row: Drift} of the shipped (or --checkpoint) weights in the node's configuration
    (`seurat_ros.drift.synthetic_static_drift`): as configured, time-symmetric, with the held-still
    reference switched the other way from the checkpoint's, with the background reference switched
    the other way from the node's, and chained through window frame 2 (`chain_anchor`; frame 0
    where the node's default is 2)."""
    from seurat_ros.model.predict import predict_scene
    from seurat_ros.model.shipped import default_weights
    from seurat_ros.model.lifting.predictor import WindowPredictor
    from seurat_ros.drift import synthetic_static_drift
    from seurat_ros.config import DEFAULTS

    ck = args.checkpoint or str(default_weights())
    rows = {}
    bg = DEFAULTS.background_reference
    node = WindowPredictor.from_checkpoint(ck, device=args.device, iters=DEFAULTS.iterations, background_reference=bg)
    trained_still = node.still_reference              # as the checkpoint was trained; the third row flips it
    other_anchor = 2 if DEFAULTS.chain_anchor != 2 else 0
    # suffix: (the predictor's options beyond the node's, chain anchor)
    variants = {"": ({}, DEFAULTS.chain_anchor), "_symmetric": ({"symmetric": True}, DEFAULTS.chain_anchor),
                "_still_reference_" + ("off" if trained_still else "on"):
                    ({"still_reference": not trained_still}, DEFAULTS.chain_anchor),
                "_background_reference_" + ("off" if bg else "on"): ({"background_reference": not bg}, DEFAULTS.chain_anchor),
                f"_chain_anchor_{other_anchor}": ({}, other_anchor)}
    for suffix, (kw, anchor) in variants.items():
        p = (WindowPredictor(node.net, device=args.device, iters=DEFAULTS.iterations, **{"background_reference": bg, **kw})
             if kw else node)
        fn = lambda sc, p=p, a=anchor: predict_scene(sc, p, metric="none", grid=DEFAULTS.support_grid,  # noqa: E731
                                                     anchor=a)["ratio"]
        rows["seurat_node" + suffix] = synthetic_static_drift(fn, args.static_drift, progress=not args.no_progress)
    return rows
