"""Transformer blocks of the Seurat network (see `seurat_ros.model.network` for the notation):
S sequences, L tokens, Lk context tokens, C channels, H heads, D = C / H.

CPU kernel fusion: with `fused=True` (set once per window by `SeuratNet.encode_support(...,
fused=True)`, what `WindowPredictor` does on the CPU), a block's output projection and second
MLP layer are fused with their residual add and the first MLP layer with its GELU (oneDNN
linear post-ops, the ones torch.compile's CPU backend emits): one pass over the activations
instead of two or three. Only where `fusable` holds (float32 CPU tensors, no autograd, no
autocast); the same numbers up to float rounding.
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

#: alpha_h = MOTION_GAIN * a_h in the motion-similarity term of `Attention` (a larger step for a_h under Adam)
MOTION_GAIN = 10.0

#: oneDNN linear with a fused element-wise post-op (absent from builds without oneDNN)
_LINEAR_POINTWISE = getattr(torch.ops.mkldnn, "_linear_pointwise", None)


def fusable(x: torch.Tensor) -> bool:
    """Whether the fused oneDNN linears apply to x: float32 on the CPU, no gradient, no autocast."""
    return (_LINEAR_POINTWISE is not None and x.device.type == "cpu" and x.dtype == torch.float32
            and not torch.is_grad_enabled() and torch.backends.mkldnn.is_available()
            and not torch.is_autocast_enabled("cpu"))


def linear_add(x: torch.Tensor, lin: nn.Linear, res: torch.Tensor, fused: bool = False) -> torch.Tensor:
    """res + lin(x), the add fused into the linear when `fused` and `fusable(x)`."""
    if fused and lin.bias is not None and fusable(x):
        return _LINEAR_POINTWISE.binary(x, res, lin.weight, lin.bias, "add")
    return res + lin(x)


class Mlp(nn.Module):
    def __init__(self, dim: int, ratio: float, dropout: float = 0.0):
        super().__init__()
        hid = int(dim * ratio)
        self.fc1 = nn.Linear(dim, hid)
        self.fc2 = nn.Linear(hid, dim)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.drop(self.fc2(F.gelu(self.fc1(x))))

    def residual(self, y: torch.Tensor, res: torch.Tensor, fused: bool = False) -> torch.Tensor:
        """res + mlp(y), fused where allowed (inference: dropout is the identity)."""
        if fused and self.fc1.bias is not None and fusable(y):
            hid = _LINEAR_POINTWISE(y, self.fc1.weight, self.fc1.bias, "gelu", [], "none")
            return linear_add(hid, self.fc2, res, fused)
        return res + self(y)


class Attention(nn.Module):
    """Multi-head (self or cross) attention over the second-to-last axis.

    motion: the attention logits get a motion-similarity term, -alpha_h * ||u_q - u_k||^2 with u
    the tokens' motion codes (`seurat_ros.model.network_features.motion_code`, E = 2W values per
    track) and alpha_h = `MOTION_GAIN` * a learned per-head scalar that starts at 0 (the block
    then computes exactly what it did without the term). It is written as extra query and key
    channels (E + 1 each): q' = [q, sqrt(D) alpha (2 u_q, -1)], k' = [k, (u_k, ||u_k||^2)], with
    the softmax scale kept at 1/sqrt(D), so the fused attention kernels run unchanged (v gets as
    many zero channels); the ||u_q||^2 term is the same for every key of a query and drops out of
    the softmax.
    """

    def __init__(self, dim: int, heads: int, dropout: float = 0.0, motion: bool = False):
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)
        self.dropout = dropout
        self.motion = nn.Parameter(torch.zeros(heads)) if motion else None    # (H,) a of alpha_h

    def keys_values(self, ctx: torch.Tensor, motion: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """ctx (S, Lk, C), motion: the keys' motion codes (S, Lk, E) -> k, v (S, H, Lk, D [+ E + 1])
        (v's extra channels are zeros)."""
        s, lk, c = ctx.shape
        h = self.heads
        k, v = self.kv(ctx).view(s, lk, 2, h, c // h).permute(2, 0, 3, 1, 4)
        if self.motion is not None and motion is not None:
            mk = torch.cat([motion, motion.square().sum(-1, keepdim=True)], dim=-1)   # (S, Lk, E+1)
            k = torch.cat([k, mk[:, None].expand(s, h, lk, mk.shape[-1]).to(k.dtype)], dim=-1)
            # zero channels in v too: CPU's fused attention kernel needs one head size (3x slower without)
            v = F.pad(v, (0, mk.shape[-1]))
        return k, v

    def motion_queries(self, motion: torch.Tensor, d: int) -> torch.Tensor:
        """The queries' motion codes (S, Lq, E) -> their extra channels (S, H, Lq, E + 1)."""
        alpha = (MOTION_GAIN * d ** 0.5) * self.motion                            # (H,)
        mq = torch.cat([2.0 * motion, -torch.ones_like(motion[..., :1])], dim=-1)  # (S, Lq, E+1)
        return alpha[None, :, None, None] * mq[:, None]

    def core(self, x: torch.Tensor, k: torch.Tensor, v: torch.Tensor, motion: torch.Tensor | None = None) -> torch.Tensor:
        """The attention before the output projection: x (S, Lq, C), k, v (S, H, Lk, D [+ E + 1]),
        motion: the queries' motion codes (S, Lq, E) -> (S, Lq, C)."""
        s, lq, c = x.shape
        lk = k.shape[2]
        d = c // self.heads
        q = self.q(x).view(s, lq, self.heads, d).transpose(1, 2)                  # (S, H, Lq, D)
        if k.shape[-1] > d:                                                        # keys with motion channels
            if motion is None:
                raise ValueError("keys with motion channels need the queries' motion codes")
            q = torch.cat([q, self.motion_queries(motion, d).to(q.dtype)], dim=-1)
        scale = d ** -0.5
        if lk <= 16 and lq <= 16 and not (self.training and self.dropout > 0):
            # short sequences (temporal attention over W frames): a plain batched matmul beats the
            # fused kernel on CPU by ~2x; numerically the same softmax attention, written out
            # because torch's softmax over rows of 8 is 2-6x slower than these elementwise ops
            a = (q @ k.transpose(-1, -2)) * scale                                  # (S, H, Lq, Lk)
            e = (a - a.amax(dim=-1, keepdim=True)).exp()
            o = (e / e.sum(dim=-1, keepdim=True)) @ v                              # (S, H, Lq, D)
        else:
            o = F.scaled_dot_product_attention(q, k, v, dropout_p=self.dropout if self.training else 0.0,
                                               scale=scale)
        return o[..., :d].transpose(1, 2).reshape(s, lq, c)

    def forward(self, x: torch.Tensor, ctx: torch.Tensor | None = None) -> torch.Tensor:
        """x (S, Lq, C), ctx (S, Lk, C) or None (self-attention) -> (S, Lq, C)."""
        return self.proj(self.core(x, *self.keys_values(x if ctx is None else ctx)))


class Block(nn.Module):
    """Pre-norm transformer block: attention (self, or cross to a context) + MLP.

    Cross blocks take the context's keys and values (`context`), computed once per window."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float, cross: bool = False, dropout: float = 0.0,
                 motion: bool = False):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.norm_ctx = nn.LayerNorm(dim) if cross else None
        self.attn = Attention(dim, heads, dropout, motion)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = Mlp(dim, mlp_ratio, dropout)

    def context(self, ctx: torch.Tensor, motion: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Keys and values of context tokens ctx (S, Lk, C), their motion codes (S, Lk, E) ->
        2 x (S, H, Lk, D [+ E + 1])."""
        assert self.norm_ctx is not None, "a self-attention block has no context"
        return self.attn.keys_values(self.norm_ctx(ctx), motion)

    def forward(self, x: torch.Tensor, kv: tuple[torch.Tensor, torch.Tensor] | None = None,
                fused: bool = False, motion: torch.Tensor | None = None) -> torch.Tensor:
        """x (S, L, C), kv: `context(...)` of a cross block (None: self-attention), motion: the
        motion codes (S, L, E) of x's tokens (read by a block with a motion term) -> (S, L, C)."""
        y = self.norm1(x)
        if kv is None:
            assert self.norm_ctx is None, "a cross block needs the context's keys and values"
            kv = self.attn.keys_values(y, motion)
        x = linear_add(self.attn.core(y, *kv, motion=motion), self.attn.proj, x, fused)
        return self.mlp.residual(self.norm2(x), x, fused)


@torch.no_grad()
def make_identity(block: Block) -> None:
    """Zero the output projections of a pre-norm block's attention and MLP, so that the block is
    the identity (x + 0 + 0) until training moves them (a layer added to a trained model)."""
    for lin in (block.attn.proj, block.mlp.fc2):
        lin.weight.zero_()
        if lin.bias is not None:
            lin.bias.zero_()


def motion_terms(net: nn.Module) -> list[nn.Parameter]:
    """The per-head parameters a of every motion-similarity term of `net`; ValueError when it has
    none (a model without `ModelConfig.motion_bias`)."""
    terms = [m.motion for m in net.modules() if isinstance(m, Attention) and m.motion is not None]
    if not terms:
        raise ValueError("the model has no motion-similarity terms (ModelConfig.motion_bias)")
    return terms


@torch.no_grad()
def set_motion_strength(net: nn.Module, alpha: float) -> None:
    """Set alpha of every motion-similarity term of `net` (each head's a = alpha / MOTION_GAIN)."""
    for a in motion_terms(net):
        a.fill_(alpha / MOTION_GAIN)


def freeze_motion_strength(net: nn.Module) -> None:
    """Keep every motion-similarity term's alpha where it is during training (no gradient)."""
    for a in motion_terms(net):
        a.requires_grad_(False)


def temporal(block: Block, h: torch.Tensor, fused: bool = False) -> torch.Tensor:
    """Attention over the W frames of each track: h (B, K, W, C) -> (B, K, W, C)."""
    b, k, w, c = h.shape
    return block(h.reshape(b * k, w, c), fused=fused).view(b, k, w, c)


def per_frame(motion: torch.Tensor | None, w: int) -> torch.Tensor | None:
    """Motion codes of tracks (B, K, E) -> the same for every frame (B*W, K, E), or None."""
    if motion is None:
        return None
    b, k, e = motion.shape
    return motion[:, None].expand(b, w, k, e).reshape(b * w, k, e)


def spatial(block: Block, h: torch.Tensor, fused: bool = False, motion: torch.Tensor | None = None) -> torch.Tensor:
    """Attention over the K points of each frame: h (B, K, W, C), motion codes (B, K, E) -> (B, K, W, C)."""
    b, k, w, c = h.shape
    x = h.transpose(1, 2).reshape(b * w, k, c)                      # (B*W, K, C)
    return block(x, fused=fused, motion=per_frame(motion, w)).view(b, w, k, c).transpose(1, 2)


def frame_context(block: Block, hs: torch.Tensor, motion: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Cross-attention keys/values of supporting tokens per frame: hs (B, M, W, C), motion codes
    (B, M, E) -> 2 x (B*W, H, M, D [+ E + 1])."""
    b, m, w, c = hs.shape
    return block.context(hs.transpose(1, 2).reshape(b * w, m, c), per_frame(motion, w))


def cross(block: Block, hq: torch.Tensor, kv: tuple[torch.Tensor, torch.Tensor], fused: bool = False,
          motion: torch.Tensor | None = None) -> torch.Tensor:
    """Each query token of frame t attends to the supporting tokens of frame t (`frame_context`):
    hq (B, N, W, C), motion codes (B, N, E) -> (B, N, W, C)."""
    b, n, w, c = hq.shape
    xq = hq.transpose(1, 2).reshape(b * w, n, c)                    # (B*W, N, C)
    return block(xq, kv, fused=fused, motion=per_frame(motion, w)).view(b, w, n, c).transpose(1, 2)


class Heads(nn.Module):
    """Log-ratio correction (B, K, W) and normalised position correction (B, K, W, 2)."""

    def __init__(self, dim: int):
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.ratio = nn.Linear(dim, 1)
        self.pos = nn.Linear(dim, 2)
        nn.init.zeros_(self.ratio.weight)
        nn.init.zeros_(self.ratio.bias)
        nn.init.zeros_(self.pos.weight)
        nn.init.zeros_(self.pos.bias)

    def forward(self, h: torch.Tensor, positions: bool = True) -> tuple[torch.Tensor, torch.Tensor | None]:
        """h (B, K, W, C) -> ratio (B, K, W), position (B, K, W, 2) or None (not `positions`)."""
        x = self.norm(h)
        return self.ratio(x).squeeze(-1), (self.pos(x) if positions else None)
