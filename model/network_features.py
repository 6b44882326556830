"""Input side of the Seurat network: normalised positions, per-frame track features and the
track embedding (see `seurat_ros.model.network` for the model and its notation).

Notation (CoTracker style): B batch, K tracks (N queries or M supporting tracks), W frames of
the window, C hidden channels, F = `ModelConfig.in_features` per-frame input features,
Fd / Fp Fourier octaves of displacements / positions.
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING, NamedTuple

import torch
import torch.nn as nn
import torch.nn.functional as F

if TYPE_CHECKING:  # pragma: no cover
    from seurat_ros.model.network import ModelConfig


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


def denormalise_positions(p: torch.Tensor, image_hw: torch.Tensor) -> torch.Tensor:
    """Inverse of `normalise_positions`: (B, K, W, 2) -> pixels."""
    hw = image_hw.to(p.dtype)
    wh = hw.flip(-1)[:, None, None, :]
    s = hw.max(dim=-1).values[:, None, None, None]
    return p * s + wh / 2 - 0.5


#: motion codes (`motion_code`): displacements in units of MOTION_SIGMA (normalised image
#: coordinates, ~2.5 px on a 256 px side), softly clipped at MOTION_CLIP of them
MOTION_SIGMA, MOTION_CLIP = 0.01, 4.0
#: `camera_flow`: reweighted least-squares iterations, ridge towards "nothing moves"
FLOW_ITERS, FLOW_RIDGE = 4, 1e-4


def camera_flow(p: torch.Tensor, vis: torch.Tensor) -> torch.Tensor:
    """The image motion that the camera gives a window's supporting tracks, as one affine map per
    frame from the frame-0 positions: p (B, M, W, 2) normalised positions, vis (B, M, W) ->
    A (B, W, 3, 2), p_t ~ [p_0, 1] A_t.

    Robust to things that move by themselves: iteratively reweighted least squares with Cauchy
    weights (scale `MOTION_SIGMA`), started from "nothing moves" (A_t = identity), so a static
    camera keeps its identity map even where a person covers half the grid. Tracks count where
    they are visible in frame 0 and frame t; a ridge (`FLOW_RIDGE`) towards the identity keeps a
    frame with few visible tracks well posed. Computed in float32."""
    p, vis = p.float(), vis.float()
    b, m, w, _ = p.shape
    x0 = torch.cat([p[:, :, 0], torch.ones_like(p[:, :, 0, :1])], dim=-1)         # (B, M, 3)
    y = p.transpose(1, 2)                                                        # (B, W, M, 2)
    seen = (vis[:, :, :1] * vis).transpose(1, 2)                                 # (B, W, M)
    eye = torch.eye(3, 2, device=p.device, dtype=p.dtype)                        # the identity map
    a = eye.expand(b, w, 3, 2)
    for _ in range(FLOW_ITERS):
        r = (y - apply_affine(x0, a)).square().sum(-1) / MOTION_SIGMA ** 2       # (B, W, M)
        wt = seen / (1.0 + r)                                                    # Cauchy weights
        xw = x0[:, None] * wt[..., None]                                         # (B, W, M, 3)
        # normal equations as broadcast sums (M x 3 x 3 products, not matmuls: tiny, and not counted as FLOPs)
        lhs = (xw[..., :, None] * x0[:, None, :, None, :]).sum(2) + FLOW_RIDGE * torch.eye(3, device=p.device)
        rhs = (xw[..., :, None] * y[..., None, :]).sum(2) + FLOW_RIDGE * eye     # (B, W, 3, 2)
        a = torch.linalg.solve(lhs, rhs)                                         # (B, W, 3, 2)
    return a


def apply_affine(x0: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
    """Frame-0 positions [p_0, 1] x0 (B, K, 3), maps a (B, W, 3, 2) -> (B, W, K, 2), [p_0, 1] A_t."""
    return (x0[:, None, :, :, None] * a[:, :, None]).sum(-2)


def motion_code(p: torch.Tensor, flow: torch.Tensor | None = None) -> torch.Tensor:
    """A track's motion in its window, for the attention's motion-similarity term: p (B, K, W, 2)
    normalised positions, flow (B, W, 3, 2) the camera's (`camera_flow`; None: a still camera)
    -> (B, K, E = 2W): the track's displacement from where the camera alone would have taken its
    frame-0 position, in units of `MOTION_SIGMA`, softly clipped (c tanh(x / c), c =
    `MOTION_CLIP`) and scaled by 1/sqrt(W), so that ||u_a - u_b||^2 is the mean over the
    window's frames of the squared difference of two tracks' own motions (both axes). Tracks that
    move with the camera, e.g. the background and a query on it, are close; the absolute
    position does not enter."""
    b, k, w, _ = p.shape
    if flow is None:
        d = p - p[:, :, :1]                                                      # (B, K, W, 2)
    else:
        x0 = torch.cat([p[:, :, 0], torch.ones_like(p[:, :, 0, :1])], dim=-1).float()   # (B, K, 3)
        d = p.float() - apply_affine(x0, flow).transpose(1, 2)                   # (B, K, W, 2)
    u = MOTION_CLIP * torch.tanh(d / (MOTION_SIGMA * MOTION_CLIP)) * (w ** -0.5)
    return u.reshape(b, k, 2 * w)


def track_features(p: torch.Tensor, vis: torch.Tensor, log_ratio: torch.Tensor, cfg: "ModelConfig") -> torch.Tensor:
    """Per-frame input features of tracks, the reference layout (the network computes the same
    values with `grouped_features`, columns in `feature_order`).

    p (B, K, W, 2) normalised positions, vis (B, K, W), log_ratio (B, K, W) -> (B, K, W, F)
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


