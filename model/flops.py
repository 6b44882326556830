"""Matmul FLOPs of one window of `SeuratNet`, analytic (from the `ModelConfig`) and counted by
`torch.utils.flop_counter.FlopCounterMode`; they agree exactly (test/test_perf.py).

Beside the modules it counts (`seurat_ros.model.network`, `network_blocks`, `network_features`):
a change to the architecture changes this formula in the same commit. Elementwise work (norms,
GELU, softmax, Fourier features, the log-ratio column of the embedding) is not counted, as in
`FlopCounterMode`.

Shapes: B = 1, N queries, M supporting tracks, W frames, C hidden channels; paths:
  "forward"  `SeuratNet.forward` on all N queries at once (every output: the supporting branch's
             last layer and heads, the position heads);
  "fast"     what `WindowPredictor(fast=True)` runs: `encode_support` (its last layer and heads
             skipped in the last iteration, no position heads) + `decode_queries` (no position head).
Both compute the embedding's position part once per window (`TrackEmbedding.prepare`) and the
cross-attention keys/values of the supporting tokens once per layer and iteration.
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # pragma: no cover
    from seurat_ros.model.network import ModelConfig

PATHS = ("forward", "fast")


def linear_flops(tokens: int, fan_in: int, fan_out: int) -> int:
    return 2 * tokens * fan_in * fan_out


def block_flops(cfg: "ModelConfig", seqs: int, lq: int, lk: int | None = None, kv: bool = True,
                extra: int = 0) -> dict[str, int]:
    """Matmul FLOPs of one transformer block on `seqs` sequences of lq tokens (self-attention when
    lk is None; else cross-attention to lk context tokens; kv=False: context keys/values given);
    extra: channels over all heads that QK^T and AV carry beside the C of the tokens (the
    motion-similarity term's, `network_blocks.Attention`)."""
    c = cfg.hidden
    hid = int(c * cfg.mlp_ratio)
    tq = seqs * lq
    lk_ = lq if lk is None else lk
    lin = linear_flops(tq, c, c) * 2                                      # q, proj
    if kv:
        lin += linear_flops(seqs * lk_, c, 2 * c)                         # k, v
    mlp = linear_flops(tq, c, hid) + linear_flops(tq, hid, c)
    attn = 2 * (2 * seqs * lq * lk_ * (c + extra))                        # QK^T and AV over all heads
    return {"linear": lin + mlp, "attention": attn}


def window_flops(cfg: "ModelConfig", n: int, m: int, w: int, iters: int | None = None,
                 path: str = "forward") -> dict[str, int]:
    """Analytic matmul FLOPs of one window (B = 1) by branch and component (module docstring)."""
    if path not in PATHS:
        raise ValueError(f"path {path!r} is not one of {PATHS}")
    it = cfg.iters if iters is None else int(iters)
    c, L = cfg.hidden, cfg.layers
    motion = cfg.heads * (2 * w + 1) if cfg.motion_bias else 0          # spatial and cross attention
    out: dict[str, int] = {}

    def add(key: str, v: int) -> None:
        out[key] = out.get(key, 0) + int(v)

    def blocks(prefix: str, seqs_t: int, seqs_s: int, len_t: int, len_s: int, kind: str) -> None:
        """One layer: temporal attention (seqs_t sequences of len_t) then `kind` over len_s tokens."""
        for part, v in block_flops(cfg, seqs_t, len_t).items():
            add(f"{prefix}/temporal_{part}", v)
        lk, kv = (m, False) if kind == "cross" else (None, True)
        for part, v in block_flops(cfg, seqs_s, len_s, lk=lk, kv=kv, extra=motion).items():
            add(f"{prefix}/{kind}_{part}", v)

    # `TrackEmbedding`: fc1 without the log-ratio column once per window, fc2 every iteration
    emb_once = lambda tok: linear_flops(tok, cfg.in_features - 1, c)  # noqa: E731
    emb_iter = lambda tok: linear_flops(tok, c, c)  # noqa: E731
    heads = lambda tok, positions: linear_flops(tok, c, 1) + (linear_flops(tok, c, 2) if positions else 0)  # noqa: E731
    if not cfg.two_branch:                       # one encoder over N + M tokens, every output
        k = n + m
        add("joint/embed", emb_once(k * w))
        for _ in range(it):
            add("joint/embed", emb_iter(k * w))
            for _l in range(L):
                blocks("joint", k, w, w, k, "spatial")
            add("joint/heads", heads(k * w, True))
        return out
    outputs = path == "forward"
    add("support/embed", emb_once(m * w))
    if n > 0:
        add("query/embed", emb_once(n * w))
    for i in range(it):
        tail = outputs or i < it - 1             # the supporting branch's last layer and heads
        add("support/embed", emb_iter(m * w))
        for l in range(L):
            add("support/cross_kv", linear_flops(m * w, c, 2 * c))        # keys/values of h_s^{l-1}
            if tail or l < L - 1:
                blocks("support", m, w, w, m, "spatial")
        if tail:
            add("support/heads", heads(m * w, outputs))
        if n == 0:
            continue
        add("query/embed", emb_iter(n * w))
        for _l in range(L):
            blocks("query", n, w, w, n, "cross")
        add("query/heads", heads(n * w, outputs))
    return out


def _window(n: int, m: int, w: int, size: float, seed: int) -> tuple[Any, ...]:
    """Random-walk tracks of one window (B = 1) as tensors: q_uv, q_vis, s_uv, s_vis, image_hw."""
    import torch

    g = torch.Generator().manual_seed(seed)

    def tracks(k: int) -> tuple[Any, Any]:
        uv = torch.rand(1, k, 1, 2, generator=g) * size + torch.cumsum(torch.randn(1, k, w, 2, generator=g), dim=2)
        return uv.clamp(0, size - 1), torch.rand(1, k, w, generator=g) > 0.1

    return (*tracks(n), *tracks(m), torch.tensor([[size, size]]))


def counted_flops(net: Any, n: int, m: int, w: int, iters: int | None = None, path: str = "forward") -> int:
    """Matmul FLOPs of one window counted by `torch.utils.flop_counter.FlopCounterMode` (the CPU
    flash-attention kernel registered with the same formula as the CUDA ones, the fused oneDNN
    linears of the fast path with a linear's)."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode, sdpa_flop_count

    if path not in PATHS:
        raise ValueError(f"path {path!r} is not one of {PATHS}")
    qu, qv, su, sv, hw = _window(n, m, w, 256.0, seed=7)

    def cpu_flash(query_shape, key_shape, value_shape, *_a, out_shape=None, **_kw) -> int:  # noqa: ANN001
        return sdpa_flop_count(query_shape, key_shape, value_shape)

    def linear_pointwise(input_shape, second, third, *rest, out_shape=None, **_kw) -> int:  # noqa: ANN001
        # (input, weight, bias, attr, scalars, algorithm), or .binary (input, other, weight, bias, attr)
        weight = third if rest and not isinstance(rest[0], str) else second
        return 2 * math.prod(input_shape[:-1]) * weight[0] * weight[1]

    mapping = {torch.ops.aten._scaled_dot_product_flash_attention_for_cpu: cpu_flash}
    if hasattr(torch.ops.mkldnn, "_linear_pointwise"):
        mapping[torch.ops.mkldnn._linear_pointwise] = linear_pointwise
    with torch.inference_mode(), FlopCounterMode(display=False, custom_mapping=mapping) as fc:
        if path == "fast":
            net.decode_queries(net.encode_support(su, sv, hw, iters, fused=True), qu, qv)
        else:
            net(qu, qv, su, sv, hw, iters=iters)
    return int(fc.get_total_flops())
