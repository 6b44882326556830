"""Training loop of the Seurat window model (paper Sec. 3.4, Eq. 8; supplement).

* loss (`seurat_ros.model.losses`): window-wise L1 on log depth ratios of query and supporting
  points (masked), summed over refinement iterations with weight gamma^(iters-1-i) (CoTracker),
  the chained-ratio L1 of K windows, plus the auxiliary L1 loss on the positions of truly
  occluded points (normalised image units);
* AdamW (lr 5e-4, wd 1e-5), linear warm-up then linear decay to 0 at the last step, grad clipping;
* DistributedDataParallel when launched by torchrun (gloo on CPU, nccl on CUDA);
* resumable checkpoints, JSONL loss log, PNG training curve (`seurat_ros.model.run_files`),
  validation on the VALIDATION split, best checkpoint kept.

Shapes: B batch, N queries, M supports, W window.
"""
from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
import torch.distributed as dist
import torch.nn as nn

from seurat_ros.model.data import DataConfig, WindowStream, collate, fixed_windows
from seurat_ros.model.losses import ratio_l1, still_loss, window_loss
from seurat_ros.model.network import ModelConfig, SeuratNet, held_still
from seurat_ros.model.network_blocks import freeze_motion_strength, set_motion_strength
from seurat_ros.model.run_files import (append_jsonl, init_weights, load_checkpoint, plot_curve, save_checkpoint,
                                       set_rng_state, unwrap)


@dataclass
class TrainConfig:
    steps: int = 3000
    batch: int = 1                 # per process
    lr: float = 5e-4
    weight_decay: float = 1e-5
    warmup: int = 1000
    clip: float = 1.0
    gamma: float = 0.8             # iteration weight decay (CoTracker)
    aux_weight: float = 0.01       # weight of the occluded-position loss
    pos_scale: float = 10.0        # positions are compared in units of S/pos_scale (S longer side)
    bf16: bool = False
    seed: int = 0
    log_every: int = 10
    ckpt_every: int = 250
    val_every: int = 250
    val_scenes: int = 16
    val_per_scene: int = 2
    keep_steps: list[int] = field(default_factory=list)   # also save step_<k>.pt at these steps
    threads: int = 2
    workers: int = 0               # DataLoader worker processes per rank
    time_budget_s: float = 0.0     # > 0: the lr decays to 0 and the run ends within this training time
    ema: float = 0.999             # exponential moving average of the weights (0: off); validated and exported
    chain_weight: float = 1.0      # weight of the chained-ratio loss (DataConfig.chain > 1)
    chain_anchor: int = 0          # the chained-ratio loss links windows through their frame S + a (0: Eq. 9)
    still_weight: float = 0.0      # weight of the held-still loss: one window per step held still, target 0
    accel_weight: float = 0.0      # weight of the acceleration loss (second difference of the chained ratio's error)
    motion_init: float = 0.0       # alpha of the motion-similarity terms at the start of a fresh run (motion_bias)
    motion_fixed: bool = False     # keep alpha at its value (the rest of the network learns around it)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# --------------------------------------------------------------------------------------------
# schedule / optimiser


def lr_lambda(warmup: int, steps: int) -> Callable[[int], float]:
    """Linear warm-up over `warmup` steps, then linear decay to 0 at step `steps`."""
    warmup = max(0, min(int(warmup), int(steps) - 1))

    def f(step: int) -> float:
        if warmup > 0 and step < warmup:
            return (step + 1) / warmup
        rest = max(1, steps - warmup)
        return max(0.0, 1.0 - (step - warmup) / rest)

    return f


