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
* the query position head (auxiliary output) is not evaluated;
* on the CPU in float32, each block's output projection and second MLP layer are fused with
  their residual add, and the first MLP layer with its GELU (oneDNN linear post-ops, the ones
  torch.compile's CPU backend emits): one pass over the activations instead of two or three.

Notation as in `model/network.py`: B batch (1 here), N queries, M supporting tracks, W frames,
C hidden channels, H heads, D = C/H.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from seurat_ros.model.network import (
    DISP0_BASE,
    DISPPREV_BASE,
    POS_BASE,
    Block,
    ModelConfig,
    SeuratNet,
    check_inputs,
    fourier_freqs,
    normalise_positions,
    time_encoding,
)


#: oneDNN linear with a fused element-wise post-op (absent from builds without oneDNN)
_LINEAR_POINTWISE = getattr(torch.ops.mkldnn, "_linear_pointwise", None)


def _fused(x: torch.Tensor) -> bool:
    """Whether the fused oneDNN linears apply to x: float32 on the CPU, not under autocast."""
    return (_LINEAR_POINTWISE is not None and x.device.type == "cpu" and x.dtype == torch.float32
            and torch.backends.mkldnn.is_available() and not torch.is_autocast_enabled("cpu"))


def _linear_add(x: torch.Tensor, lin: torch.nn.Linear, res: torch.Tensor) -> torch.Tensor:
    """res + lin(x), the add fused into the linear where `_fused` allows."""
    if _fused(x) and lin.bias is not None:
        return _LINEAR_POINTWISE.binary(x, res, lin.weight, lin.bias, "add")
    return res + lin(x)


def _mlp_add(block: Block, x: torch.Tensor) -> torch.Tensor:
    """x + block.mlp(block.norm2(x)) (inference: dropout is the identity), fused where `_fused` allows."""
    mlp = block.mlp
    y = block.norm2(x)
    if _fused(y) and mlp.fc1.bias is not None:
        return _linear_add(_LINEAR_POINTWISE(y, mlp.fc1.weight, mlp.fc1.bias, "gelu", [], "none"), mlp.fc2, x)
    return x + mlp(y)


def _self_block(block: Block, x: torch.Tensor) -> torch.Tensor:
    """`Block.forward` without a context: x (S, L, C) -> (S, L, C)."""
    x = _linear_add(block.attn.core(block.norm1(x)), block.attn.proj, x)
    return _mlp_add(block, x)


def _temporal(block: Block, h: torch.Tensor) -> torch.Tensor:
    """`network.temporal`: attention over the W frames of each track, h (B, K, W, C) -> (B, K, W, C)."""
    b, k, w, c = h.shape
    return _self_block(block, h.reshape(b * k, w, c)).view(b, k, w, c)


def _spatial(block: Block, h: torch.Tensor) -> torch.Tensor:
    """`network.spatial`: attention over the K points of each frame, h (B, K, W, C) -> (B, K, W, C)."""
    b, k, w, c = h.shape
    x = h.transpose(1, 2).reshape(b * w, k, c)                                   # (B*W, K, C)
    return _self_block(block, x).view(b, w, k, c).transpose(1, 2)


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
    x = _linear_add(o.transpose(1, 2).reshape(b * w, n, c), block.attn.proj, x)
    x = _mlp_add(block, x)
    return x.view(b, w, n, c).transpose(1, 2)


def feature_order(cfg: ModelConfig) -> list[int]:
    """Columns of `track_features` (without the last, the log ratio) in the order
    `grouped_features` computes them: every Fourier sine, every Fourier cosine, then the raw
    displacement, the position and the visibility. Fd = cfg.disp_freqs, Fp = cfg.pos_freqs."""
    fd, fp = cfg.disp_freqs, cfg.pos_freqs
    # track_features: fourier(d0) [dim j: sin k, cos k] (4 Fd), fourier(dprev) (4 Fd),
    # 8 d0 (2), 2 p (2), fourier(p) (4 Fp), vis (1)
    blocks = [(0, fd), (4 * fd, fd), (8 * fd + 4, fp)]                      # (offset, octaves) of the Fourier blocks
    sin = [off + j * 2 * f + k for off, f in blocks for j in range(2) for k in range(f)]
    cos = [off + j * 2 * f + f + k for off, f in blocks for j in range(2) for k in range(f)]
    return sin + cos + [8 * fd, 8 * fd + 1, 8 * fd + 2, 8 * fd + 3, 8 * fd + 4 + 4 * fp]


def grouped_features(p: torch.Tensor, vis: torch.Tensor, cfg: ModelConfig) -> torch.Tensor:
    """`track_features(p, vis, 0, cfg)[..., :-1]`, the columns in `feature_order(cfg)`: the same
    values from one sine and one cosine call over every Fourier argument, written feature-major
    into one buffer (concatenating a few channels along the last axis is ~1/3 of
    `track_features`' time). p (B, K, W, 2), vis (B, K, W) -> (B, K, W, F-1), a transposed view
    of a (F-1, B*K*W) tensor."""
    b, k, w, _ = p.shape
    t = b * k * w
    fd, fp = cfg.disp_freqs, cfg.pos_freqs
    a = 4 * fd + 2 * fp                                                          # Fourier arguments
    pt = p.permute(3, 0, 1, 2).reshape(2, 1, b * k, w)                           # (2, 1, B*K, W)
    d0 = pt - pt[..., :1]
    dprev = torch.zeros_like(pt)
    torch.sub(pt[..., 1:], pt[..., :-1], out=dprev[..., 1:])

    def freqs(octaves: int, base: float) -> torch.Tensor:                        # (F, 1, 1)
        return fourier_freqs(octaves, base, p.device, p.dtype)[:, None, None]

    arg = p.new_empty(a, t)
    torch.mul(d0, freqs(fd, DISP0_BASE), out=arg[:2 * fd].view(2, fd, b * k, w))
    torch.mul(dprev, freqs(fd, DISPPREV_BASE), out=arg[2 * fd:4 * fd].view(2, fd, b * k, w))
    torch.mul(pt, freqs(fp, POS_BASE), out=arg[4 * fd:].view(2, fp, b * k, w))
    x = p.new_empty(2 * a + 5, t)                                                # (F-1, B*K*W)
    torch.sin(arg, out=x[:a])
    torch.cos(arg, out=x[a:2 * a])
    torch.mul(d0.reshape(2, t), 8.0, out=x[2 * a:2 * a + 2])
    torch.mul(pt.reshape(2, t), 2.0, out=x[2 * a + 2:2 * a + 4])
    x[2 * a + 4] = vis.to(p.dtype).reshape(t) * 2.0 - 1.0
    return x.t().view(b, k, w, -1)


class _Embedding:
    """`SeuratNet._features` for every refinement iteration of one window, in the dtype of the
    embedding's weights (float32 features are cast, so a model converted to bfloat16 runs
    without autocast).

    The track features depend on the iteration only through their last channel, the current log
    ratio (`track_features` puts it last), so the first linear layer's product with the other
    channels is computed once: W1 [x; 4 lr] + b1 = (W1' x + b1) + 4 lr w1. x comes from
    `grouped_features` (the same values, columns reordered, the weight's columns with them).
    Same numbers as `_features` up to float rounding.
    """

    def __init__(self, net: SeuratNet, p: torch.Tensor, vis: torch.Tensor, embed: torch.nn.Module):
        self.embed = embed
        lin1 = embed[0]                                                          # Linear(F, C)
        wdt = lin1.weight.dtype
        x = grouped_features(p, vis, net.cfg).to(wdt)                            # (B, K, W, F-1)
        order = torch.tensor(feature_order(net.cfg), device=p.device)
        self.base = F.linear(x, lin1.weight[:, order], lin1.bias)                # (B, K, W, C)
        self.w_lr = lin1.weight[:, -1] * 4.0                                     # (C,) as in track_features
        te = time_encoding(p.shape[2], net.cfg.hidden, net.cfg.time_freqs, p.device, torch.float32)
        self.te = te.to(wdt)                                                     # (W, C)

    def __call__(self, lr: torch.Tensor | None) -> torch.Tensor:
        """lr (B, K, W) float32 current log ratios, None for zeros -> (B, K, W, C)."""
        h = self.base if lr is None else self.base + lr.to(self.base.dtype).unsqueeze(-1) * self.w_lr
        h = self.embed[2](self.embed[1](h))                                      # GELU, Linear(C, C)
        return h + self.te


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
    s_lr = None                                                                  # (B, M, W) after iteration 0
    layers = net.cfg.layers
    embed = _Embedding(net, ps, s_vis, net.embed_s)
    kv: list[list[tuple[torch.Tensor, torch.Tensor]]] = []
    for it in range(iters):
        last = it == iters - 1
        hs = embed(s_lr)                                                         # (B, M, W, C)
        per_layer = []
        for l in range(layers):
            per_layer.append(_kv(net.q_cross[l], hs))                            # from h_s^{l-1}
            if last and l == layers - 1:
                break                                                            # nobody reads it
            hs = _spatial(net.s_space[l], _temporal(net.s_time[l], hs))
        kv.append(per_layer)
        if not last:
            ds = net.s_heads.ratio(net.s_heads.norm(hs)).squeeze(-1)             # (B, M, W); no pos head
            s_lr = ds.float() * not_first if s_lr is None else s_lr + ds.float() * not_first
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
    embed = _Embedding(net, pq, q_vis, net.embed_q)
    for it in range(cache.iters):
        hq = embed(q_lr if it else None)                                         # (B, N, W, C)
        for l in range(net.cfg.layers):
            k, v = cache.kv[it][l]
            hq = _cross_cached(net.q_cross[l], _temporal(net.q_time[l], hq), k, v)
        dq = heads.ratio(heads.norm(hq)).squeeze(-1)                             # (B, N, W)
        q_lr = q_lr + dq.float() * not_first
    return q_lr
