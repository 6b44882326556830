"""Training losses of the Seurat window model (paper Eq. 8; supplement): window-wise L1 on log depth
ratios of query and supporting points (masked), summed over refinement iterations with weight
gamma^(iters-1-i) (CoTracker), the L1 loss of the chained ratio of K windows (Eq. 9), and the
auxiliary L1 loss on the positions of truly occluded points (normalised image units), the
held-still loss (`still_loss`: a window in which nothing moves has no depth change), and the
acceleration loss (`accel_l1`: L1 of the second difference in time of the log-ratio error, over
the chained span where windows are chained - the quantity the bench's temporal coherence TC
measures in 3D, joins of windows included).

Shapes: B batch, N queries, M supports, W window, K chained windows.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Any

import torch

if TYPE_CHECKING:
    from seurat_ros.model.train import TrainConfig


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


def accel_l1(pred: torch.Tensor, tgt: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """L1 of the second difference along the last axis of the log-ratio error.

    pred, tgt (..., F), mask (..., F) bool -> (sum of |a_pred - a_tgt|, number of frame triples),
    a(t) = x(t+1) - 2 x(t) + x(t-1), over triples whose three frames are all in `mask`. It does not
    depend on the reference frame (a constant offset has no second difference).
    """
    e = pred - tgt
    a = e[..., 2:] - 2.0 * e[..., 1:-1] + e[..., :-2]
    m = (mask[..., 2:] & mask[..., 1:-1] & mask[..., :-2]).to(a.dtype)
    return (a.abs() * m).sum(), m.sum()


def chain_log_ratios(lr: torch.Tensor, ref: torch.Tensor, stride: int, anchor: int = 0) -> torch.Tensor:
    """Eq. 9 in torch: K per-window log ratios -> the chained log ratio over the span.

    lr (B, K, N, W) log ratio of each window's frames to its frame 0, windows S apart; ref (B, N)
    long the span frame each query's chain starts at. Returns (B, N, F), F = W + (K-1) S: the
    log ratio of span frame f to frame ref, frame f decided by window min(f // S, K-1), windows
    linked through their frame S + a (a = `anchor`, 0..W-1-S), each window's ratios taken to its
    frame a - as `seurat_ros.model.lifting.chaining.chain_windows` does at inference.
    """
    b, k, n, w = lr.shape
    span = w + (k - 1) * stride
    if not 0 <= anchor <= w - 1 - stride:
        raise ValueError(f"chain anchor {anchor} must be in 0..W-1-S ({w - 1 - stride})")
    if anchor:
        lr = lr - lr[..., anchor:anchor + 1]
    link = lr[..., stride + anchor]                                   # (B, K, N)
    base = torch.cumsum(link, 1) - link                               # (B, K, N): sum of earlier links
    f = torch.arange(span, device=lr.device)
    kf = torch.clamp(f // stride, max=k - 1)                          # (F,) deciding window
    local = f - kf * stride
    absolute = base.transpose(1, 2)[:, :, kf] + lr.transpose(1, 2)[:, :, kf, local]   # (B, N, F)
    return absolute - torch.gather(absolute, 2, ref.unsqueeze(-1))


def still_loss(out: dict[str, Any], batch: dict[str, torch.Tensor], gamma: float) -> torch.Tensor:
    """L1 of the log ratios the model predicts for a window held still (`network.held_still`):
    nothing moves, so every ratio is 1. Queries and supports (masked as in Eq. 8), summed over
    iterations with weight gamma^(iters-1-i)."""
    n_it = len(out["q_log_ratio_iters"])
    total = torch.zeros((), device=batch["s_uv"].device)
    for i in range(n_it):
        for k in ("q", "s"):
            lr = out[f"{k}_log_ratio_iters"][i]
            e, c = ratio_l1(lr, torch.zeros_like(lr), batch[f"{k}_ref"], batch[f"{k}_mask"])
            total = total + gamma ** (n_it - 1 - i) * e / c.clamp(min=1)
    return total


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
        la = torch.zeros((), device=total.device)
        q = out["q_log_ratio_iters"][i]
        if chain is not None:
            k, stride = chain
            pred = chain_log_ratios(q.reshape(-1, k, *q.shape[1:]), batch["c_ref"], stride, cfg.chain_anchor)
            m = batch["c_mask"].to(pred.dtype)
            lc = ((pred - batch["c_lr"]).abs() * m).sum() / m.sum().clamp(min=1)
            if cfg.accel_weight > 0:
                sa, ca = accel_l1(pred, batch["c_lr"], batch["c_mask"])
                la = sa / ca.clamp(min=1)
        elif cfg.accel_weight > 0:
            sa, ca = accel_l1(q, batch["q_lr"], batch["q_mask"])
            la = sa / ca.clamp(min=1)
        total = total + wgt * (lq + ls + cfg.aux_weight * lp + cfg.chain_weight * lc + cfg.accel_weight * la)
        if i == n_it - 1:
            parts = {"loss_q": float(lq.detach()), "loss_s": float(ls.detach()), "loss_pos": float(lp.detach())}
            if chain is not None:
                parts["loss_chain"] = float(lc.detach())
            if cfg.accel_weight > 0:
                parts["loss_accel"] = float(la.detach())
    parts["loss"] = float(total.detach())
    return total, parts