class Schedule:
    """Warm-up + linear decay to 0, by steps or by a wall-time budget, whichever ends first.

    With `budget_s` > 0 the decay progress is max(step progress, time progress) where time
    progress counts training seconds after the warm-up; the run ends when the progress reaches 1,
    so a slowed-down machine still ends with lr 0 on time. State is plain numbers (resumable).
    """

    def __init__(self, opt, warmup: int, steps: int, budget_s: float = 0.0):
        self.opt = opt
        self.base = [g["lr"] for g in opt.param_groups]
        self.warmup = max(0, min(int(warmup), int(steps) - 1))
        self.steps = int(steps)
        self.budget_s = float(budget_s)
        self.step_count = 0
        self.elapsed_s = 0.0
        self.warm_end_s = 0.0
        self._apply()

    def progress(self) -> float:
        p = (self.step_count - self.warmup) / max(1, self.steps - self.warmup)
        if self.budget_s > 0:
            p = max(p, (self.elapsed_s - self.warm_end_s) / max(1e-9, self.budget_s - self.warm_end_s))
        return max(0.0, min(1.0, p)) if self.step_count >= self.warmup else 0.0

    def factor(self) -> float:
        if self.warmup > 0 and self.step_count < self.warmup:
            return (self.step_count + 1) / self.warmup
        return max(0.0, 1.0 - self.progress())

    def done(self) -> bool:
        if self.budget_s > 0 and self.elapsed_s >= self.budget_s:
            return True                       # the budget also ends a run still in its warm-up
        return self.step_count >= self.steps or (self.step_count > self.warmup and self.progress() >= 1.0)

    def _apply(self) -> None:
        f = self.factor()
        for g, b in zip(self.opt.param_groups, self.base):
            g["lr"] = b * f

    def step(self, seconds: float = 0.0) -> None:
        self.step_count += 1
        self.elapsed_s += float(seconds)
        if self.step_count == self.warmup:
            self.warm_end_s = self.elapsed_s
        self._apply()

    def state_dict(self) -> dict[str, Any]:
        return {"base": list(self.base), "warmup": self.warmup, "steps": self.steps, "budget_s": self.budget_s,
                "step_count": self.step_count, "elapsed_s": self.elapsed_s, "warm_end_s": self.warm_end_s}

    def load_state_dict(self, d: dict[str, Any]) -> None:
        self.step_count = int(d["step_count"])
        self.elapsed_s = float(d["elapsed_s"])
        self.warm_end_s = float(d["warm_end_s"])
        self._apply()


def make_optim(model: nn.Module, cfg: TrainConfig):
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        (no_decay if p.ndim < 2 or "norm" in name else decay).append(p)
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay},
                             {"params": no_decay, "weight_decay": 0.0}], lr=cfg.lr)
    sched = Schedule(opt, cfg.warmup, cfg.steps, cfg.time_budget_s)
    return opt, sched


class Ema:
    """Exponential moving average of a model's floating-point state (weights and buffers).

    With batch 1 the raw weights carry a large step-to-step noise (e.g. a global offset of all
    log ratios after a few extreme windows); the average is what gets validated and shipped.
    The decay ramps up as min(decay, (1 + n) / (10 + n)) over the first updates.
    """

    def __init__(self, model: nn.Module, decay: float):
        self.decay = float(decay)
        self.model = SeuratNet(unwrap(model).cfg)
        self.model.load_state_dict(unwrap(model).state_dict())
        self.model.eval().requires_grad_(False)
        self.updates = 0

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        d = min(self.decay, (1 + self.updates) / (10 + self.updates))
        src = unwrap(model).state_dict()
        for k, v in self.model.state_dict().items():
            if v.dtype.is_floating_point:
                v.lerp_(src[k].to(v.device), 1.0 - d)
        self.updates += 1

    def state_dict(self) -> dict[str, Any]:
        return {"model": {k: v.detach().cpu() for k, v in self.model.state_dict().items()},
                "updates": self.updates, "decay": self.decay}

    def load_state_dict(self, d: dict[str, Any]) -> None:
        self.model.load_state_dict(d["model"])
        self.updates = int(d["updates"])


# --------------------------------------------------------------------------------------------
# one step / validation


