"""The Seurat window model (paper Sec. 3.2-3.4): two-branch trajectory transformer.

Notation (CoTracker style): B batch, N query tracks, M supporting tracks, W frames of the
window, C hidden channels, H heads.

* Supporting branch: embedding -> L x [temporal attention (over the W frames of one track)
  -> spatial attention (over the M supporting points of one frame)].
* Query branch: embedding -> L x [temporal attention -> cross-attention from the query token
  of frame t to the supporting tokens of frame t]; layer l attends to the supporting features
  of layer l-1 (paper Eq. 6). Queries never attend to each other, so a query's prediction does
  not depend on which other queries are in the batch.
* Heads on both branches regress the log depth ratio of every frame to frame 0 of the window
  (frame 0 is exactly 0) and, as an auxiliary task, the position of occluded points.
* Iterative refinement: the current log-ratio estimate is embedded with the tracks and the
  network predicts a correction; `iters` iterations (paper: 4).

Embedding (invariant to the image size and to where the window sits in the video):
  positions are normalised by the longer image side S = max(h, w) with pixel-edge coordinates,
  p = ((uv + 0.5) - (w, h) / 2) / S; per frame t of a track we embed
  - Fourier features (sin, cos) of the displacement p_t - p_0 to the window's first frame,
  - Fourier features of the displacement p_t - p_{t-1} to the previous frame (0 at t=0),
  - the raw displacement, the absolute normalised position p_t (perspective effects depend on
    it) and low-frequency Fourier features of p_t (lets attention find nearby points),
  - visibility, and the current log-ratio estimate,
  plus a sinusoidal encoding of t inside the window (never of the absolute frame number).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import torch
import torch.nn as nn
import torch.nn.functional as F

from seurat_ros.errors import CheckpointError
from seurat_ros.model.shipped import SOURCE_WEIGHTS, default_weights

#: the checkpoint shipped with the package, in a source checkout (`default_weights()` also finds an install's)
DEFAULT_WEIGHTS = SOURCE_WEIGHTS


@dataclass
class ModelConfig:
    hidden: int = 128            # C
    layers: int = 2              # L
    heads: int = 4
    mlp_ratio: float = 2.0
    iters: int = 4               # refinement iterations (training and inference)
    window: int = 8              # W the model was trained with (informative; forward accepts any W)
    disp_freqs: int = 8          # Fourier octaves of displacements
    pos_freqs: int = 4           # Fourier octaves of the absolute position
    time_freqs: int = 8          # sinusoidal channels (pairs) of the in-window frame index
    two_branch: bool = True      # False: one encoder over query+support tokens (Table 5 ablation)
    dropout: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ModelConfig":
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown ModelConfig keys: {sorted(unknown)}")
        cfg = cls(**d)
        cfg.validate()
        return cfg

    def validate(self) -> None:
        if self.hidden <= 0 or self.layers <= 0 or self.heads <= 0 or self.iters <= 0:
            raise ValueError("hidden, layers, heads and iters must be positive")
        if self.hidden % self.heads:
            raise ValueError(f"hidden {self.hidden} is not divisible by heads {self.heads}")
        if self.window < 2:
            raise ValueError("window must be at least 2 frames")

    @property
    def in_features(self) -> int:
        # disp0 fourier + dispprev fourier (2*2*F each), raw disp (2), abs pos (2),
        # abs pos fourier (2*2*Fp), visibility (1), log ratio (1)
        return 8 * self.disp_freqs + 2 + 2 + 4 * self.pos_freqs + 1 + 1


#: named presets for `seurat train --config`
PRESETS: dict[str, ModelConfig] = {
    "cpu": ModelConfig(hidden=128, layers=2, heads=4, mlp_ratio=2.0, iters=3),
    "tiny": ModelConfig(hidden=32, layers=1, heads=2, mlp_ratio=2.0, iters=2),
    "full": ModelConfig(hidden=384, layers=2, heads=8, mlp_ratio=4.0, iters=4),
}


# --------------------------------------------------------------------------------------------
# embedding


#: base frequencies of the Fourier features: displacement to frame 0, to the previous frame, position
DISP0_BASE, DISPPREV_BASE, POS_BASE = 4.0, 16.0, 1.0


def fourier_freqs(octaves: int, base: float, device, dtype) -> torch.Tensor:
    """(octaves,) frequencies base * 2^k * pi of `fourier`."""
    return base * math.pi * (2.0 ** torch.arange(octaves, device=device, dtype=dtype))


def fourier(x: torch.Tensor, octaves: int, base: float = 1.0) -> torch.Tensor:
    """x (..., D) -> (..., 2*D*octaves): sin/cos of x * base * 2^k * pi, k < octaves."""
    freqs = fourier_freqs(octaves, base, x.device, x.dtype)       # (F,)
    xf = x.unsqueeze(-1) * freqs                                   # (..., D, F)
    return torch.cat([xf.sin(), xf.cos()], dim=-1).flatten(-2)     # (..., D*2F)


def time_encoding(w: int, channels: int, pairs: int, device, dtype) -> torch.Tensor:
    """Sinusoidal encoding of the in-window frame index: (W, channels), zero-padded."""
    t = torch.arange(w, device=device, dtype=torch.float32)[:, None]          # (W, 1)
    div = torch.exp(torch.arange(pairs, device=device, dtype=torch.float32) * (-math.log(100.0) / pairs))
    enc = torch.cat([torch.sin(t * div), torch.cos(t * div)], dim=-1)         # (W, 2P)
    out = torch.zeros(w, channels, device=device, dtype=torch.float32)
    out[:, : enc.shape[1]] = enc
    return out.to(dtype)


def normalise_positions(uv: torch.Tensor, image_hw: torch.Tensor) -> torch.Tensor:
    """uv (B, K, W, 2) pixels, image_hw (B, 2) (h, w) -> (B, K, W, 2), longer side spans [-0.5, 0.5]."""
    hw = image_hw.to(uv.dtype)
    wh = hw.flip(-1)[:, None, None, :]                             # (B, 1, 1, 2) (w, h)
    s = hw.max(dim=-1).values[:, None, None, None]                 # (B, 1, 1, 1)
    return ((uv + 0.5) - wh / 2) / s


def track_features(p: torch.Tensor, vis: torch.Tensor, log_ratio: torch.Tensor, cfg: ModelConfig) -> torch.Tensor:
    """Per-frame input features of tracks.

    p (B, K, W, 2) normalised positions, vis (B, K, W), log_ratio (B, K, W) -> (B, K, W, in_features)
    """
    d0 = p - p[:, :, :1]                                           # (B, K, W, 2) to first frame
    dprev = torch.cat([torch.zeros_like(p[:, :, :1]), p[:, :, 1:] - p[:, :, :-1]], dim=2)
    feats = [
        fourier(d0, cfg.disp_freqs, base=DISP0_BASE),
        fourier(dprev, cfg.disp_freqs, base=DISPPREV_BASE),
        d0 * 8.0,
        p * 2.0,
        fourier(p, cfg.pos_freqs, base=POS_BASE),
        vis.to(p.dtype).unsqueeze(-1) * 2.0 - 1.0,
        log_ratio.to(p.dtype).unsqueeze(-1) * 4.0,
    ]
    return torch.cat(feats, dim=-1)


# --------------------------------------------------------------------------------------------
# transformer blocks


class Mlp(nn.Module):
    def __init__(self, dim: int, ratio: float, dropout: float = 0.0):
        super().__init__()
        hid = int(dim * ratio)
        self.fc1 = nn.Linear(dim, hid)
        self.fc2 = nn.Linear(hid, dim)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.drop(self.fc2(F.gelu(self.fc1(x))))


class Attention(nn.Module):
    """Multi-head (self or cross) attention over the second-to-last axis with fused SDPA."""

    def __init__(self, dim: int, heads: int, dropout: float = 0.0):
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)
        self.dropout = dropout

    def forward(self, x: torch.Tensor, ctx: torch.Tensor | None = None) -> torch.Tensor:
        """x (S, Lq, C), ctx (S, Lk, C) or None (self-attention) -> (S, Lq, C)."""
        return self.proj(self.core(x, ctx))

    def core(self, x: torch.Tensor, ctx: torch.Tensor | None = None) -> torch.Tensor:
        """The attention before the output projection: x (S, Lq, C), ctx (S, Lk, C) or None -> (S, Lq, C)."""
        ctx = x if ctx is None else ctx
        s, lq, c = x.shape
        lk = ctx.shape[1]
        h = self.heads
        q = self.q(x).view(s, lq, h, c // h).transpose(1, 2)                       # (S, H, Lq, C/H)
        k, v = self.kv(ctx).view(s, lk, 2, h, c // h).permute(2, 0, 3, 1, 4)      # (S, H, Lk, C/H) each
        if lk <= 16 and lq <= 16 and not (self.training and self.dropout > 0):
            # short sequences (temporal attention over W frames): a plain batched matmul beats the
            # fused kernel on CPU by ~2x; numerically the same softmax attention, written out
            # because torch's softmax over rows of 8 is 2-6x slower than these elementwise ops
            a = (q @ k.transpose(-1, -2)) * (q.shape[-1] ** -0.5)                  # (S, H, Lq, Lk)
            e = (a - a.amax(dim=-1, keepdim=True)).exp()
            o = (e / e.sum(dim=-1, keepdim=True)) @ v                              # (S, H, Lq, C/H)
        else:
            o = F.scaled_dot_product_attention(q, k, v, dropout_p=self.dropout if self.training else 0.0)
        return o.transpose(1, 2).reshape(s, lq, c)


class Block(nn.Module):
    """Pre-norm transformer block: attention (self, or cross to a context) + MLP."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float, cross: bool = False, dropout: float = 0.0):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.norm_ctx = nn.LayerNorm(dim) if cross else None
        self.attn = Attention(dim, heads, dropout)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = Mlp(dim, mlp_ratio, dropout)

    def forward(self, x: torch.Tensor, ctx: torch.Tensor | None = None) -> torch.Tensor:
        """x (S, L, C), ctx (S, Lk, C) -> (S, L, C)."""
        if self.norm_ctx is not None:
            assert ctx is not None
            x = x + self.attn(self.norm1(x), self.norm_ctx(ctx))
        else:
            x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


