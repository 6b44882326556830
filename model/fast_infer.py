"""Inference-only fast path of `SeuratNet` (two-branch models): the supporting branch once per
window, the query branch in chunks against cached cross-attention keys and values.

Numerically the same computation as `SeuratNet.forward` (same modules, same operations; only
the query batch is split, which changes matmul blocking at the ulp level), but:

* the supporting branch does not depend on the queries (paper Sec. 3.3: queries read the
  supporting tokens, never the reverse), so all `iters` iterations of it run once per window,
  not once per query chunk;
* the cross-attention keys/values `kv(norm_ctx(h_s^{l-1}))` of every layer and iteration are
  computed once (M*W tokens) instead of once per chunk;
* in the last iteration the supporting branch's last layer and heads are skipped: nothing reads
  them (queries attend to h_s^{l-1}, and the supporting log ratios of the last iteration are not
  returned here);
* the query position head (auxiliary output) is not evaluated.

Notation as in `model/network.py`: B batch (1 here), N queries, M supporting tracks, W frames,
C hidden channels, H heads, D = C/H.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from model.network import (
    Block,
    SeuratNet,
    check_inputs,
    normalise_positions,
    spatial,
    temporal,
    time_encoding,
    track_features,
)


@dataclass
class SupportCache:
    """What the query branch needs from the supporting branch of one window."""

    kv: list[list[tuple[torch.Tensor, torch.Tensor]]]   # [iter][layer] (k, v), each (B*W, H, M, D)
    image_hw: torch.Tensor                               # (B, 2) float32
    window: int                                          # W
    iters: int


def _kv(block: Block, hs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Cross-attention keys and values of supporting tokens hs (B, M, W, C) -> 2 x (B*W, H, M, D)."""
    b, m, w, c = hs.shape
    h = block.attn.heads
    ctx = block.norm_ctx(hs.transpose(1, 2).reshape(b * w, m, c))                # (B*W, M, C)
    k, v = block.attn.kv(ctx).view(b * w, m, 2, h, c // h).permute(2, 0, 3, 1, 4)
    return k, v


def _cross_cached(block: Block, hq: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """`network.cross` with precomputed keys/values: hq (B, N, W, C) -> (B, N, W, C)."""
    b, n, w, c = hq.shape
    h = block.attn.heads
    x = hq.transpose(1, 2).reshape(b * w, n, c)                                  # (B*W, N, C)
    q = block.attn.q(block.norm1(x)).view(b * w, n, h, c // h).transpose(1, 2)   # (B*W, H, N, D)
    o = F.scaled_dot_product_attention(q, k, v)                                  # (B*W, H, N, D)
    x = x + block.attn.proj(o.transpose(1, 2).reshape(b * w, n, c))
    x = x + block.mlp(block.norm2(x))
    return x.view(b, w, n, c).transpose(1, 2)


def _features(net: SeuratNet, p: torch.Tensor, vis: torch.Tensor, lr: torch.Tensor, embed: torch.nn.Module) -> torch.Tensor:
    """`SeuratNet._features` in the dtype of the embedding's weights (float32 features are cast,
    so a model converted to bfloat16 runs without autocast): (B, K, W, 2) ... -> (B, K, W, C)."""
    wdt = embed[0].weight.dtype
    x = track_features(p, vis, lr, net.cfg)                                      # (B, K, W, F) float32
    te = time_encoding(p.shape[2], net.cfg.hidden, net.cfg.time_freqs, p.device, torch.float32)
    if wdt == torch.float32:
        return embed(x) + te.to(x.dtype)                                         # exactly _features
    return embed(x.to(wdt)) + te.to(wdt)


def supports_fast_path(net: SeuratNet) -> bool:
    """The fast path applies to two-branch models (the one-branch ablation mixes queries and support)."""
    return bool(getattr(net.cfg, "two_branch", False))


@torch.no_grad()
def encode_support(net: SeuratNet, s_uv: torch.Tensor, s_vis: torch.Tensor, image_hw: torch.Tensor,
                   iters: int | None = None) -> SupportCache:
    """Run the supporting branch of every iteration: s_uv (B, M, W, 2) px, s_vis (B, M, W), image_hw (B, 2)."""
    if not supports_fast_path(net):
        raise ValueError("the fast path needs a two-branch model")
    b, m, w, _ = s_uv.shape
    # validate with a one-query dummy (the same checks as forward)
    check_inputs(s_uv[:, :1], s_vis[:, :1], s_uv, s_vis, image_hw)
    iters = net.cfg.iters if iters is None else int(iters)
    if iters < 1:
        raise ValueError("iters must be >= 1")
    dtype = torch.float32
    s_uv, s_vis, image_hw = s_uv.to(dtype), s_vis.to(dtype), image_hw.to(dtype)
    ps = normalise_positions(s_uv, image_hw)                                     # (B, M, W, 2)
    not_first = torch.ones(w, device=s_uv.device, dtype=dtype)
    not_first[0] = 0.0
    s_lr = s_uv.new_zeros(b, m, w)
    layers = net.cfg.layers
    kv: list[list[tuple[torch.Tensor, torch.Tensor]]] = []
    for it in range(iters):
        last = it == iters - 1
        hs = _features(net, ps, s_vis, s_lr, net.embed_s)                         # (B, M, W, C)
        per_layer = []
        for l in range(layers):
            per_layer.append(_kv(net.q_cross[l], hs))                            # from h_s^{l-1}
            if last and l == layers - 1:
                break                                                            # nobody reads it
            hs = spatial(net.s_space[l], temporal(net.s_time[l], hs))
        kv.append(per_layer)
        if not last:
            ds, _dps = net.s_heads(hs)
            s_lr = s_lr + ds.float() * not_first                                 # (B, M, W)
    return SupportCache(kv, image_hw, w, iters)


@torch.no_grad()
def predict_queries(net: SeuratNet, q_uv: torch.Tensor, q_vis: torch.Tensor, cache: SupportCache) -> torch.Tensor:
    """The query branch against a cached support: q_uv (B, N, W, 2) px, q_vis (B, N, W) -> (B, N, W)
    log ratios to frame 0 of the window (what `forward(...)["q_log_ratio"]` returns)."""
    if q_uv.dim() != 4 or q_uv.shape[-1] != 2 or q_uv.shape[2] != cache.window:
        raise ValueError(f"q_uv must be (B, N, {cache.window}, 2), got {tuple(q_uv.shape)}")
    b, n, w, _ = q_uv.shape
    if tuple(q_vis.shape) != (b, n, w):
        raise ValueError(f"q_vis must be {(b, n, w)}, got {tuple(q_vis.shape)}")
    if not torch.isfinite(q_uv).all():
        raise ValueError("track positions must be finite (fill occluded/unstarted frames first)")
    dtype = torch.float32
    q_uv, q_vis = q_uv.to(dtype), q_vis.to(dtype)
    pq = normalise_positions(q_uv, cache.image_hw)                               # (B, N, W, 2)
    not_first = torch.ones(w, device=q_uv.device, dtype=dtype)
    not_first[0] = 0.0
    q_lr = q_uv.new_zeros(b, n, w)
    if n == 0:
        return q_lr
    heads = net.q_heads
    for it in range(cache.iters):
        hq = _features(net, pq, q_vis, q_lr, net.embed_q)                         # (B, N, W, C)
        for l in range(net.cfg.layers):
            k, v = cache.kv[it][l]
            hq = _cross_cached(net.q_cross[l], temporal(net.q_time[l], hq), k, v)
        dq = heads.ratio(heads.norm(hq)).squeeze(-1)                             # (B, N, W)
        q_lr = q_lr + dq.float() * not_first
    return q_lr