def to_device(batch: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


def forward_batch(model: nn.Module, batch: dict[str, torch.Tensor], bf16: bool, iters: int | None = None):
    dev = batch["s_uv"].device.type
    with torch.autocast(dev, dtype=torch.bfloat16, enabled=bf16):
        return model(batch["q_uv"], batch["q_vis"], batch["s_uv"], batch["s_vis"], batch["image_hw"], iters=iters)


def train_step(model: nn.Module, opt, sched, batch: dict[str, torch.Tensor], cfg: TrainConfig,
               seconds: float | None = None) -> dict[str, float]:
    """One optimiser step; `seconds` (default: this step's wall time) advances a time budget."""
    t0 = time.perf_counter()
    model.train()
    chain = None
    if "c_lr" in batch:                      # B samples of K chained windows -> B*K windows
        k = batch["q_uv"].shape[1]
        span = batch["c_lr"].shape[-1]
        chain = (k, (span - batch["q_uv"].shape[3]) // max(k - 1, 1))
        batch = {**{n: v.flatten(0, 1) for n, v in batch.items() if not n.startswith("c_")},
                 **{n: v for n, v in batch.items() if n.startswith("c_")}}
    out = forward_batch(model, batch, cfg.bf16)
    loss, parts = window_loss(out, batch, cfg, chain=chain)
    if cfg.still_weight > 0:
        # one window of the batch with every track held at its frame-0 position: a scene where
        # nothing moves and the tracker is perfect, whose depth does not change (target 0)
        j = int(torch.randint(batch["q_uv"].shape[0], (1,)))
        held = {k: batch[k][j:j + 1] for k in ("q_uv", "q_vis", "s_uv", "s_vis", "image_hw", "q_ref", "s_ref",
                                               "q_mask", "s_mask")}
        held["q_uv"], held["s_uv"] = held_still(held["q_uv"]), held_still(held["s_uv"])
        ls = still_loss(forward_batch(model, held, cfg.bf16), held, cfg.gamma)
        loss = loss + cfg.still_weight * ls
        parts["loss_still"] = float(ls.detach())
        parts["loss"] = float(loss.detach())
    opt.zero_grad(set_to_none=True)
    loss.backward()
    gn = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.clip)
    if torch.isfinite(gn):
        opt.step()
    else:
        parts["skipped"] = 1.0
    sched.step(time.perf_counter() - t0 if seconds is None else seconds)
    parts["grad_norm"] = float(gn)
    parts["lr"] = float(opt.param_groups[0]["lr"])
    return parts


@torch.no_grad()
def validate(model: nn.Module, windows: list[dict[str, torch.Tensor]], device: torch.device, bf16: bool) -> dict[str, float]:
    """Window log-ratio L1 of the model vs. the constant-depth baseline (log ratio 0), over every
    scored frame; also the median over windows of the queries' per-window L1 (`val_q_median`: a few
    windows of large depth change dominate the mean)."""
    model.eval()
    acc = {"q": [0.0, 0.0, 0.0], "s": [0.0, 0.0, 0.0]}     # model err, const err, count
    per_window: list[float] = []                          # queries' mean error of each window
    for w in windows:
        b = to_device(collate([w]), device)
        out = forward_batch(model, b, bf16)
        for k in ("q", "s"):
            e, c = ratio_l1(out[f"{k}_log_ratio"].float(), b[f"{k}_lr"], b[f"{k}_ref"], b[f"{k}_mask"])
            e0, _ = ratio_l1(torch.zeros_like(b[f"{k}_lr"]), b[f"{k}_lr"], b[f"{k}_ref"], b[f"{k}_mask"])
            acc[k][0] += float(e)
            acc[k][1] += float(e0)
            acc[k][2] += float(c)
            if k == "q" and float(c) > 0:
                per_window.append(float(e) / float(c))
    res = {"val_q_median": float(np.median(per_window)) if per_window else float("nan")}
    for k in ("q", "s"):
        c = max(acc[k][2], 1.0)
        res[f"val_{k}_l1"] = acc[k][0] / c
        res[f"const_{k}_l1"] = acc[k][1] / c
    res["val_gain"] = res["const_q_l1"] / max(res["val_q_l1"], 1e-12)
    return res


# --------------------------------------------------------------------------------------------
# checkpoints




# --------------------------------------------------------------------------------------------
# the run


def dist_env() -> tuple[int, int, int]:
    """(rank, world size, local rank) from torchrun's environment (1 process otherwise)."""
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1)), int(os.environ.get("LOCAL_RANK", 0))