def feature_order(cfg: "ModelConfig") -> list[int]:
    """Columns of `track_features` (without the last, the log ratio) in the order
    `grouped_features` computes them: every Fourier sine, every Fourier cosine, then the raw
    displacement, the position and the visibility."""
    fd, fp = cfg.disp_freqs, cfg.pos_freqs
    # track_features: fourier(d0) [dim j: sin k, cos k] (4 Fd), fourier(dprev) (4 Fd),
    # 8 d0 (2), 2 p (2), fourier(p) (4 Fp), vis (1)
    blocks = [(0, fd), (4 * fd, fd), (8 * fd + 4, fp)]                      # (offset, octaves) of the Fourier blocks
    sin = [off + j * 2 * f + k for off, f in blocks for j in range(2) for k in range(f)]
    cos = [off + j * 2 * f + f + k for off, f in blocks for j in range(2) for k in range(f)]
    return sin + cos + [8 * fd, 8 * fd + 1, 8 * fd + 2, 8 * fd + 3, 8 * fd + 4 + 4 * fp]


def grouped_features(p: torch.Tensor, vis: torch.Tensor, cfg: "ModelConfig") -> torch.Tensor:
    """`track_features(p, vis, 0, cfg)[..., :-1]`, the columns in `feature_order(cfg)`: the same
    values from one sine and one cosine call over every Fourier argument, written feature-major
    into one buffer (concatenating a few channels along the last axis is ~1/3 of
    `track_features`' time). p (B, K, W, 2), vis (B, K, W) -> (B, K, W, F-1), a transposed view
    of a (F-1, B*K*W) tensor. The inputs carry no gradient (positions come from data)."""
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


class EmbeddingBase(NamedTuple):
    """The refinement-independent part of a window's track embedding."""

    base: torch.Tensor   # (B, K, W, C) fc1 of every feature but the log ratio, plus fc1's bias
    w_lr: torch.Tensor   # (C,) fc1's column of the log ratio, times its feature scale 4
    te: torch.Tensor     # (W, C) time encoding


class TrackEmbedding(nn.Module):
    """Track features -> tokens: fc2(GELU(fc1(features))) + time encoding, (B, K, W, C).

    The features depend on the refinement iteration only through their last channel, the current
    log ratio, so fc1's product with the others is computed once per window (`prepare`):
    fc1([x; 4 lr]) = (W1' x + b1) + 4 lr w1, x from `grouped_features` (fc1's weight columns
    permuted to match). Runs in the dtype of the weights (float32 features are cast, so a model
    converted to bfloat16 runs without autocast).
    """

    def __init__(self, cfg: "ModelConfig"):
        super().__init__()
        self.cfg = cfg
        self.fc1 = nn.Linear(cfg.in_features, cfg.hidden)
        self.fc2 = nn.Linear(cfg.hidden, cfg.hidden)
        self.register_buffer("order", torch.tensor(feature_order(cfg)), persistent=False)

    def prepare(self, p: torch.Tensor, vis: torch.Tensor) -> EmbeddingBase:
        """p (B, K, W, 2) normalised positions, vis (B, K, W) -> the iteration-independent part."""
        wdt = self.fc1.weight.dtype
        x = grouped_features(p, vis, self.cfg).to(wdt)                           # (B, K, W, F-1)
        base = F.linear(x, self.fc1.weight[:, self.order], self.fc1.bias)        # (B, K, W, C)
        te = time_encoding(p.shape[2], self.cfg.hidden, self.cfg.time_freqs, p.device, torch.float32)
        return EmbeddingBase(base, self.fc1.weight[:, -1] * 4.0, te.to(wdt))

    def forward(self, pre: EmbeddingBase, lr: torch.Tensor | None) -> torch.Tensor:
        """lr (B, K, W) float32 current log ratios (None: zeros) -> tokens (B, K, W, C)."""
        h = pre.base if lr is None else pre.base + lr.to(pre.base.dtype).unsqueeze(-1) * pre.w_lr
        return self.fc2(F.gelu(h)) + pre.te
