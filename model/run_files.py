"""The files of a training run: resumable checkpoints (only tensors and plain python types:
`torch.load(weights_only=True)`), the JSONL loss log and its PNG curve, and the export of a
checkpoint as shipped weights (seurat.pt, config.json, MODEL_CARD.md).
"""
from __future__ import annotations

import json
import os
import random
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
import torch.nn as nn

from seurat_ros.model.data import DataConfig
from seurat_ros.model.network import ModelConfig, SeuratNet

if TYPE_CHECKING:
    from seurat_ros.model.train import Ema, TrainConfig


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


def trained_families(path: Path) -> tuple[str, ...]:
    """The camera families a checkpoint was trained on (its data config; () = every family)."""
    return tuple(load_checkpoint(Path(path)).get("data", {}).get("families", ()) or ())


def init_weights(model: nn.Module, path: Path, mcfg: ModelConfig, grow: bool = False) -> list[str]:
    """Load the weights of checkpoint `path` (a run's best/last/step file or exported weights)
    into `model`; ValueError when its architecture differs from `mcfg` (iterations and
    `still_reference` aside). A checkpoint without `motion_bias` may start a model with it: its
    motion terms start at 0, so the model computes what the checkpoint did.

    grow: the checkpoint may have fewer `layers` than `mcfg`. Its layers fill the first ones of
    every branch and each added layer starts as the identity (`make_identity`), so the grown model
    computes exactly what the checkpoint did. Returns the names of the added blocks.
    """
    from seurat_ros.model.network_blocks import Block, make_identity

    if not path.is_file():
        raise ValueError(f"--init: {path} does not exist")
    try:
        ck = load_checkpoint(path)
    except Exception as exc:  # noqa: BLE001 - corrupt or foreign file
        raise ValueError(f"--init: cannot read {path}: {exc}") from None
    if not isinstance(ck, dict) or "model" not in ck or "config" not in ck:
        raise ValueError(f"--init: {path} is not a seurat checkpoint")
    free = ("iters", "still_reference")   # not the architecture: the same weights run either way
    if grow:
        free += ("layers",)
    if mcfg.motion_bias:
        free += ("motion_bias",)          # its terms start at 0: the checkpoint's function
    try:
        theirs_cfg = ModelConfig.from_dict(dict(ck["config"]))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"--init: {path} has a bad model config: {exc}") from None
    theirs = {k: v for k, v in theirs_cfg.to_dict().items() if k not in free}
    ours = {k: v for k, v in mcfg.to_dict().items() if k not in free}
    if theirs != ours:
        diff = sorted(k for k in set(theirs) | set(ours) if theirs.get(k) != ours.get(k))
        raise ValueError(f"--init: {path} has another architecture ({', '.join(diff)} differ)")
    if grow and theirs_cfg.layers > mcfg.layers:
        raise ValueError(f"--grow: {path} has {theirs_cfg.layers} layers, more than the {mcfg.layers} requested")
    state = {k.removeprefix("module."): v for k, v in ck["model"].items()}
    if mcfg.motion_bias and not theirs_cfg.motion_bias:
        state.update({k: v for k, v in model.state_dict().items() if k.endswith(".attn.motion")})   # zeros
    if not grow or theirs_cfg.layers == mcfg.layers:
        model.load_state_dict(state)
        return []
    missing, unexpected = model.load_state_dict(state, strict=False)
    params = {n: {f"{n}.{p}" for p, _ in m.named_parameters()} for n, m in model.named_modules() if isinstance(m, Block)}
    added = [n for n, keys in params.items() if keys <= set(missing)]
    left = set(missing).difference(*(params[n] for n in added))
    if unexpected or left:
        raise ValueError(f"--grow: {path} does not fit the grown model (missing {sorted(left)[:3]}, "
                         f"unexpected {sorted(unexpected)[:3]})")
    for n in added:
        make_identity(model.get_submodule(n))
    return added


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


def _world_line(d: dict[str, Any]) -> str:
    """What the training world varies, for the model card."""
    if d.get("world", "room") == "varied":
        return ("image sizes 1:1, 4:3, 16:9 and portrait, 10-60 Hz, 30-90 deg field of view, the tracker-noise "
                "family: `SceneConfig.varied`")
    return "256x256, 30 Hz, one tracker-noise setting"


def _lk_line(d: dict[str, Any]) -> str:
    """The share of scenes with Lucas-Kanade supports, for the model card ("" when none)."""
    if not d.get("p_lk"):
        return ""
    return (f"; for {100 * float(d['p_lk']):.0f} % of the scenes, instead, the lifter's own Lucas-Kanade grid tracked on "
            "the rendered images (`model/lk_data.py`)")


def _motion_text(m: dict[str, Any], t: dict[str, Any]) -> str:
    """The model card's sentence on the motion-similarity term (`ModelConfig.motion_bias`)."""
    if not m.get("motion_bias"):
        return ""
    return (" Spatial and cross attention subtract alpha ||u_q - u_k||^2 from their logits, u a track's displacements "
            "in the window from the camera's image motion (one robust affine map per frame fitted to the supporting "
            "tracks); " + (f"alpha is fixed at {t.get('motion_init', 0.0)} in every layer and head (the rest of the "
                           "network learned around it)." if t.get("motion_fixed") else
                           f"alpha is learned per layer and head, starting at {t.get('motion_init', 0.0)}."))


def _anchor_text(t: dict[str, Any]) -> str:
    """The chained loss's link frame, for the model card ("" for Eq. 9's frame S)."""
    a = int(t.get("chain_anchor", 0))
    return f", linked through window frame S + {a}" if a else ""