def temporal(block: Block, h: torch.Tensor) -> torch.Tensor:
    """Attention over the W frames of each track: h (B, K, W, C) -> (B, K, W, C)."""
    b, k, w, c = h.shape
    return block(h.reshape(b * k, w, c)).view(b, k, w, c)


def spatial(block: Block, h: torch.Tensor) -> torch.Tensor:
    """Attention over the K points of each frame: h (B, K, W, C) -> (B, K, W, C)."""
    b, k, w, c = h.shape
    x = h.transpose(1, 2).reshape(b * w, k, c)                      # (B*W, K, C)
    return block(x).view(b, w, k, c).transpose(1, 2)


def cross(block: Block, hq: torch.Tensor, hs: torch.Tensor) -> torch.Tensor:
    """Each query token of frame t attends to the supporting tokens of frame t.

    hq (B, N, W, C), hs (B, M, W, C) -> (B, N, W, C)
    """
    b, n, w, c = hq.shape
    m = hs.shape[1]
    xq = hq.transpose(1, 2).reshape(b * w, n, c)                    # (B*W, N, C)
    xs = hs.transpose(1, 2).reshape(b * w, m, c)                    # (B*W, M, C)
    return block(xq, xs).view(b, w, n, c).transpose(1, 2)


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

    def forward(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = self.norm(h)
        return self.ratio(x).squeeze(-1), self.pos(x)


# --------------------------------------------------------------------------------------------
# the model


class SeuratNet(nn.Module):
    def __init__(self, cfg: ModelConfig | None = None):
        super().__init__()
        cfg = cfg or ModelConfig()
        cfg.validate()
        self.cfg = cfg
        c = cfg.hidden
        mk = lambda cross_=False: Block(c, cfg.heads, cfg.mlp_ratio, cross_, cfg.dropout)  # noqa: E731
        self.embed_s = nn.Sequential(nn.Linear(cfg.in_features, c), nn.GELU(), nn.Linear(c, c))
        self.s_time = nn.ModuleList([mk() for _ in range(cfg.layers)])
        self.s_space = nn.ModuleList([mk() for _ in range(cfg.layers)])
        self.s_heads = Heads(c)
        if cfg.two_branch:
            self.embed_q = nn.Sequential(nn.Linear(cfg.in_features, c), nn.GELU(), nn.Linear(c, c))
            self.q_time = nn.ModuleList([mk() for _ in range(cfg.layers)])
            self.q_cross = nn.ModuleList([mk(True) for _ in range(cfg.layers)])
            self.q_heads = Heads(c)
        else:
            # one encoder over [queries; supports]: a learned type embedding tells them apart
            self.type_embed = nn.Parameter(torch.zeros(2, c))

    # -- one pass of the transformer ---------------------------------------------------------
    def _features(self, p, vis, lr, embed: nn.Module) -> torch.Tensor:
        x = track_features(p, vis, lr, self.cfg)                                   # (B, K, W, F)
        te = time_encoding(p.shape[2], self.cfg.hidden, self.cfg.time_freqs, p.device, torch.float32)
        return embed(x) + te.to(x.dtype)                                            # (B, K, W, C)

    def _pass_two_branch(self, pq, q_vis, q_lr, ps, s_vis, s_lr):
        hs = self._features(ps, s_vis, s_lr, self.embed_s)                          # (B, M, W, C)
        hq = self._features(pq, q_vis, q_lr, self.embed_q)                          # (B, N, W, C)
        for l in range(self.cfg.layers):
            hs_prev = hs                                                            # h_s^{l-1}
            hs = spatial(self.s_space[l], temporal(self.s_time[l], hs))
            if hq.shape[1] > 0:
                hq = cross(self.q_cross[l], temporal(self.q_time[l], hq), hs_prev)
        return self.q_heads(hq), self.s_heads(hs)

    def _pass_one_branch(self, pq, q_vis, q_lr, ps, s_vis, s_lr):
        n = pq.shape[1]
        p = torch.cat([pq, ps], dim=1)
        vis = torch.cat([q_vis, s_vis], dim=1)
        lr = torch.cat([q_lr, s_lr], dim=1)
        h = self._features(p, vis, lr, self.embed_s)                                # (B, N+M, W, C)
        types = torch.cat([self.type_embed[0].expand(n, -1), self.type_embed[1].expand(ps.shape[1], -1)])
        h = h + types[None, :, None, :].to(h.dtype)
        for l in range(self.cfg.layers):
            h = spatial(self.s_space[l], temporal(self.s_time[l], h))
        dr, dp = self.s_heads(h)
        return (dr[:, :n], dp[:, :n]), (dr[:, n:], dp[:, n:])

    # -- forward ------------------------------------------------------------------------------
    def forward(self, q_uv, q_vis, s_uv, s_vis, image_hw, iters: int | None = None) -> dict[str, Any]:
        """q_uv (B, N, W, 2) px, q_vis (B, N, W), s_uv (B, M, W, 2), s_vis (B, M, W), image_hw (B, 2).

        Returns log ratios to frame 0 of the window (frame 0 exactly 0) for every iteration and
        the auxiliary positions (pixels) of the last iteration; see docs/design.md.
        """
        check_inputs(q_uv, q_vis, s_uv, s_vis, image_hw)
        iters = self.cfg.iters if iters is None else int(iters)
        if iters < 1:
            raise ValueError("iters must be >= 1")
        dtype = torch.float32
        q_uv, s_uv, image_hw = q_uv.to(dtype), s_uv.to(dtype), image_hw.to(dtype)
        q_vis, s_vis = q_vis.to(dtype), s_vis.to(dtype)
        pq = normalise_positions(q_uv, image_hw)                                    # (B, N, W, 2)
        ps = normalise_positions(s_uv, image_hw)                                    # (B, M, W, 2)
        b, n, w, _ = q_uv.shape
        m = s_uv.shape[1]
        not_first = torch.ones(w, device=q_uv.device, dtype=dtype)
        not_first[0] = 0.0                                                          # frame 0 stays 0
        q_lr = q_uv.new_zeros(b, n, w)
        s_lr = s_uv.new_zeros(b, m, w)
        q_lrs, s_lrs, q_ps, s_ps = [], [], [], []
        run = self._pass_two_branch if self.cfg.two_branch else self._pass_one_branch
        for _ in range(iters):
            (dq, dpq), (ds, dps) = run(pq, q_vis, q_lr.detach(), ps, s_vis, s_lr.detach())
            q_lr = q_lr.detach() + dq.float() * not_first                           # (B, N, W)
            s_lr = s_lr.detach() + ds.float() * not_first                           # (B, M, W)
            q_lrs.append(q_lr)
            s_lrs.append(s_lr)
            q_ps.append(pq + dpq.float())
            s_ps.append(ps + dps.float())
        return {
            "q_log_ratio": q_lr,
            "s_log_ratio": s_lr,
            "q_uv": denormalise_positions(q_ps[-1], image_hw),
            "s_uv": denormalise_positions(s_ps[-1], image_hw),
            "q_log_ratio_iters": q_lrs,
            "s_log_ratio_iters": s_lrs,
            "q_pos_iters": q_ps,          # normalised positions (for the auxiliary loss)
            "s_pos_iters": s_ps,
        }


def denormalise_positions(p: torch.Tensor, image_hw: torch.Tensor) -> torch.Tensor:
    """Inverse of `normalise_positions`: (B, K, W, 2) -> pixels."""
    hw = image_hw.to(p.dtype)
    wh = hw.flip(-1)[:, None, None, :]
    s = hw.max(dim=-1).values[:, None, None, None]
    return p * s + wh / 2 - 0.5


def check_inputs(q_uv, q_vis, s_uv, s_vis, image_hw) -> None:
    """Clear errors for malformed window tensors (shapes named as in the module docstring)."""
    if q_uv.dim() != 4 or q_uv.shape[-1] != 2:
        raise ValueError(f"q_uv must be (B, N, W, 2), got {tuple(q_uv.shape)}")
    if s_uv.dim() != 4 or s_uv.shape[-1] != 2:
        raise ValueError(f"s_uv must be (B, M, W, 2), got {tuple(s_uv.shape)}")
    b, n, w, _ = q_uv.shape
    if s_uv.shape[0] != b or s_uv.shape[2] != w:
        raise ValueError(f"s_uv {tuple(s_uv.shape)} does not match q_uv {tuple(q_uv.shape)} in B or W")
    if tuple(q_vis.shape) != (b, n, w):
        raise ValueError(f"q_vis must be {(b, n, w)}, got {tuple(q_vis.shape)}")
    if tuple(s_vis.shape) != tuple(s_uv.shape[:3]):
        raise ValueError(f"s_vis must be {tuple(s_uv.shape[:3])}, got {tuple(s_vis.shape)}")
    if tuple(image_hw.shape) != (b, 2):
        raise ValueError(f"image_hw must be ({b}, 2), got {tuple(image_hw.shape)}")
    if s_uv.shape[1] == 0:
        raise ValueError("at least one supporting track is needed")
    if w < 1:
        raise ValueError("empty window")
    if not (torch.isfinite(q_uv).all() and torch.isfinite(s_uv).all()):
        raise ValueError("track positions must be finite (fill occluded/unstarted frames first)")
    if not (image_hw > 0).all():
        raise ValueError("image_hw must be positive")


# --------------------------------------------------------------------------------------------
# checkpoints


def build_model(cfg: ModelConfig) -> SeuratNet:
    return SeuratNet(cfg)


def load_model(path: str | Path | None = None, device: str = "cpu") -> tuple[SeuratNet, ModelConfig]:
    """Load a checkpoint written by `seurat train` (or the shipped weights when path is None).

    The file holds only tensors and plain python types: {"model": state_dict, "config": dict, ...};
    it is read with `torch.load(weights_only=True)`. The model is returned in eval mode.
    FileNotFoundError when the file is missing; `CheckpointError` (a SeuratError and a ValueError)
    when it cannot be loaded.
    """
    p = Path(path) if path is not None else default_weights()
    if not p.is_file():
        raise FileNotFoundError(f"checkpoint not found: {p}")
    try:
        ckpt = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - corrupt / foreign file
        raise CheckpointError(f"cannot read checkpoint {p}: {exc}") from exc
    if not isinstance(ckpt, dict) or "model" not in ckpt or "config" not in ckpt:
        raise CheckpointError(f"{p} is not a seurat checkpoint (needs 'model' and 'config')")
    try:
        cfg = ModelConfig.from_dict(dict(ckpt["config"]))
        net = SeuratNet(cfg)
        state = ckpt["model"]
        state = {k.removeprefix("module."): v for k, v in state.items()}
        net.load_state_dict(state)
    except (ValueError, TypeError, KeyError, AttributeError, RuntimeError) as exc:  # config or weights do not fit
        raise CheckpointError(f"checkpoint {p} does not fit the model: {type(exc).__name__}: {exc}") from exc
    net.to(device).eval()
    return net, cfg
