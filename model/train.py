"""Training loop of the Seurat window model (paper Sec. 3.4, Eq. 8; supplement).

* loss: window-wise L1 on log depth ratios of query and supporting points (masked), summed over
  refinement iterations with weight gamma^(iters-1-i) (CoTracker), plus the auxiliary L1 loss on
  the positions of truly occluded points (normalised image units);
* AdamW (lr 5e-4, wd 1e-5), linear warm-up then linear decay to 0 at the last step, grad clipping;
* DistributedDataParallel when launched by torchrun (gloo on CPU, nccl on CUDA);
* resumable checkpoints (only tensors and plain python types: `torch.load(weights_only=True)`),
  JSONL loss log, PNG training curve, validation on the VALIDATION split, best checkpoint kept.

Shapes: B batch, N queries, M supports, W window.
"""
from __future__ import annotations

import json
import math
import os
import random
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
import torch.distributed as dist
import torch.nn as nn

from seurat_ros.model.data import DataConfig, WindowStream, collate, fixed_windows
from seurat_ros.model.network import ModelConfig, SeuratNet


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

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# --------------------------------------------------------------------------------------------
# loss


def gather_ref(x: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """x (B, K, W), ref (B, K) long -> (B, K, 1) value of x at each track's reference frame."""
    return torch.gather(x, 2, ref.unsqueeze(-1))


def ratio_l1(pred: torch.Tensor, tgt: torch.Tensor, ref: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Masked L1 of log ratios relative to each track's reference frame.

    pred, tgt (B, K, W), ref (B, K), mask (B, K, W) -> (sum of |error|, number of entries)
    """
    e = (pred - gather_ref(pred, ref)) - (tgt - gather_ref(tgt, ref))
    m = mask.to(e.dtype)
    return (e.abs() * m).sum(), m.sum()


def position_l1(pred_p: torch.Tensor, gt_uv: torch.Tensor, occ: torch.Tensor, image_hw: torch.Tensor,
                scale: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Auxiliary loss on occluded positions. pred_p (B, K, W, 2) normalised, gt_uv (B, K, W, 2) px."""
    from seurat_ros.model.network import normalise_positions

    gt = normalise_positions(gt_uv, image_hw)
    e = (pred_p - gt).abs().sum(-1) * scale                         # (B, K, W)
    m = occ.to(e.dtype)
    return (e * m).sum(), m.sum()


def chain_log_ratios(lr: torch.Tensor, ref: torch.Tensor, stride: int) -> torch.Tensor:
    """Eq. 9 in torch: K per-window log ratios -> the chained log ratio over the span.

    lr (B, K, N, W) log ratio of each window's frames to its frame 0, windows S apart; ref (B, N)
    long the span frame each query's chain starts at. Returns (B, N, F), F = W + (K-1) S: the
    log ratio of span frame f to frame ref, frame f decided by window min(f // S, K-1), windows
    linked through their frame S (as `seurat_ros.model.lifting.chaining.chain_windows` does at inference).
    """
    b, k, n, w = lr.shape
    span = w + (k - 1) * stride
    link = lr[..., stride]                                            # (B, K, N)
    base = torch.cumsum(link, 1) - link                               # (B, K, N): sum of earlier links
    f = torch.arange(span, device=lr.device)
    kf = torch.clamp(f // stride, max=k - 1)                          # (F,) deciding window
    local = f - kf * stride
    absolute = base.transpose(1, 2)[:, :, kf] + lr.transpose(1, 2)[:, :, kf, local]   # (B, N, F)
    return absolute - torch.gather(absolute, 2, ref.unsqueeze(-1))


def window_loss(out: dict[str, Any], batch: dict[str, torch.Tensor], cfg: TrainConfig,
                chain: tuple[int, int] | None = None) -> tuple[torch.Tensor, dict[str, float]]:
    """Total loss of one batch and its parts (last iteration) for logging.

    chain (K, S): the batch holds B samples of K windows S apart, flattened to B*K windows, and
    `batch` has the chained targets c_lr / c_ref / c_mask (`seurat_ros.model.data.make_chain`)."""
    n_it = len(out["q_log_ratio_iters"])
    total = torch.zeros((), device=batch["s_uv"].device)
    parts: dict[str, float] = {}
    for i in range(n_it):
        wgt = cfg.gamma ** (n_it - 1 - i)
        sq, cq = ratio_l1(out["q_log_ratio_iters"][i], batch["q_lr"], batch["q_ref"], batch["q_mask"])
        ss, cs = ratio_l1(out["s_log_ratio_iters"][i], batch["s_lr"], batch["s_ref"], batch["s_mask"])
        pq, npq = position_l1(out["q_pos_iters"][i], batch["q_gt_uv"], batch["q_occ"], batch["image_hw"], cfg.pos_scale)
        ps, nps = position_l1(out["s_pos_iters"][i], batch["s_gt_uv"], batch["s_occ"], batch["image_hw"], cfg.pos_scale)
        lq = sq / cq.clamp(min=1)
        ls = ss / cs.clamp(min=1)
        lp = (pq + ps) / (npq + nps).clamp(min=1)
        lc = torch.zeros((), device=total.device)
        if chain is not None:
            k, stride = chain
            q = out["q_log_ratio_iters"][i]
            pred = chain_log_ratios(q.reshape(-1, k, *q.shape[1:]), batch["c_ref"], stride)
            m = batch["c_mask"].to(pred.dtype)
            lc = ((pred - batch["c_lr"]).abs() * m).sum() / m.sum().clamp(min=1)
        total = total + wgt * (lq + ls + cfg.aux_weight * lp + cfg.chain_weight * lc)
        if i == n_it - 1:
            parts = {"loss_q": float(lq.detach()), "loss_s": float(ls.detach()), "loss_pos": float(lp.detach())}
            if chain is not None:
                parts["loss_chain"] = float(lc.detach())
    parts["loss"] = float(total.detach())
    return total, parts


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
    """Window log-ratio L1 of the model vs. the constant-depth baseline (log ratio 0)."""
    model.eval()
    acc = {"q": [0.0, 0.0, 0.0], "s": [0.0, 0.0, 0.0]}     # model err, const err, count
    for w in windows:
        b = to_device(collate([w]), device)
        out = forward_batch(model, b, bf16)
        for k in ("q", "s"):
            e, c = ratio_l1(out[f"{k}_log_ratio"].float(), b[f"{k}_lr"], b[f"{k}_ref"], b[f"{k}_mask"])
            e0, _ = ratio_l1(torch.zeros_like(b[f"{k}_lr"]), b[f"{k}_lr"], b[f"{k}_ref"], b[f"{k}_mask"])
            acc[k][0] += float(e)
            acc[k][1] += float(e0)
            acc[k][2] += float(c)
    res = {}
    for k in ("q", "s"):
        c = max(acc[k][2], 1.0)
        res[f"val_{k}_l1"] = acc[k][0] / c
        res[f"const_{k}_l1"] = acc[k][1] / c
    res["val_gain"] = res["const_q_l1"] / max(res["val_q_l1"], 1e-12)
    return res


# --------------------------------------------------------------------------------------------
# checkpoints


def rng_state() -> dict[str, Any]:
    np_state = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "numpy": {"key": torch.from_numpy(np_state[1].astype(np.int64)), "pos": int(np_state[2]),
                  "has_gauss": int(np_state[3]), "cached": float(np_state[4])},
        "python": str(random.getstate()),
    }


def set_rng_state(st: dict[str, Any]) -> None:
    torch.set_rng_state(st["torch"])
    n = st["numpy"]
    np.random.set_state(("MT19937", n["key"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached"]))


def unwrap(model: nn.Module) -> SeuratNet:
    return model.module if hasattr(model, "module") else model


def save_checkpoint(path: Path, model: nn.Module, opt, sched, step: int, mcfg: ModelConfig,
                    dcfg: DataConfig, tcfg: TrainConfig, extra: dict[str, Any] | None = None,
                    weights_only: bool = False, ema: "Ema | None" = None) -> None:
    """Atomic write of a checkpoint of plain types + tensors (readable with weights_only=True).

    weights_only: a model file whose "model" is the EMA weights when `ema` is given (what is
    validated and shipped); otherwise a full resumable state with "model" the raw weights and
    "ema" the averaged ones.
    """
    shipped = ema.model if (weights_only and ema is not None) else unwrap(model)
    ck: dict[str, Any] = {
        "model": {k: v.detach().cpu() for k, v in shipped.state_dict().items()},
        "config": mcfg.to_dict(), "data": dcfg.to_dict(), "train": tcfg.to_dict(),
        "step": int(step), "extra": dict(extra or {}),
    }
    if not weights_only:
        ck.update(optim=opt.state_dict(), sched=sched.state_dict(), rng=rng_state())
        if ema is not None:
            ck["ema"] = ema.state_dict()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(ck, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: Path) -> dict[str, Any]:
    return torch.load(path, map_location="cpu", weights_only=True)


def init_weights(model: nn.Module, path: Path, mcfg: ModelConfig) -> None:
    """Load the weights of checkpoint `path` (a run's best/last/step file or exported weights)
    into `model`; ValueError when its architecture differs from `mcfg` (iterations aside)."""
    if not path.is_file():
        raise ValueError(f"--init: {path} does not exist")
    try:
        ck = load_checkpoint(path)
    except Exception as exc:  # noqa: BLE001 - corrupt or foreign file
        raise ValueError(f"--init: cannot read {path}: {exc}") from None
    if not isinstance(ck, dict) or "model" not in ck or "config" not in ck:
        raise ValueError(f"--init: {path} is not a seurat checkpoint")
    theirs = {k: v for k, v in dict(ck["config"]).items() if k != "iters"}
    ours = {k: v for k, v in mcfg.to_dict().items() if k != "iters"}
    if theirs != ours:
        diff = sorted(k for k in set(theirs) | set(ours) if theirs.get(k) != ours.get(k))
        raise ValueError(f"--init: {path} has another architecture ({', '.join(diff)} differ)")
    model.load_state_dict({k.removeprefix("module."): v for k, v in ck["model"].items()})


# --------------------------------------------------------------------------------------------
# logging / curve


def append_jsonl(path: Path, row: dict[str, Any]) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(row) + "\n")


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows


def plot_curve(log: Path, png: Path) -> None:
    """Training loss (smoothed) and validation L1 vs. the constant-depth baseline."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_jsonl(log)
    tr = [r for r in rows if r.get("kind") == "train"]
    va = [r for r in rows if r.get("kind") == "val"]
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    if tr:
        s = np.asarray([r["step"] for r in tr])
        k = max(1, len(tr) // 15)
        for key, label in (("loss", "total (all iterations, aux)"), ("loss_q", "queries |log ratio|"),
                           ("loss_s", "supports |log ratio|")):
            v = np.asarray([r[key] for r in tr])
            line, = ax[0].plot(s, v, alpha=0.15)
            if len(v) >= k:
                ax[0].plot(s[k - 1:], np.convolve(v, np.ones(k) / k, mode="valid"), color=line.get_color(),
                           label=f"{label} (mean of {k})")
        ax[0].set_yscale("log")
    ax[0].set_xlabel("step")
    ax[0].set_title("training loss")
    ax[0].legend()
    if va:
        s = [r["step"] for r in va]
        ax[1].plot(s, [r["val_q_l1"] for r in va], "o-", label="model (queries)")
        ax[1].plot(s, [r["val_s_l1"] for r in va], "s-", label="model (supports)")
        ax[1].plot(s, [r["const_q_l1"] for r in va], "--", label="constant depth (queries)")
        ax[1].legend()
    ax[1].set_xlabel("step")
    ax[1].set_title("validation window |log ratio| L1")
    fig.tight_layout()
    tmp = png.with_name(png.stem + ".tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    os.replace(tmp, png)


# --------------------------------------------------------------------------------------------
# the run


def dist_env() -> tuple[int, int, int]:
    """(rank, world size, local rank) from torchrun's environment (1 process otherwise)."""
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1)), int(os.environ.get("LOCAL_RANK", 0))


def train(out: Path, mcfg: ModelConfig, dcfg: DataConfig, tcfg: TrainConfig, resume: bool = False,
          device: str = "cpu", make_scene: Callable | None = None, train_seeds: np.ndarray | None = None,
          val_seeds: np.ndarray | None = None, progress: bool = True, init: Path | None = None) -> dict[str, Any]:
    """Train (or resume) into directory `out`. Returns a summary dict.

    init: a checkpoint whose weights start a fresh run (fine-tuning: new optimiser and schedule;
    its model config must match `mcfg` except for the refinement iterations, which own no weights).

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
        if ck["config"] != mcfg.to_dict():
            raise ValueError(f"--resume: model config in {last} differs from the requested one")
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optim"])
        sched.load_state_dict(ck["sched"])
        step = int(ck["step"])
        best = float(ck["extra"].get("best", math.inf))
        set_rng_state(ck["rng"])
    elif init is not None:
        init_weights(model, Path(init), mcfg)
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


def _world_line(d: dict[str, Any]) -> str:
    """What the training world varies, for the model card."""
    if d.get("world", "room") == "varied":
        return ("image sizes 1:1, 4:3, 16:9 and portrait, 10-60 Hz, 30-90 deg field of view, the tracker-noise "
                "family: `SceneConfig.varied`")
    return "256x256, 30 Hz, one tracker-noise setting"


def export_weights(run: Path, dest: Path, which: str = "best.pt", notes: str = "") -> dict[str, Any]:
    """Copy a run's checkpoint (weights only) to `dest`/seurat.pt with config.json and MODEL_CARD.md."""
    run, dest = Path(run), Path(dest)
    src = run / which
    if not src.is_file():
        raise ValueError(f"{src} does not exist")
    ck = load_checkpoint(src)
    slim = {k: ck[k] for k in ("model", "config", "data", "train", "step", "extra") if k in ck}
    dest.mkdir(parents=True, exist_ok=True)
    tmp = dest / "seurat.pt.tmp"
    torch.save(slim, tmp)
    os.replace(tmp, dest / "seurat.pt")
    rows = read_jsonl(run / "log.jsonl")
    vals = [r for r in rows if r.get("kind") == "val"]
    trains = [r for r in rows if r.get("kind") == "train"]
    elapsed = max([r.get("elapsed", 0.0) for r in rows] or [0.0])
    if (run / "last.pt").is_file():  # the schedule's clock spans resumed sessions
        elapsed = max(elapsed, float(load_checkpoint(run / "last.pt").get("sched", {}).get("elapsed_s", 0.0)))
    nparams = sum(v.numel() for v in ck["model"].values())
    cfg = {"model": ck["config"], "data": ck.get("data", {}), "train": ck.get("train", {}),
           "step": int(ck["step"]), "validation": ck.get("extra", {}), "params": int(nparams)}
    (dest / "config.json").write_text(json.dumps(cfg, indent=2) + "\n")
    m, d, t = ck["config"], ck.get("data", {}), ck.get("train", {})
    ex = ck.get("extra", {})
    val_table = "\n".join(
        f"| {r['step']} | {r['val_q_l1']:.4f} | {r['const_q_l1']:.4f} | {r['val_gain']:.2f} | {r['val_s_l1']:.4f} |"
        for r in vals)
    sps = np.median([r["sec_per_step"] for r in trains]) if trains else float("nan")
    card = f"""# Seurat window model — model card

Checkpoint `seurat.pt`: step {int(ck['step'])} of run `{run.name}` (best validation step), {nparams:,} parameters,
{(dest / 'seurat.pt').stat().st_size / 1e6:.1f} MB. Load with `seurat_ros.model.network.load_model()` (`torch.load(weights_only=True)`).

## Architecture (paper Sec. 3.2-3.4)
Two-branch trajectory transformer (`two_branch={m['two_branch']}`): hidden {m['hidden']}, L={m['layers']} layers,
{m['heads']} heads, MLP ratio {m['mlp_ratio']}, {m['iters']} refinement iterations, trained on windows of W={m['window']} frames.
Supporting branch: temporal attention over the window's frames then spatial attention across supporting points.
Query branch: temporal attention then cross-attention from each query token (frame t) to the supporting tokens of frame t
of the previous layer (Eq. 6); queries never attend to each other. Heads regress the log depth ratio of every frame to
frame 0 of the window (frame 0 is exactly 0) and the positions of occluded points (auxiliary). Each iteration embeds the
current log-ratio estimate and predicts a correction (detached between iterations, as in CoTracker).

## Embedding
Positions in pixel-edge coordinates normalised by the longer image side S: p = ((u,v)+0.5 - (w,h)/2)/S. Per frame:
Fourier features ({m['disp_freqs']} octaves) of the displacement to the window's first frame and of the frame-to-frame
displacement, the raw displacement, the absolute normalised position and {m['pos_freqs']} octaves of its Fourier
features (perspective depends on where a point is in the image; lets attention find neighbours), visibility, the current
log-ratio estimate, and a sinusoidal encoding of the frame index inside the window. Hence predictions are invariant to
the image scale (positions scaled with it) and to where the window lies in the video (no absolute time input).

## Training data
Synthetic world (`model/synth.py`, tracks-only path, world `{d.get('world', 'room')}`), TRAIN split seeds, scenes of
{d.get('num_frames')} frames; camera families {', '.join(d.get('families') or ['all'])} ({_world_line(d)}).
Samples of {d.get('chain', 1)} window(s) of W={m['window']} frames, S={d.get('stride', 4)} apart, at random starts, with the same
{d.get('num_queries')} query tracks; supporting tracks re-chosen at each window start from the dense tracks, nearest to
the centre of each cell of a G x G grid (G drawn per batch from [{d.get('grid')}, {max(d.get('grid', 0), d.get('grid_max', 0))}]).
Inputs: with p={d.get('p_tracker')} the scene's simulated tracker output (its noise strengths drawn per scene), else the
ground-truth tracks plus jitter/drift/visibility-flip augmentation; occluded positions replaced by the last visible
position (before the first visible frame: the first visible position), as at inference. Frames where the simulated
tracker has stuck a query to another surface are not scored. Time reversal: each scene is played backwards with
probability {d.get('p_reverse', 0.0)}. Targets: true log depth ratio to the window's first frame (supports), and for
queries to the query's first visible frame when it starts inside the window (what chaining does at inference).

## Optimisation
Window-wise L1 on log ratios of queries and supports (Eq. 8), plus {t.get('chain_weight', 0.0) if d.get('chain', 1) > 1 else 0}
x L1 on the queries' log ratio chained over the sample's windows (Eq. 9; drift control), summed over iterations with
weight {t.get('gamma')}^(iters-1-i), plus {t.get('aux_weight')} x L1 on occluded positions (units of S/{t.get('pos_scale')}).
AdamW lr {t.get('lr')}, weight decay {t.get('weight_decay')}, {t.get('warmup')} warm-up steps then linear decay to 0
(by steps or by the wall-time budget of {t.get('time_budget_s', 0) / 60:.0f} min, whichever ends first), grad clip
{t.get('clip')}, batch {t.get('batch')}, bf16={t.get('bf16')}, {t.get('threads')} CPU thread(s).
{len(trains) and trains[-1]['step']} steps in {elapsed / 60:.1f} min of training on a shared 2-core CPU (median {sps:.2f} s/step).

## Validation (VALIDATION split, {t.get('val_scenes')} scenes x {t.get('val_per_scene')} windows, simulated tracker, 24x24 grid)
Mean |log ratio error| per window frame of query tracks; "constant depth" predicts ratio 1.

| step | model (queries) | constant depth | gain | model (supports) |
|---|---|---|---|---|
{val_table}

Shipped checkpoint: queries {ex.get('val_q_l1', float('nan')):.4f} vs constant depth {ex.get('const_q_l1', float('nan')):.4f}
(x{ex.get('val_gain', float('nan')):.2f}).
{notes}
"""
    (dest / "MODEL_CARD.md").write_text(card)
    return cfg
