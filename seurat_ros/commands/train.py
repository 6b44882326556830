"""`seurat train` — train the Seurat window model on synthetic scenes.

Single process:  seurat train --out runs/NAME --steps N --batch B --config cpu --bf16
Several:         torchrun --nproc_per_node K -m seurat_ros.cli train --out runs/NAME ...
"""
from __future__ import annotations

import argparse
from pathlib import Path

from seurat_ros.errors import SeuratError

MAX_TOKENS = 4_000_000   # batch * (queries + supports) * window: beyond this a step cannot fit


def _positive(name: str):
    def conv(s: str) -> int:
        try:
            v = int(s)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(f"{name} must be an integer, got {s!r}") from exc
        if v <= 0:
            raise argparse.ArgumentTypeError(f"{name} must be positive, got {v}")
        return v
    return conv


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="run directory (checkpoints, log.jsonl, curve.png)")
    p.add_argument("--steps", type=_positive("--steps"), default=3000)
    p.add_argument("--batch", type=_positive("--batch"), default=1, help="windows per step per process")
    p.add_argument("--config", default="cpu", help="model preset: cpu | tiny | full, or a JSON file of ModelConfig")
    br = p.add_mutually_exclusive_group()
    br.add_argument("--two-branch", dest="two_branch", action="store_true", default=None)
    br.add_argument("--one-branch", dest="two_branch", action="store_false",
                    help="ablation: one encoder over query and supporting tracks together")
    p.add_argument("--still-reference", action="store_true",
                   help="the model's output is its answer for the window minus its answer for the window held still "
                        "(no motion, no depth change, whatever the weights; twice the cost per window)")
    p.add_argument("--motion-bias", action="store_true",
                   help="spatial and cross attention favour tracks whose motion in the window resembles their own "
                        "(a learned term per layer that starts at 0; with --init from a model without it, the "
                        "fine-tune starts from that model's function)")
    p.add_argument("--motion-init", type=float, default=0.0, metavar="ALPHA",
                   help="with --motion-bias: the terms' strength at the start of a fresh run (default 0)")
    p.add_argument("--motion-fixed", action="store_true",
                   help="with --motion-bias: alpha stays at --motion-init, the rest of the network learns around it")
    wg = p.add_mutually_exclusive_group()
    wg.add_argument("--window", type=_positive("--window"), default=8)
    wg.add_argument("--whole-sequence", action="store_true",
                    help="ablation: no sliding windows, the window is the whole sequence")
    p.add_argument("--iters", type=_positive("--iters"), default=None, help="refinement iterations (default: preset)")
    p.add_argument("--layers", type=_positive("--layers"), default=None,
                   help="transformer layers per branch (default: preset or --config)")
    p.add_argument("--reverse-prob", type=float, default=0.0,
                   help="probability of playing a training scene backwards (time-reversal augmentation)")
    p.add_argument("--frames", type=_positive("--frames"), default=32, help="frames per synthetic scene")
    p.add_argument("--queries", type=_positive("--queries"), default=128, help="query tracks per window")
    p.add_argument("--grid", type=_positive("--grid"), default=16, help="supporting grid side per window")
    p.add_argument("--grid-max", type=int, default=0,
                   help="> --grid: each batch draws its grid side from [grid, grid-max]")
    p.add_argument("--world", default="varied", choices=("varied", "room"),
                   help="training world: varied (every image shape, frame rate, tracker-noise strength; default) "
                        "or room (256x256, 30 Hz, one tracker-noise setting)")
    p.add_argument("--exclude-family", action="append", default=[], metavar="NAME",
                   help="train without this camera family (leave-one-family-out; repeatable)")
    p.add_argument("--chain", type=_positive("--chain"), default=1,
                   help="windows per sample; > 1 adds the loss on their chained ratio (drift control)")
    p.add_argument("--stride", type=_positive("--stride"), default=4, help="S between chained windows")
    p.add_argument("--chain-weight", type=float, default=1.0, help="weight of the chained-ratio loss")
    p.add_argument("--chain-anchor", type=int, default=0, metavar="A",
                   help="the chained-ratio loss links the windows through their frame stride + A, as the node's "
                        "chain_anchor does (default 0: Eq. 9, through frame 0 of each window)")
    p.add_argument("--still-weight", type=float, default=0.0,
                   help="weight of the held-still loss: each step also runs one of its windows with every track held "
                        "at its first position (nothing moves, the target is no depth change; +1/chain of the cost)")
    p.add_argument("--accel-weight", type=float, default=0.0,
                   help="weight of the acceleration loss: L1 of the second difference in time of the log-ratio "
                        "error, over the chained span with --chain > 1 (the bench's temporal coherence; default 0)")
    p.add_argument("--lk-cache", metavar="DIR", default="",
                   help="rendered training scenes (python -m seurat_ros.model.lk_data --out DIR): with --lk-fraction, "
                        "their windows take the lifter's own Lucas-Kanade supporting grid on the images")
    p.add_argument("--lk-fraction", type=float, default=0.0,
                   help="share of training scenes drawn from --lk-cache with LK supports (default 0)")
    p.add_argument("--lr", type=float, default=5e-4)
    p.add_argument("--weight-decay", type=float, default=1e-5)
    p.add_argument("--warmup", type=int, default=1000)
    p.add_argument("--clip", type=float, default=1.0)
    p.add_argument("--ema", type=float, default=0.999, help="EMA decay of the validated/shipped weights (0: off)")
    p.add_argument("--bf16", action="store_true", help="bfloat16 autocast (AMX on CPU)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    p.add_argument("--init", metavar="CKPT", default=None,
                   help="start from these weights (fine-tuning: fresh optimiser and schedule; same architecture, "
                        "the refinement iterations may differ), e.g. model/weights/seurat.pt")
    p.add_argument("--grow", action="store_true",
                   help="with --init: the checkpoint may have fewer --layers; each added layer starts as the identity, "
                        "so the run starts from exactly what the checkpoint computes")
    p.add_argument("--ckpt-every", type=_positive("--ckpt-every"), default=250)
    p.add_argument("--val-every", type=int, default=250, help="0 disables validation")
    p.add_argument("--val-scenes", type=_positive("--val-scenes"), default=16)
    p.add_argument("--keep-steps", default="", help="comma list of steps saved as step_<k>.pt (ablations)")
    p.add_argument("--threads", type=_positive("--threads"), default=2)
    p.add_argument("--workers", type=int, default=0, help="data worker processes per rank")
    p.add_argument("--time-budget", type=float, default=0.0, help="minutes: lr decays to 0 and the run ends within this wall time (0: by --steps)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--export", metavar="DIR", default=None,
                   help="do not train: copy OUT/best.pt (weights only) to DIR/seurat.pt with config.json and MODEL_CARD.md")
    p.add_argument("--export-which", default="best.pt", help="checkpoint of OUT to export (default best.pt)")


