"""`seurat synth OUT`: an evaluation bag from the synthetic world, ground truth included (CONTRACT §3).

OUT is a rosbag2 directory, or a single MCAP file when it ends in `.mcap`. The scene is
`seurat_ros.model.synth.make_scene(seed, SceneConfig(...))`; the bag layout is `seurat_ros.scene_bag`.
"""
from __future__ import annotations

import argparse
import time

from seurat_ros.errors import SeuratError

SPLIT_CHOICES = ("train", "val", "test")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("out", metavar="OUT", help="output bag: a directory, or a single file if it ends in .mcap")
    p.add_argument("--seed", type=int, default=None,
                   help="scene seed (default: scene --index of --split)")
    p.add_argument("--split", default="test", choices=SPLIT_CHOICES,
                   help="split whose scenes --index counts (default: test)")
    p.add_argument("--index", type=int, default=0, help="which scene of --split when --seed is not given (default 0)")
    p.add_argument("--frames", type=int, default=24, help="number of frames T (default 24)")
    p.add_argument("--size", type=int, default=256, help="image width and height in pixels (default 256)")
    p.add_argument("--width", type=int, default=None, help="image width (overrides --size)")
    p.add_argument("--height", type=int, default=None, help="image height (overrides --size)")
    p.add_argument("--queries", type=int, default=256, help="number of query tracks N (default 256)")
    p.add_argument("--family", default=None,
                   help="camera motion: static, dolly, orbit, shake, rotation (default: drawn from the seed)")
    p.add_argument("--oracle-tracker", action="store_true", help="tracks are the truth (no tracker noise)")
    p.add_argument("--mono-strength", type=float, default=1.0,
                   help="error strength of the monocular depth on /depth (0 = true depth; default 1)")
    p.add_argument("--depth-kind", default="mono", choices=("mono", "camera"),
                   help="/depth from a monocular network (the scene's mono depth: flicker, smooth errors; default) "
                        "or a depth camera (small noise growing with depth, no flicker, holes at edges, "
                        "beyond 20 m and in speckles)")
    p.add_argument("--depth-encoding", default="32FC1", choices=("32FC1", "16UC1"),
                   help="/depth as 32FC1 metres (holes NaN; default) or 16UC1 millimetres (holes 0)")
    p.add_argument("--rate", type=float, default=30.0, help="frame rate of the stamps in Hz (default 30)")
    p.add_argument("--frame-id", default="camera_optical_frame", help="header.frame_id of every message")
    p.add_argument("--no-images", action="store_true", help="omit /image (smaller bag)")
    p.add_argument("--tracks-only", action="store_true",
                   help="do not render: no /image and no /depth (fast; tracks and ground truth only)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _synth(*names: str):
    """Names from seurat_ros.model.synth (the synthetic world), or a one-line SeuratError when it is missing."""
    try:
        import seurat_ros.model.synth as synth
    except ImportError as exc:
        raise SeuratError(f"the synthetic world is not available in this build ({exc})") from None
    return tuple(getattr(synth, n) for n in names)


def _positive(name: str, value, minimum=1) -> None:
    if value is None or not value >= minimum:
        raise SeuratError(f"--{name} must be >= {minimum}, got {value}")


def build_config(args: argparse.Namespace):
    """(seed, SceneConfig) of the arguments; bad values raise SeuratError with a one-line reason."""
    import math

    CAMERA_FAMILIES, SceneConfig, TrackerNoise, scene_seeds, validate_config = _synth(
        "CAMERA_FAMILIES", "SceneConfig", "TrackerNoise", "scene_seeds", "validate_config")

    _positive("frames", args.frames, 2)
    _positive("queries", args.queries)
    width = args.size if args.width is None else args.width
    height = args.size if args.height is None else args.height
    _positive("width" if args.width is not None else "size", width, 16)
    _positive("height" if args.height is not None else "size", height, 16)
    if not (math.isfinite(args.mono_strength) and args.mono_strength >= 0):
        raise SeuratError(f"--mono-strength must be finite and >= 0, got {args.mono_strength}")
    if not (math.isfinite(args.rate) and args.rate > 0):
        raise SeuratError(f"--rate must be positive, got {args.rate}")
    if args.family is not None and args.family not in CAMERA_FAMILIES:
        raise SeuratError(f"unknown --family {args.family!r}; expected one of {', '.join(CAMERA_FAMILIES)}")
    if args.seed is None:
        _positive("index", args.index + 1)
        try:
            seed = scene_seeds(args.split, args.index + 1)[args.index]
        except ValueError as exc:
            raise SeuratError(str(exc)) from None
    else:
        if not 0 <= args.seed < 2**63:
            raise SeuratError(f"--seed must be in [0, 2^63), got {args.seed}")
        seed = args.seed
    cfg = SceneConfig(num_frames=args.frames, height=height, width=width, num_queries=args.queries,
                      family=args.family, render=not args.tracks_only, mono_depth_strength=args.mono_strength,
                      tracker_noise=TrackerNoise.oracle() if args.oracle_tracker else TrackerNoise())
    try:
        validate_config(cfg)
    except ValueError as exc:
        raise SeuratError(str(exc)) from None
    return seed, cfg


def run(args: argparse.Namespace) -> int:
    from seurat_ros.scene_bag import scene_summary, write_scene_bag

    seed, cfg = build_config(args)
    (make_scene,) = _synth("make_scene")
    t0 = time.perf_counter()
    if not args.quiet:
        print(f"seurat synth: scene seed {seed} ({cfg.num_frames} frames, {cfg.width}x{cfg.height}"
              f"{', rendering' if cfg.render else ''}) ...",
              flush=True)
    try:
        scene = make_scene(seed, cfg)
    except ValueError as exc:
        raise SeuratError(f"cannot make the scene: {exc}") from None
    except ImportError as exc:  # e.g. the renderer of a partial build
        raise SeuratError(f"cannot render the scene: {exc} (try --tracks-only)") from None
    scene.stamps_ns = scene.frame_stamps(rate_hz=args.rate)
    t1 = time.perf_counter()
    summary = write_scene_bag(scene, args.out, frame_id=args.frame_id, with_images=not args.no_images,
                              progress=not args.quiet, depth_kind=args.depth_kind,
                              depth_encoding=args.depth_encoding)
    t2 = time.perf_counter()
    print(f"wrote {args.out}: scene seed {seed} ({scene.family}, "
          f"{'oracle' if args.oracle_tracker else 'noisy'} tracker, "
          f"{'depth camera' if args.depth_kind == 'camera' else f'mono strength {cfg.mono_depth_strength:g}'}"
          f" {args.depth_encoding}), "
          f"{scene_summary(summary)}; {t1 - t0:.1f} s scene + {t2 - t1:.1f} s bag")
    return 0