def train(out: Path, mcfg: ModelConfig, dcfg: DataConfig, tcfg: TrainConfig, resume: bool = False,
          device: str = "cpu", make_scene: Callable | None = None, train_seeds: np.ndarray | None = None,
          val_seeds: np.ndarray | None = None, progress: bool = True, init: Path | None = None,
          grow: bool = False) -> dict[str, Any]:
    """Train (or resume) into directory `out`. Returns a summary dict.

    init: a checkpoint whose weights start a fresh run (fine-tuning: new optimiser and schedule;
    its model config must match `mcfg` except for the refinement iterations, which own no weights;
    with `grow` it may have fewer layers, the added ones starting as the identity).

    make_scene / train_seeds / val_seeds default to the synthetic world's fast path and its
    TRAIN / VALIDATION splits.
    """
    from seurat_ros.model.data import scene_factory, split_seeds

    rank, world, local = dist_env()
    ddp = world > 1
    dev = torch.device(device if device != "cuda" else f"cuda:{local}")
    if ddp and not dist.is_initialized():
        dist.init_process_group("nccl" if dev.type == "cuda" else "gloo")
    torch.set_num_threads(max(1, tcfg.threads))
    torch.manual_seed(tcfg.seed + rank)
    np.random.seed((tcfg.seed + rank) % 2**32)
    out = Path(out)
    main_proc = rank == 0
    if main_proc:
        out.mkdir(parents=True, exist_ok=True)
    make = make_scene or scene_factory(dcfg)
    if train_seeds is None:
        train_seeds = split_seeds("train", 100_000)
    if val_seeds is None:
        val_seeds = split_seeds("val", tcfg.val_scenes)

    model: nn.Module = SeuratNet(mcfg).to(dev)
    opt, sched = make_optim(model, tcfg)
    step, best = 0, math.inf
    last = out / "last.pt"
    if resume and last.exists():
        ck = load_checkpoint(last)
        if ModelConfig.from_dict(dict(ck["config"])).to_dict() != mcfg.to_dict():   # older files lack new keys
            raise ValueError(f"--resume: model config in {last} differs from the requested one")
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optim"])
        sched.load_state_dict(ck["sched"])
        step = int(ck["step"])
        best = float(ck["extra"].get("best", math.inf))
        set_rng_state(ck["rng"])
    else:
        if init is not None:
            added = init_weights(model, Path(init), mcfg, grow=grow)
            if added and main_proc:
                print(f"--grow: {len(added)} blocks added to {init} as the identity ({', '.join(added)})")
        if tcfg.motion_init:
            set_motion_strength(model, tcfg.motion_init)
    if tcfg.motion_fixed:
        freeze_motion_strength(model)
    ema = Ema(model, tcfg.ema) if tcfg.ema > 0 else None
    if resume and last.exists() and ema is not None and "ema" in ck:
        ema.load_state_dict(ck["ema"])
    if ddp:
        model = nn.parallel.DistributedDataParallel(model, device_ids=[local] if dev.type == "cuda" else None)

    # the stream is seeded by the step we start from, so a resumed run sees fresh windows
    ds = WindowStream(dcfg, train_seeds, make, rng_seed=tcfg.seed * 1_000_003 + step, rank=rank, world=world,
                      batch=tcfg.batch)
    loader = torch.utils.data.DataLoader(ds, batch_size=tcfg.batch, collate_fn=collate,
                                         num_workers=tcfg.workers, persistent_workers=tcfg.workers > 0)
    val_windows = fixed_windows(dcfg, val_seeds, make, per_scene=tcfg.val_per_scene) if main_proc and tcfg.val_every > 0 else []
    log = out / "log.jsonl"
    if main_proc and not resume and log.exists():
        log.unlink()
    if main_proc:
        (out / "config.json").write_text(json.dumps({"model": mcfg.to_dict(), "data": dcfg.to_dict(),
                                                     "train": tcfg.to_dict(), "world": world}, indent=2))

    from tqdm import tqdm

    bar = tqdm(total=tcfg.steps, initial=step, disable=not (progress and main_proc), desc="train", dynamic_ncols=True)
    t0 = time.time()
    t_last = time.time()
    last_logged = step
    it = iter(loader)
    last_val: dict[str, float] = {}
    dt_prev, t_iter = 0.0, time.time()
    while step < tcfg.steps and not sched.done():
        batch = to_device(next(it), dev)
        if ddp:  # every rank advances the time budget by the same (slowest) amount
            t = torch.tensor([dt_prev], dtype=torch.float64)
            dist.all_reduce(t, op=dist.ReduceOp.MAX)
            dt_prev = float(t)
        parts = train_step(model, opt, sched, batch, tcfg, seconds=dt_prev)
        if ema is not None:
            ema.update(model)
        step += 1
        bar.update(1)
        if main_proc and (step % tcfg.log_every == 0 or step == tcfg.steps or sched.done()):
            now = time.time()
            row = {"kind": "train", "step": step, **parts, "progress": sched.progress(),
                   "sec_per_step": (now - t_last) / max(1, step - last_logged), "elapsed": now - t0}
            t_last, last_logged = now, step
            append_jsonl(log, row)
            bar.set_postfix(loss=f"{parts['loss']:.4f}", lq=f"{parts['loss_q']:.4f}")
        end = step == tcfg.steps or sched.done()
        do_val = tcfg.val_every > 0 and (step % tcfg.val_every == 0 or end)
        do_ck = step % tcfg.ckpt_every == 0 or end or step in tcfg.keep_steps
        if main_proc and do_val:
            last_val = validate(ema.model if ema is not None else unwrap(model), val_windows, dev, tcfg.bf16)
            append_jsonl(log, {"kind": "val", "step": step, **last_val, "elapsed": time.time() - t0})
            bar.write(f"step {step}: val |log ratio| L1 queries {last_val['val_q_l1']:.4f} "
                      f"(constant depth {last_val['const_q_l1']:.4f}, x{last_val['val_gain']:.2f}), "
                      f"supports {last_val['val_s_l1']:.4f}")
            if last_val["val_q_l1"] < best:
                best = last_val["val_q_l1"]
                save_checkpoint(out / "best.pt", model, opt, sched, step, mcfg, dcfg, tcfg,
                                extra={"best": best, **last_val}, weights_only=True, ema=ema)
        if main_proc and do_ck:
            extra = {"best": best, **last_val}
            save_checkpoint(last, model, opt, sched, step, mcfg, dcfg, tcfg, extra=extra, ema=ema)
            if step in tcfg.keep_steps:
                save_checkpoint(out / f"step_{step}.pt", model, opt, sched, step, mcfg, dcfg, tcfg,
                                extra=extra, weights_only=True, ema=ema)
            try:
                plot_curve(log, out / "curve.png")
            except Exception as exc:  # noqa: BLE001 - a plotting failure must not stop training
                bar.write(f"curve not written: {exc}")
        now = time.time()
        dt_prev, t_iter = now - t_iter, now
    bar.close()
    if ddp:
        dist.barrier()
    with torch.no_grad():
        checksum = float(sum(p.double().abs().sum() for p in unwrap(model).parameters()))
    summary = {"step": step, "best": best, "elapsed": time.time() - t0, "param_checksum": checksum, **last_val}
    if main_proc:
        (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


# --------------------------------------------------------------------------------------------
# export of the shipped weights


