"""`seurat demo` (the README's `make demo`): one synthetic scene end to end, on a fresh machine.

Stages (each a function, so they can be run and tested one by one):
1. `make_input(cfg, dir)`      a synthetic scene (fixed test seed, tracker noise on) -> `input.mcap`
                                (`/image`, `/depth` = monocular estimate, `/tracks`, `/support_tracks`,
                                `/camera_info`, `/gt/points`)
2. `replay(cfg, dir)`          the lifter pipeline with the shipped weights -> `replay.mcap`
3. `evaluate(dir)`             `seurat eval` of the replay against the truth -> `eval.json` (+ table)
4. `compare(scene, dir)`       the replay and the baselines of `seurat_ros.model.baselines` scored alike on the
                                scene (the bench's `score_depth`) -> `compare.json` (+ table)
5. `pictures(cfg, dir, rows)`  `seurat plot` pictures + the bench-style bar chart `compare.png`
Everything goes to `--out` (default `out/demo/`); the paths are printed at the end.
"""
from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from seurat_ros.config import DEFAULTS
from seurat_ros.errors import SeuratError

DEFAULT_OUT = "out/demo"
DEFAULT_FRAMES = 48
DEFAULT_SIZE = 256
DEFAULT_QUERIES = 256
#: the demo's scene: the first held-out test scene unless --seed says otherwise
DEFAULT_SEED_INDEX = 0
SLOW_METHODS = ("seurat",)   # run through the replay instead (the node's pipeline)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default=DEFAULT_OUT, metavar="DIR", help="output directory (default %(default)s)")
    p.add_argument("--seed", type=int, default=None, help="scene seed (default: the first test-split scene)")
    p.add_argument("--frames", type=int, default=DEFAULT_FRAMES, help="frames (default %(default)s)")
    p.add_argument("--size", type=int, default=DEFAULT_SIZE, help="image width and height (default %(default)s)")
    p.add_argument("--queries", type=int, default=DEFAULT_QUERIES, help="query tracks (default %(default)s)")
    p.add_argument("--family", default=None, help="camera motion family (default: drawn from the seed)")
    p.add_argument("--oracle-tracker", action="store_true", help="true 2D tracks (default: tracker noise on)")
    p.add_argument("--checkpoint", default=None, help="model checkpoint (default: the shipped weights)")
    p.add_argument("--window", type=int, default=8, help="sliding window (default 8)")
    p.add_argument("--stride", type=int, default=4, help="window stride (default 4)")
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    p.add_argument("--no-video", action="store_true", help="skip the MP4")
    p.add_argument("--no-baselines", action="store_true", help="skip the baseline comparison")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


@dataclass
class DemoConfig:
    out: Path
    seed: int
    frames: int = DEFAULT_FRAMES
    size: int = DEFAULT_SIZE
    queries: int = DEFAULT_QUERIES
    family: str | None = None
    oracle_tracker: bool = False
    checkpoint: str | None = None
    window: int = DEFAULTS.window
    stride: int = DEFAULTS.stride
    device: str = "cpu"
    video: bool = True
    baselines: bool = True
    progress: bool = True

    @property
    def input_bag(self) -> Path:
        return self.out / "input.mcap"

    @property
    def replay_bag(self) -> Path:
        return self.out / "replay.mcap"


def default_seed() -> int:
    from seurat_ros.model.synth import scene_seeds

    return int(scene_seeds("test", DEFAULT_SEED_INDEX + 1)[DEFAULT_SEED_INDEX])


def config_from_args(args: argparse.Namespace) -> DemoConfig:
    if not 8 <= args.frames <= 2000:
        raise SeuratError(f"--frames {args.frames}: must be in 8..2000")
    if not 64 <= args.size <= 2048:
        raise SeuratError(f"--size {args.size}: must be in 64..2048")
    if not 1 <= args.queries <= 20000:
        raise SeuratError(f"--queries {args.queries}: must be in 1..20000")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise SeuratError(f"--out {out}: exists and is not a directory")
    return DemoConfig(out=out, seed=default_seed() if args.seed is None else int(args.seed), frames=args.frames,
                      size=args.size, queries=args.queries, family=args.family, oracle_tracker=args.oracle_tracker,
                      checkpoint=args.checkpoint, window=args.window, stride=args.stride, device=args.device,
                      video=not args.no_video, baselines=not args.no_baselines, progress=not args.quiet)


def command(name: str, argv: list[str]) -> int:
    """Run `seurat NAME ARGV...` in this process; SeuratError propagates (one line, from that command)."""
    from seurat_ros.cli import _load, build_parser

    args = build_parser(name).parse_args([name, *argv])
    if getattr(args, "_missing", False):
        raise SeuratError(f"`seurat {name}` is not available in this build")
    rc = int(_load(name).run(args) or 0)
    if rc != 0:
        raise SeuratError(f"`seurat {name}` failed (exit {rc})")
    return rc


# ---- stages -----------------------------------------------------------------------------------

def make_scene(cfg: DemoConfig) -> Any:
    """The demo's synthetic scene (rendered: images, depth, monocular depth)."""
    from seurat_ros.model.synth import SceneConfig, TrackerNoise
    from seurat_ros.model.synth import make_scene as synth_scene

    scfg = SceneConfig(num_frames=cfg.frames, height=cfg.size, width=cfg.size, num_queries=cfg.queries,
                       family=cfg.family, render=True,
                       tracker_noise=TrackerNoise.oracle() if cfg.oracle_tracker else TrackerNoise())
    try:
        scene = synth_scene(cfg.seed, scfg)
    except ValueError as exc:
        raise SeuratError(f"cannot make the demo scene: {exc}") from None
    scene.stamps_ns = scene.frame_stamps()
    return scene


