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
* Optional (`ModelConfig.motion_bias`): spatial and cross attention favour tracks whose own
  motion in the window (the camera's image motion, `camera_flow`, removed) resembles theirs
  (`network_blocks.Attention`).

One computation for training and inference: the supporting branch does not depend on the
queries (they read it, never the reverse), so `SeuratNet.forward` is the composition
`decode_queries(encode_support(supports), queries)`. `SupportEncoder` runs every iteration of the
supporting branch once per window and `encode_support` turns its tokens h_s^{l-1} into the
cross-attention keys/values of every layer and iteration (`SupportCache`); `QueryDecoder` runs
the query branch against them, in as many query chunks as the caller likes. Inference
(`outputs=False`, `positions=False`) skips what nobody reads: the supporting branch's last layer
and heads in the last iteration, the position heads. `fused=True` (CPU inference) fuses
linears with their residual add / GELU (`seurat_ros.model.network_blocks`).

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

from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import torch
import torch.nn as nn

from seurat_ros.errors import CheckpointError
from seurat_ros.model.network_blocks import Block, Heads, cross, frame_context, spatial, temporal
from seurat_ros.model.network_features import (  # noqa: F401 - re-exported: the network's public names
    DISP0_BASE, DISPPREV_BASE, POS_BASE, EmbeddingBase, TrackEmbedding, denormalise_positions, feature_order,
    camera_flow, fourier, fourier_freqs, grouped_features, motion_code, normalise_positions, time_encoding, track_features)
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
    still_reference: bool = False  # output f(window) - f(window held still): no motion, no depth change
    motion_bias: bool = False    # spatial and cross attention favour tracks that move alike, the camera's motion removed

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
# the two branches


@dataclass
class SupportCache:
    """What the query branch reads from the supporting branch of one window (`encode_support`)."""

    kv: list[list[tuple[torch.Tensor, torch.Tensor]]]   # [iter][layer] (k, v) of h_s^{l-1}, each (B*W, H, M, D [+ E + 1])
    image_hw: torch.Tensor                               # (B, 2) float32 (h, w)
    window: int                                          # W
    iters: int
    fused: bool = False                                  # CPU kernel fusion in the query branch too
    log_ratio_iters: list[torch.Tensor] = field(default_factory=list)  # [iter] (B, M, W) (outputs=True)
    pos_iters: list[torch.Tensor] = field(default_factory=list)        # [iter] (B, M, W, 2) normalised (outputs=True)
    still: bool = False                                  # batch rows B..2B-1 are the window held still
    flow: torch.Tensor | None = None                     # (B', W, 3, 2) the camera's image motion (motion_bias)

    @property
    def batch(self) -> int:
        """B: the windows of the caller (half the rows of `image_hw` with `still`)."""
        return self.image_hw.shape[0] // (2 if self.still else 1)


def held_still(uv: torch.Tensor) -> torch.Tensor:
    """(B, N, W, 2) -> the same tracks held at their frame-0 position in every frame."""
    return uv[:, :, :1].expand_as(uv)


def with_still(uv: torch.Tensor, *same: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """The batch rows of the window, then those of the window held still: uv (B, ...) held at
    frame 0 (`held_still`), the `same` tensors (visibility, image sizes) repeated -> 2B rows each."""
    return (torch.cat([uv, held_still(uv)]), *(torch.cat([x, x]) for x in same))


def minus_still(lrs: list[torch.Tensor], pos: list[torch.Tensor], b: int) -> tuple[list, list]:
    """Per-iteration outputs of 2B rows -> B: log ratios of the window minus those of the window
    held still; positions of the window."""
    return [x[:b] - x[b:] for x in lrs], [x[:b] for x in pos]


def _not_first(w: int, device) -> torch.Tensor:
    """(W,) 0 for frame 0 (its log ratio to itself stays exactly 0), 1 elsewhere."""
    nf = torch.ones(w, device=device, dtype=torch.float32)
    nf[0] = 0.0
    return nf


class SupportEncoder(nn.Module):
    """The supporting branch: embedding -> L x [temporal attention -> spatial attention] -> heads,
    `iters` refinement iterations. Also the joint encoder of the one-branch ablation."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        c = cfg.hidden
        self.layers = cfg.layers
        self.embed = TrackEmbedding(cfg)
        self.time = nn.ModuleList([Block(c, cfg.heads, cfg.mlp_ratio, False, cfg.dropout) for _ in range(cfg.layers)])
        self.space = nn.ModuleList([Block(c, cfg.heads, cfg.mlp_ratio, False, cfg.dropout, cfg.motion_bias)
                                    for _ in range(cfg.layers)])
        self.heads = Heads(c)

    def forward(self, p: torch.Tensor, vis: torch.Tensor, iters: int, outputs: bool = True,
                tokens: bool = True, extra: torch.Tensor | None = None, fused: bool = False,
                motion: torch.Tensor | None = None,
                ) -> tuple[list[list[torch.Tensor]], list[torch.Tensor], list[torch.Tensor]]:
        """p (B, M, W, 2) normalised positions, vis (B, M, W) float32; extra: added to the
        embedding (broadcast to (B, M, W, C)); motion: the tracks' motion codes (B, M, E), read
        by the spatial attention of a model with `motion_bias`.

        Returns ([iter][layer] the tokens h^{l-1} each layer reads (B, M, W, C), when `tokens`;
        [iter] log ratios (B, M, W) and [iter] positions (B, M, W, 2), when `outputs`). Without
        `outputs` the last iteration stops after the last layer's input, which is all the queries read.
        """
        nf = _not_first(p.shape[2], p.device)
        pre = self.embed.prepare(p, vis)
        lr: torch.Tensor | None = None                                           # (B, M, W) float32
        layer_in: list[list[torch.Tensor]] = []
        lrs: list[torch.Tensor] = []
        pos: list[torch.Tensor] = []
        for it in range(iters):
            tail = outputs or it < iters - 1                                     # anyone reads the heads
            h = self.embed(pre, None if lr is None else lr.detach())             # (B, M, W, C)
            if extra is not None:
                h = h + extra.to(h.dtype)
            seen = []
            for l in range(self.layers):
                if tokens:
                    seen.append(h)                                               # h^{l-1}
                if not tail and l == self.layers - 1:
                    break
                h = spatial(self.space[l], temporal(self.time[l], h, fused), fused, motion)
            layer_in.append(seen)
            if tail:
                dr, dp = self.heads(h, positions=outputs)
                lr = dr.float() * nf if lr is None else lr.detach() + dr.float() * nf
                if outputs:
                    lrs.append(lr)
                    pos.append(p + dp.float())
        return layer_in, lrs, pos


class QueryDecoder(nn.Module):
    """The query branch: embedding -> L x [temporal attention -> cross-attention from the query
    token of frame t to the supporting tokens h_s^{l-1} of frame t] -> heads, every iteration."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        c = cfg.hidden
        self.layers = cfg.layers
        self.motion = cfg.motion_bias
        self.embed = TrackEmbedding(cfg)
        self.time = nn.ModuleList([Block(c, cfg.heads, cfg.mlp_ratio, False, cfg.dropout) for _ in range(cfg.layers)])
        self.cross = nn.ModuleList([Block(c, cfg.heads, cfg.mlp_ratio, True, cfg.dropout, cfg.motion_bias)
                                    for _ in range(cfg.layers)])
        self.heads = Heads(c)

    def context(self, layer_in: list[torch.Tensor], motion: torch.Tensor | None = None,
                ) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """[layer] supporting tokens h_s^{l-1} (B, M, W, C), their motion codes (B, M, E) ->
        [layer] cross keys and values (B*W, H, M, D [+ E + 1]) (`Attention`)."""
        return [frame_context(self.cross[l], hs, motion) for l, hs in enumerate(layer_in)]

    def forward(self, p: torch.Tensor, vis: torch.Tensor, cache: SupportCache, positions: bool = False,
                ) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """p (B, N, W, 2) normalised positions, vis (B, N, W) float32 -> ([iter] log ratios
        (B, N, W), [iter] positions (B, N, W, 2) when `positions`)."""
        nf = _not_first(p.shape[2], p.device)
        pre = self.embed.prepare(p, vis)
        mot = motion_code(p, cache.flow) if self.motion else None                # (B, N, E)
        lr: torch.Tensor | None = None
        lrs: list[torch.Tensor] = []
        pos: list[torch.Tensor] = []
        for it in range(cache.iters):
            h = self.embed(pre, None if lr is None else lr.detach())             # (B, N, W, C)
            for l in range(self.layers):
                h = cross(self.cross[l], temporal(self.time[l], h, cache.fused), cache.kv[it][l], cache.fused, mot)
            dr, dp = self.heads(h, positions=positions)
            lr = dr.float() * nf if lr is None else lr.detach() + dr.float() * nf
            lrs.append(lr)
            if positions:
                pos.append(p + dp.float())
        return lrs, pos


# --------------------------------------------------------------------------------------------
# the model


class SeuratNet(nn.Module):
    def __init__(self, cfg: ModelConfig | None = None):
        super().__init__()
        cfg = cfg or ModelConfig()
        cfg.validate()
        self.cfg = cfg
        self.support = SupportEncoder(cfg)
        if cfg.two_branch:
            self.query = QueryDecoder(cfg)
        else:
            # one encoder over [queries; supports]: a learned type embedding tells them apart
            self.type_embed = nn.Parameter(torch.zeros(2, cfg.hidden))
        self.register_load_state_dict_pre_hook(_upgrade_keys_hook)

    def _iters(self, iters: int | None) -> int:
        iters = self.cfg.iters if iters is None else int(iters)
        if iters < 1:
            raise ValueError("iters must be >= 1")
        return iters

    # -- the cached path (two branches) -------------------------------------------------------
    def _still(self, still: bool | None) -> bool:
        return bool(self.cfg.still_reference if still is None else still)

    def encode_support(self, s_uv: torch.Tensor, s_vis: torch.Tensor, image_hw: torch.Tensor,
                       iters: int | None = None, outputs: bool = False, fused: bool = False,
                       still: bool | None = None) -> SupportCache:
        """The supporting branch of every iteration, once per window: s_uv (B, M, W, 2) px,
        s_vis (B, M, W), image_hw (B, 2) -> `SupportCache`. outputs: also the supporting log
        ratios and positions of every iteration (training); fused: CPU kernel fusion (inference).
        still (default: the config's `still_reference`): the branch also runs on the window held
        still (`held_still`, batch rows B..2B-1) and the outputs are the differences, so a window
        in which nothing moves has no depth change whatever the weights (twice the cost)."""
        if not self.cfg.two_branch:
            raise ValueError("encode_support needs a two-branch model (the one-branch ablation mixes queries and support)")
        check_inputs(s_uv[:, :1], s_vis[:, :1], s_uv, s_vis, image_hw)          # with a one-query dummy
        iters = self._iters(iters)
        still = self._still(still)
        s_uv, s_vis, image_hw = s_uv.float(), s_vis.float(), image_hw.float()
        b = s_uv.shape[0]
        if still:
            s_uv, s_vis, image_hw = with_still(s_uv, s_vis, image_hw)
        ps = normalise_positions(s_uv, image_hw)                                 # (B', M, W, 2)
        flow = camera_flow(ps, s_vis) if self.cfg.motion_bias else None          # (B', W, 3, 2)
        mot = None if flow is None else motion_code(ps, flow)                    # (B', M, E)
        layer_in, lrs, pos = self.support(ps, s_vis, iters, outputs=outputs, fused=fused, motion=mot)
        kv = [self.query.context(seen, mot) for seen in layer_in]
        if still:
            lrs, pos = minus_still(lrs, pos, b)
        return SupportCache(kv, image_hw, s_uv.shape[2], iters, bool(fused), lrs, pos, still, flow)

    def decode_queries(self, cache: SupportCache, q_uv: torch.Tensor, q_vis: torch.Tensor,
                       positions: bool = False) -> dict[str, Any]:
        """The query branch against a window's `SupportCache`: q_uv (B, N, W, 2) px, q_vis (B, N, W).

        Returns {"q_log_ratio": (B, N, W) log ratios to frame 0 of the window, "q_log_ratio_iters":
        [iter] (B, N, W)} and, with `positions`, "q_pos_iters" ([iter] (B, N, W, 2) normalised)
        and "q_uv" (B, N, W, 2) pixels of the last iteration."""
        b, w = cache.batch, cache.window
        if q_uv.dim() != 4 or q_uv.shape[-1] != 2 or q_uv.shape[0] != b or q_uv.shape[2] != w:
            raise ValueError(f"q_uv must be ({b}, N, {w}, 2), got {tuple(q_uv.shape)}")
        n = q_uv.shape[1]
        if tuple(q_vis.shape) != (b, n, w):
            raise ValueError(f"q_vis must be {(b, n, w)}, got {tuple(q_vis.shape)}")
        if not torch.isfinite(q_uv).all():
            raise ValueError("track positions must be finite (fill occluded/unstarted frames first)")
        q_uv, q_vis = q_uv.float(), q_vis.float()
        if cache.still:
            q_uv, q_vis = with_still(q_uv, q_vis)
        pq = normalise_positions(q_uv, cache.image_hw)                           # (B', N, W, 2)
        if n == 0:
            lrs, pos = [q_uv.new_zeros(b, 0, w)] * cache.iters, [pq[:b]] * cache.iters
        else:
            lrs, pos = self.query(pq, q_vis, cache, positions=positions)
            if cache.still:
                lrs, pos = minus_still(lrs, pos, b)
        out: dict[str, Any] = {"q_log_ratio": lrs[-1], "q_log_ratio_iters": lrs}
        if positions:
            out.update(q_pos_iters=pos, q_uv=denormalise_positions(pos[-1], cache.image_hw[:b]))
        return out

    # -- forward ------------------------------------------------------------------------------
    def forward(self, q_uv, q_vis, s_uv, s_vis, image_hw, iters: int | None = None, fused: bool = False,
                still: bool | None = None) -> dict[str, Any]:
        """q_uv (B, N, W, 2) px, q_vis (B, N, W), s_uv (B, M, W, 2), s_vis (B, M, W), image_hw (B, 2).

        Returns log ratios to frame 0 of the window (frame 0 exactly 0) for every iteration and
        the auxiliary positions (pixels) of the last iteration; see docs/design.md. Two branches:
        `decode_queries(encode_support(...), ...)`, every output evaluated. still: as in
        `encode_support` (default: the config's `still_reference`).
        """
        check_inputs(q_uv, q_vis, s_uv, s_vis, image_hw)
        iters = self._iters(iters)
        if not self.cfg.two_branch:
            return self._forward_joint(q_uv, q_vis, s_uv, s_vis, image_hw, iters, fused, self._still(still))
        cache = self.encode_support(s_uv, s_vis, image_hw, iters, outputs=True, fused=fused, still=still)
        q = self.decode_queries(cache, q_uv, q_vis, positions=True)
        return _outputs(q["q_log_ratio_iters"], cache.log_ratio_iters, q["q_pos_iters"], cache.pos_iters,
                        cache.image_hw[:cache.batch])

    def _forward_joint(self, q_uv, q_vis, s_uv, s_vis, image_hw, iters: int, fused: bool,
                       still: bool = False) -> dict[str, Any]:
        """The one-branch ablation: the supporting encoder over [queries; supports] (B, N+M, W, ...)."""
        image_hw = image_hw.float()
        b, n, m = q_uv.shape[0], q_uv.shape[1], s_uv.shape[1]
        uv = torch.cat([q_uv, s_uv], dim=1).float()                                  # (B, N+M, W, 2)
        vis = torch.cat([q_vis, s_vis], dim=1).float()
        hw = image_hw
        if still:
            uv, vis, hw = with_still(uv, vis, image_hw)
        p = normalise_positions(uv, hw)
        types = torch.cat([self.type_embed[0].expand(n, -1), self.type_embed[1].expand(m, -1)])  # (N+M, C)
        mot = motion_code(p, camera_flow(p[:, n:], vis[:, n:])) if self.cfg.motion_bias else None
        _, lrs, pos = self.support(p, vis, iters, tokens=False, extra=types[None, :, None, :], fused=fused,
                                   motion=mot)
        if still:
            lrs, pos = minus_still(lrs, pos, b)
        return _outputs([x[:, :n] for x in lrs], [x[:, n:] for x in lrs], [x[:, :n] for x in pos],
                        [x[:, n:] for x in pos], image_hw)


def _outputs(q_lrs, s_lrs, q_ps, s_ps, image_hw) -> dict[str, Any]:
    return {
        "q_log_ratio": q_lrs[-1],
        "s_log_ratio": s_lrs[-1],
        "q_uv": denormalise_positions(q_ps[-1], image_hw),
        "s_uv": denormalise_positions(s_ps[-1], image_hw),
        "q_log_ratio_iters": q_lrs,
        "s_log_ratio_iters": s_lrs,
        "q_pos_iters": q_ps,          # normalised positions (for the auxiliary loss)
        "s_pos_iters": s_ps,
    }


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


#: state-dict names before the two branches were modules (checkpoints written before; mapped on load)
OLD_KEY_PREFIXES: tuple[tuple[str, str], ...] = (
    ("embed_s.0.", "support.embed.fc1."), ("embed_s.2.", "support.embed.fc2."), ("s_time.", "support.time."),
    ("s_space.", "support.space."), ("s_heads.", "support.heads."),
    ("embed_q.0.", "query.embed.fc1."), ("embed_q.2.", "query.embed.fc2."), ("q_time.", "query.time."),
    ("q_cross.", "query.cross."), ("q_heads.", "query.heads."),
)


def upgrade_key(key: str) -> str:
    """A state-dict key of a checkpoint written before `SupportEncoder` / `QueryDecoder` -> today's."""
    for old, new in OLD_KEY_PREFIXES:
        if key.startswith(old):
            return new + key[len(old):]
    return key


def _upgrade_keys_hook(module, state_dict, prefix, *_args) -> None:  # noqa: ANN001 - torch's hook signature
    """`load_state_dict` pre-hook: old key names (shipped weights, resumable checkpoints) load too."""
    for k in [k for k in state_dict if k.startswith(prefix)]:
        new = prefix + upgrade_key(k[len(prefix):])
        if new != k:
            state_dict[new] = state_dict.pop(k)


# --------------------------------------------------------------------------------------------
# checkpoints


def build_model(cfg: ModelConfig) -> SeuratNet:
    return SeuratNet(cfg)


def load_model(path: str | Path | None = None, device: str = "cpu") -> tuple[SeuratNet, ModelConfig]:
    """Load a checkpoint written by `seurat train` (or the shipped weights when path is None).

    The file holds only tensors and plain python types: {"model": state_dict, "config": dict, ...};
    it is read with `torch.load(weights_only=True)`. State dicts with the key names of earlier
    versions (`embed_s.0.weight`, `q_cross.1.attn.kv.bias`, ...) load too (`upgrade_key`), and
    tensors stored in bfloat16 (`model/ablations/motion/`) load into the float32 parameters. The
    model is returned in eval mode. FileNotFoundError when the file is missing; `CheckpointError`
    (a SeuratError and a ValueError) when it cannot be loaded.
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