def _model_config(args):
    import json

    from seurat_ros.model.network import PRESETS, ModelConfig

    if args.config in PRESETS:
        d = PRESETS[args.config].to_dict()
    else:
        path = Path(args.config)
        if not path.is_file():
            raise SeuratError(f"--config {args.config!r} is neither a preset ({', '.join(PRESETS)}) nor a file")
        try:
            d = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise SeuratError(f"cannot read --config {path}: {exc}") from exc
        d = d.get("model", d)
    if args.two_branch is not None:
        d["two_branch"] = bool(args.two_branch)
    if args.iters is not None:
        d["iters"] = int(args.iters)
    if args.layers is not None:
        d["layers"] = int(args.layers)
    if args.still_reference:
        d["still_reference"] = True
    if args.motion_bias:
        d["motion_bias"] = True
    d["window"] = args.frames if args.whole_sequence else args.window
    try:
        return ModelConfig.from_dict(d)
    except (TypeError, ValueError) as exc:
        raise SeuratError(f"bad model config: {exc}") from exc


def run(args) -> int:
    import torch

    if args.export:
        from seurat_ros.model.run_files import export_weights

        try:
            cfg = export_weights(Path(args.out), Path(args.export), which=args.export_which)
        except (ValueError, OSError, KeyError, RuntimeError) as exc:
            raise SeuratError(f"export failed: {exc}") from exc
        print(f"exported step {cfg['step']} of {args.out} to {args.export}/seurat.pt")
        return 0

    from seurat_ros.model.data import DataConfig
    from seurat_ros.model.train import TrainConfig, train

    mcfg = _model_config(args)
    window = 0 if args.whole_sequence else args.window
    if window > args.frames:
        raise SeuratError(f"--window {window} is longer than --frames {args.frames}")
    w = args.frames if window == 0 else window
    tokens = args.batch * args.chain * (args.queries + max(args.grid, args.grid_max) ** 2) * w
    if tokens > MAX_TOKENS:
        raise SeuratError(f"a step of {tokens} tokens (batch x tracks x frames) is over the limit {MAX_TOKENS}")
    if args.device == "cuda" and not torch.cuda.is_available():
        raise SeuratError("--device cuda: no CUDA device available")
    if not 0.0 <= args.ema < 1.0:
        raise SeuratError(f"--ema must be in [0, 1), got {args.ema}")
    if args.still_weight < 0 or args.chain_weight < 0 or args.accel_weight < 0:
        raise SeuratError("--still-weight, --chain-weight and --accel-weight must be non-negative")
    if not 0.0 <= args.lk_fraction <= 1.0 or (args.lk_fraction > 0) != bool(args.lk_cache):
        raise SeuratError("--lk-fraction (in [0, 1]) and --lk-cache go together")
    if not 0.0 <= args.reverse_prob <= 1.0:
        raise SeuratError(f"--reverse-prob must be in [0, 1], got {args.reverse_prob}")
    if not (args.lr > 0 and args.clip > 0 and args.weight_decay >= 0 and args.warmup >= 0):
        raise SeuratError("--lr and --clip must be positive, --weight-decay and --warmup non-negative")
    try:
        keep = [int(x) for x in args.keep_steps.split(",") if x.strip()]
    except ValueError as exc:
        raise SeuratError(f"--keep-steps must be a comma list of integers: {args.keep_steps!r}") from exc
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise SeuratError(f"--out {out} exists and is not a directory")
    if args.resume and not (out / "last.pt").is_file():
        raise SeuratError(f"--resume: {out / 'last.pt'} does not exist")
    if (args.motion_init or args.motion_fixed) and not args.motion_bias:
        raise SeuratError("--motion-init and --motion-fixed need --motion-bias")
    if args.grow and not args.init:
        raise SeuratError("--grow needs --init")
    if not args.resume and (out / "last.pt").exists():
        raise SeuratError(f"{out} already holds a run; use --resume or another --out")
    from seurat_ros.model.synth import CAMERA_FAMILIES

    bad = [f for f in args.exclude_family if f not in CAMERA_FAMILIES]
    if bad:
        raise SeuratError(f"--exclude-family {bad[0]!r}: unknown (families: {', '.join(CAMERA_FAMILIES)})")
    families = tuple(f for f in CAMERA_FAMILIES if f not in args.exclude_family) if args.exclude_family else ()
    if args.exclude_family and not families:
        raise SeuratError("--exclude-family leaves no family to train on")
    if args.chain > 1 and (window == 0 or not 1 <= args.stride < w or w + (args.chain - 1) * args.stride > args.frames):
        raise SeuratError(f"--chain {args.chain} needs --stride in 1..W-1 and W + (chain-1) x stride <= --frames")
    if args.chain > 1 and not 0 <= args.chain_anchor <= w - 1 - args.stride:
        raise SeuratError(f"--chain-anchor {args.chain_anchor} must be in 0..W-1-stride ({w - 1 - args.stride})")
    dcfg = DataConfig(window=window, num_frames=args.frames, num_queries=args.queries, grid=args.grid,
                      grid_max=max(0, args.grid_max), p_reverse=args.reverse_prob, world=args.world,
                      families=families, chain=args.chain, stride=args.stride, lk_cache=args.lk_cache,
                      p_lk=args.lk_fraction)
    tcfg = TrainConfig(steps=args.steps, batch=args.batch, lr=args.lr, weight_decay=args.weight_decay,
                       warmup=args.warmup, clip=args.clip, bf16=args.bf16, seed=args.seed,
                       ckpt_every=args.ckpt_every, val_every=args.val_every, val_scenes=args.val_scenes,
                       keep_steps=keep, threads=args.threads, workers=max(0, args.workers),
                       time_budget_s=max(0.0, args.time_budget) * 60.0, ema=args.ema,
                       chain_weight=args.chain_weight, chain_anchor=args.chain_anchor, still_weight=args.still_weight,
                       accel_weight=args.accel_weight, motion_init=args.motion_init,
                       motion_fixed=args.motion_fixed)
    try:
        summary = train(out, mcfg, dcfg, tcfg, resume=args.resume, device=args.device,
                        progress=not args.no_progress, init=Path(args.init) if args.init else None,
                        grow=args.grow)
    except ValueError as exc:
        raise SeuratError(str(exc)) from exc
    if summary.get("val_q_l1") is not None and "const_q_l1" in summary:
        print(f"done: {summary['step']} steps in {summary['elapsed']:.0f} s; validation |log ratio| L1 "
              f"{summary['val_q_l1']:.4f} vs constant depth {summary['const_q_l1']:.4f}")
    else:
        print(f"done: {summary['step']} steps in {summary['elapsed']:.0f} s")
    return 0