def make_input(cfg: DemoConfig, scene: Any) -> Path:
    """Stage 1: the scene as a contract bag with ground truth."""
    from seurat_ros.scene_bag import scene_summary, write_scene_bag

    cfg.out.mkdir(parents=True, exist_ok=True)
    summary = write_scene_bag(scene, cfg.input_bag, progress=cfg.progress)
    print(f"[1/5] input  {cfg.input_bag}: scene {cfg.seed} ({scene.family}), {scene_summary(summary)}")
    return cfg.input_bag


def replay(cfg: DemoConfig) -> Path:
    """Stage 2: the lifter pipeline over the input bag, as the live node would run it."""
    argv = [str(cfg.input_bag), str(cfg.replay_bag), "--window", str(cfg.window), "--stride", str(cfg.stride),
            "--device", cfg.device]
    if cfg.checkpoint:
        argv += ["--checkpoint", cfg.checkpoint]
    if not cfg.progress:
        argv.append("--no-progress")
    print("[2/5] replay ...", flush=True)
    command("replay", argv)
    return cfg.replay_bag


def evaluate(cfg: DemoConfig) -> dict:
    """Stage 3: `seurat eval` of the replay against /gt/points; returns its JSON."""
    path = cfg.out / "eval.json"
    print("[3/5] eval", flush=True)
    command("eval", [str(cfg.replay_bag), "--gt", str(cfg.input_bag), "--json", str(path)])
    return json.loads(path.read_text())


def replay_depth(scene: Any, replay_bag: Path) -> np.ndarray | None:
    """(T, N) metric depth of the replay (`/points` z) in the scene's query columns, NaN where the
    replay has none; None when the replay has no `/points`."""
    from seurat_ros.scene_bag import read_predictions

    pred = read_predictions(replay_bag)
    if pred.xyz is None:
        return None
    stamps = np.asarray(scene.frame_stamps())
    if not np.array_equal(pred.stamps, stamps):
        raise SeuratError(f"{replay_bag}: the replay's stamps differ from the scene's")
    depth = np.full(scene.query.vis.shape, np.nan, np.float32)
    col = {int(i): j for j, i in enumerate(np.asarray(scene.query.ids).tolist())}
    cols = np.array([col.get(int(i), -1) for i in pred.ids])
    ok = cols >= 0
    depth[:, cols[ok]] = pred.xyz[:, ok, 2]
    return depth


def compare(cfg: DemoConfig, scene: Any) -> dict[str, dict[str, float]]:
    """Stage 4: the replay and every baseline on the scene, scored by the bench's rules.
    Returns the bench's summary rows {method: {column: value}} (also written to compare.json)."""
    from seurat_ros.model import baselines
    from seurat_ros import bench as B

    print("[4/5] compare with the baselines", flush=True)
    results: dict = {}
    depth = replay_depth(scene, cfg.replay_bag)
    if depth is not None:
        results["seurat (replay)"] = {"all": B.score_depth(scene, depth)}
    else:
        print("      (the replay has no /points: the input has no /depth, so no metric scores for it)")
    if cfg.baselines:
        methods = {k: v for k, v in baselines.METHODS.items() if k not in SLOW_METHODS}
        res = B.run_bench([scene], methods, total=1, progress=cfg.progress)
        results.update({k: {"all": v["all"]} for k, v in res.items()})
    rows = B.summary_rows(results, "all")
    print(B.format_table(rows, f"scene {cfg.seed} ({scene.family}), {scene.num_frames} frames, "
                               f"{scene.query.num_tracks} queries; APD, 3D-AJ, d1 in %, TC in m"))
    (cfg.out / "compare.json").write_text(json.dumps({"seed": cfg.seed, "family": scene.family, "rows": rows},
                                                     indent=2, allow_nan=True))
    return rows


def pictures(cfg: DemoConfig, rows: dict[str, dict[str, float]]) -> list[Path]:
    """Stage 5: `seurat plot` pictures and the bench-style bar chart."""
    from seurat_ros import bench as B
    from seurat_ros.commands.plot import make_plots
    from seurat_ros.plotting import plot_bar_chart

    print("[5/5] pictures", flush=True)
    paths = make_plots(cfg.replay_bag, cfg.out, cfg.input_bag, cfg.input_bag, video=cfg.video,
                       progress=cfg.progress)
    if rows:
        cols = [c[0] for c in B.COLUMNS]
        paths.append(plot_bar_chart(cfg.out / "compare.png", rows, cols,
                                    title=f"seurat demo: scene {cfg.seed}",
                                    higher_is_better={c[0]: c[3] for c in B.COLUMNS}))
    return paths


def run_demo(cfg: DemoConfig) -> list[Path]:
    """All stages; returns every file written."""
    t0 = time.perf_counter()
    scene = make_scene(cfg)
    make_input(cfg, scene)
    replay(cfg)
    evaluate(cfg)
    rows = compare(cfg, scene)
    paths = pictures(cfg, rows)
    files = [cfg.input_bag, cfg.replay_bag, cfg.out / "eval.json", cfg.out / "compare.json", *paths]
    print(f"seurat demo: done in {time.perf_counter() - t0:.0f} s; wrote:")
    for p in files:
        print(f"  {p}")
    return files


def run(args: argparse.Namespace) -> int:
    run_demo(config_from_args(args))
    return 0