def export_weights(run: Path, dest: Path, which: str = "best.pt", notes: str = "") -> dict[str, Any]:
    """Copy a run's checkpoint (weights only) to `dest`/seurat.pt with config.json and MODEL_CARD.md."""
    run, dest = Path(run), Path(dest)
    src = run / which
    if not src.is_file():
        raise ValueError(f"{src} does not exist")
    ck = load_checkpoint(src)
    slim = {k: ck[k] for k in ("model", "config", "data", "train", "step", "extra") if k in ck}
    if "ema" in ck:        # a resumable checkpoint: ship its average, the weights that were validated
        slim["model"] = ck["ema"]["model"]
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
    median_col = bool(vals) and all("val_q_median" in r for r in vals)   # logged by runs since 2026-12-16
    median_head, median_rule = (" median window (queries) |", "---|") if median_col else ("", "")
    median_text = ("; the median window's is the median over windows of their queries' mean error (a few "
                   "windows of large depth change weigh on the mean)") if median_col else ""
    val_table = "\n".join(
        f"| {r['step']} | {r['val_q_l1']:.4f} | {r['const_q_l1']:.4f} | {r['val_gain']:.2f} | {r['val_s_l1']:.4f} |"
        + (f" {r['val_q_median']:.4f} |" if median_col else "") for r in vals)
    sps = np.median([r["sec_per_step"] for r in trains]) if trains else float("nan")
    still = (f", plus {t['still_weight']} x the held-still loss (one window per step with every track held at its "
             "first position: L1 of its log ratios, whose target is 0)" if t.get("still_weight", 0) > 0 else "")
    accel = (f", plus {t['accel_weight']} x the acceleration loss (L1 of the second difference in time of the "
             "queries' log-ratio error over the chained span, joins of windows included)" if t.get("accel_weight", 0) > 0 else "")
    which_text = ("best validation step" if which == "best.pt" else f"`{which}`") + (
        ", its weight average" if "ema" in ck else "")
    card = f"""# Seurat window model — model card

Checkpoint `seurat.pt`: step {int(ck['step'])} of run `{run.name}` ({which_text}), {nparams:,} parameters,
{(dest / 'seurat.pt').stat().st_size / 1e6:.1f} MB. Load with `seurat_ros.model.network.load_model()` (`torch.load(weights_only=True)`).

## Architecture (paper Sec. 3.2-3.4)
Two-branch trajectory transformer (`two_branch={m['two_branch']}`): hidden {m['hidden']}, L={m['layers']} layers,
{m['heads']} heads, MLP ratio {m['mlp_ratio']}, {m['iters']} refinement iterations, trained on windows of W={m['window']} frames.
Supporting branch: temporal attention over the window's frames then spatial attention across supporting points.
Query branch: temporal attention then cross-attention from each query token (frame t) to the supporting tokens of frame t
of the previous layer (Eq. 6); queries never attend to each other.{_motion_text(m, t)} Heads regress the log depth ratio of every frame to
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
the centre of each cell of a G x G grid (G drawn per batch from [{d.get('grid')}, {max(d.get('grid', 0), d.get('grid_max', 0))}]){_lk_line(d)}.
Inputs: with p={d.get('p_tracker')} the scene's simulated tracker output (its noise strengths drawn per scene), else the
ground-truth tracks plus jitter/drift/visibility-flip augmentation; occluded positions replaced by the last visible
position (before the first visible frame: the first visible position), as at inference. Frames where the simulated
tracker has stuck a query to another surface are not scored. Time reversal: each scene is played backwards with
probability {d.get('p_reverse', 0.0)}. Targets: true log depth ratio to the window's first frame (supports), and for
queries to the query's first visible frame when it starts inside the window (what chaining does at inference).

## Optimisation
Window-wise L1 on log ratios of queries and supports (Eq. 8), plus {t.get('chain_weight', 0.0) if d.get('chain', 1) > 1 else 0}
x L1 on the queries' log ratio chained over the sample's windows (Eq. 9{_anchor_text(t)}; drift control), summed over iterations with
weight {t.get('gamma')}^(iters-1-i), plus {t.get('aux_weight')} x L1 on occluded positions (units of S/{t.get('pos_scale')}){still}{accel}.
AdamW lr {t.get('lr')}, weight decay {t.get('weight_decay')}, {t.get('warmup')} warm-up steps then linear decay to 0
(by steps or by the wall-time budget of {t.get('time_budget_s', 0) / 60:.0f} min, whichever ends first), grad clip
{t.get('clip')}, batch {t.get('batch')}, bf16={t.get('bf16')}, {t.get('threads')} CPU thread(s).
{len(trains) and trains[-1]['step']} steps in {elapsed / 60:.1f} min of training on a shared 2-core CPU (median {sps:.2f} s/step).

## Validation (VALIDATION split, {t.get('val_scenes')} scenes x {t.get('val_per_scene')} windows, simulated tracker, 24x24 grid)
Mean |log ratio error| per window frame of query tracks; "constant depth" predicts ratio 1{median_text}.

| step | model (queries) | constant depth | gain | model (supports) |{median_head}
|---|---|---|---|---|{median_rule}
{val_table}

Shipped checkpoint: queries {ex.get('val_q_l1', float('nan')):.4f} vs constant depth {ex.get('const_q_l1', float('nan')):.4f}
(x{ex.get('val_gain', float('nan')):.2f}).
{notes}
"""
    (dest / "MODEL_CARD.md").write_text(card)
    return cfg
