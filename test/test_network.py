"""SeuratNet: shapes, frame-0 zero, query independence, invariances, bf16, checkpoints."""
from __future__ import annotations

import dataclasses

import pytest
import torch

from seurat_ros.model.network import PRESETS, ModelConfig, SeuratNet, load_model

torch.set_num_threads(1)


def _net(two_branch: bool = True, seed: int = 0) -> SeuratNet:
    torch.manual_seed(seed)
    net = SeuratNet(ModelConfig(hidden=32, layers=2, heads=4, iters=3, two_branch=two_branch)).eval()
    # the heads start at zero (a residual refinement); randomise them so outputs are non-trivial
    for m in net.modules():
        if isinstance(m, torch.nn.Linear) and m.out_features <= 2:
            torch.nn.init.normal_(m.weight, std=0.3)
            torch.nn.init.normal_(m.bias, std=0.1)
    return net


def _inputs(b=2, n=5, m=16, w=8, hw=(96.0, 128.0), seed=1):
    g = torch.Generator().manual_seed(seed)
    h, wd = hw
    base = torch.rand(b, n + m, 1, 2, generator=g) * torch.tensor([wd, h])
    uv = base + torch.cumsum(torch.randn(b, n + m, w, 2, generator=g), dim=2)   # (B, N+M, W, 2)
    vis = torch.rand(b, n + m, w, generator=g) > 0.2
    image_hw = torch.tensor([[h, wd]]).repeat(b, 1)
    return uv[:, :n], vis[:, :n], uv[:, n:], vis[:, n:], image_hw


def test_shapes_and_frame0_zero():
    net = _net()
    q_uv, q_vis, s_uv, s_vis, hw = _inputs()
    with torch.no_grad():
        out = net(q_uv, q_vis, s_uv, s_vis, hw)
    assert out["q_log_ratio"].shape == (2, 5, 8)
    assert out["s_log_ratio"].shape == (2, 16, 8)
    assert out["q_uv"].shape == (2, 5, 8, 2) and out["s_uv"].shape == (2, 16, 8, 2)
    assert len(out["q_log_ratio_iters"]) == 3 and len(out["s_log_ratio_iters"]) == 3
    assert torch.all(out["q_log_ratio"][..., 0] == 0) and torch.all(out["s_log_ratio"][..., 0] == 0)
    assert out["q_log_ratio"][..., 1:].abs().max() > 1e-3          # not a trivial output
    assert out["q_log_ratio"].dtype == torch.float32


def test_queries_are_independent():
    net = _net()
    q_uv, q_vis, s_uv, s_vis, hw = _inputs(b=1, n=6)
    with torch.no_grad():
        full = net(q_uv, q_vis, s_uv, s_vis, hw)["q_log_ratio"]
        sub = net(q_uv[:, 2:4], q_vis[:, 2:4], s_uv, s_vis, hw)["q_log_ratio"]
        one = net(q_uv[:, 3:4], q_vis[:, 3:4], s_uv, s_vis, hw)["q_log_ratio"]
        # other queries replaced by different ones
        q2 = q_uv.clone()
        q2[:, 0] += 17.0
        changed = net(q2, q_vis, s_uv, s_vis, hw)["q_log_ratio"]
    torch.testing.assert_close(sub, full[:, 2:4], atol=1e-5, rtol=0)
    torch.testing.assert_close(one, full[:, 3:4], atol=1e-5, rtol=0)
    torch.testing.assert_close(changed[:, 1:], full[:, 1:], atol=1e-5, rtol=0)
    assert (changed[:, 0] - full[:, 0]).abs().max() > 1e-4        # a query does depend on itself


def test_supports_do_matter():
    net = _net()
    q_uv, q_vis, s_uv, s_vis, hw = _inputs(b=1)
    with torch.no_grad():
        a = net(q_uv, q_vis, s_uv, s_vis, hw)["q_log_ratio"]
        b = net(q_uv, q_vis, s_uv * 0.9, s_vis, hw)["q_log_ratio"]
    assert (a - b).abs().max() > 1e-4


def test_one_branch_ablation_mixes_queries():
    net = _net(two_branch=False)
    q_uv, q_vis, s_uv, s_vis, hw = _inputs(b=1, n=6)
    with torch.no_grad():
        out = net(q_uv, q_vis, s_uv, s_vis, hw)
        sub = net(q_uv[:, :1], q_vis[:, :1], s_uv, s_vis, hw)["q_log_ratio"]
    assert out["q_log_ratio"].shape == (1, 6, 8) and out["s_log_ratio"].shape == (1, 16, 8)
    assert torch.all(out["q_log_ratio"][..., 0] == 0)
    assert (sub - out["q_log_ratio"][:, :1]).abs().max() > 1e-6   # one encoder: queries interact


def test_invariant_to_window_start_in_time():
    """The network sees no absolute frame number: the same motion cut from a different start
    of a longer sequence gives the same prediction."""
    net = _net()
    q_uv, q_vis, s_uv, s_vis, hw = _inputs(b=1, w=8)
    pad = lambda x, k: torch.cat([x[:, :, :1].repeat_interleave(k, 2), x], dim=2)  # noqa: E731
    long_q, long_qv, long_s, long_sv = pad(q_uv, 5), pad(q_vis, 5), pad(s_uv, 5), pad(s_vis, 5)
    with torch.no_grad():
        a = net(q_uv, q_vis, s_uv, s_vis, hw)["q_log_ratio"]
        b = net(long_q[:, :, 5:], long_qv[:, :, 5:], long_s[:, :, 5:], long_sv[:, :, 5:], hw)["q_log_ratio"]
    torch.testing.assert_close(a, b, atol=1e-6, rtol=0)


def test_invariant_to_image_scale():
    """Scaling the image and the positions with it (pixel-edge coordinates) leaves ratios unchanged."""
    net = _net()
    q_uv, q_vis, s_uv, s_vis, hw = _inputs(b=1)
    sc = 2.5
    f = lambda uv: (uv + 0.5) * sc - 0.5  # noqa: E731
    with torch.no_grad():
        a = net(q_uv, q_vis, s_uv, s_vis, hw)
        b = net(f(q_uv), q_vis, f(s_uv), s_vis, hw * sc)
    torch.testing.assert_close(a["q_log_ratio"], b["q_log_ratio"], atol=1e-4, rtol=0)
    torch.testing.assert_close(f(a["q_uv"]), b["q_uv"], atol=0.05, rtol=1e-4)


def test_bf16_autocast_runs_and_is_close():
    net = _net()
    q_uv, q_vis, s_uv, s_vis, hw = _inputs(b=1)
    with torch.no_grad():
        ref = net(q_uv, q_vis, s_uv, s_vis, hw)["q_log_ratio"]
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = net(q_uv, q_vis, s_uv, s_vis, hw)["q_log_ratio"]
    assert out.dtype == torch.float32 and torch.isfinite(out).all()
    assert (out - ref).abs().max() < 0.05 * ref.abs().max() + 1e-3


def test_full_size_constructible_and_config_roundtrip():
    full = PRESETS["full"]
    assert (full.layers, full.hidden, full.heads) == (2, 384, 8)
    net = SeuratNet(full)
    assert sum(p.numel() for p in net.parameters()) > 5_000_000
    assert ModelConfig.from_dict(full.to_dict()) == full
    with pytest.raises(ValueError):
        ModelConfig.from_dict({**full.to_dict(), "bogus": 1})
    with pytest.raises(ValueError):
        SeuratNet(dataclasses.replace(full, heads=7))


def test_bad_inputs_raise_clear_errors():
    net = _net()
    q_uv, q_vis, s_uv, s_vis, hw = _inputs(b=1)
    with pytest.raises(ValueError, match="q_uv"):
        net(q_uv[..., 0], q_vis, s_uv, s_vis, hw)
    with pytest.raises(ValueError, match="q_vis"):
        net(q_uv, q_vis[:, :, :3], s_uv, s_vis, hw)
    bad = q_uv.clone()
    bad[0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="finite"):
        net(bad, q_vis, s_uv, s_vis, hw)
    with pytest.raises(ValueError, match="supporting"):
        net(q_uv, q_vis, s_uv[:, :0], s_vis[:, :0], hw)


def test_load_model_roundtrip(tmp_path):
    net = _net()
    path = tmp_path / "m.pt"
    torch.save({"model": net.state_dict(), "config": net.cfg.to_dict()}, path)
    net2, cfg = load_model(path)
    assert cfg == net.cfg and not net2.training
    q_uv, q_vis, s_uv, s_vis, hw = _inputs(b=1)
    with torch.no_grad():
        torch.testing.assert_close(net(q_uv, q_vis, s_uv, s_vis, hw)["q_log_ratio"],
                                   net2(q_uv, q_vis, s_uv, s_vis, hw)["q_log_ratio"])
    with pytest.raises(FileNotFoundError):
        load_model(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError):
        load_model(tmp_path / "junk.pt")


# ----------------------------------------------------------------------------------------
# one computation for training and inference, checked against the network before it was one
# (test/data/network_reference.pt: test/data/make_network_reference.py run at commit 76f78c7,
# when forward, the fast path and its fused kernels were separate implementations)

REPO = __import__("pathlib").Path(__file__).resolve().parents[1]
REFERENCE = REPO / "test" / "data" / "network_reference.pt"


def _reference():
    return torch.load(REFERENCE, weights_only=True)


@pytest.mark.parametrize("name,rel", [("shipped", "model/weights/seurat.pt"),
                                      ("one_branch", "model/ablations/one_branch/seurat.pt")])
def test_forward_outputs_equal_the_reference(name, rel):
    fx = _reference()
    net, _cfg = load_model(REPO / rel)
    hw = torch.tensor([[float(fx["height"]), float(fx["width"])]])
    cases = {"": (fx["q_uv"][None], fx["q_vis"][None], fx["s_uv"][None], fx["s_vis"][None], hw),
             "tiny/": (fx["t_q_uv"], fx["t_q_vis"], fx["t_s_uv"], fx["t_s_vis"], hw.repeat(2, 1))}  # N, M <= 16
    for tag, args in cases.items():
        with torch.no_grad():
            out = net(*args)
        for k in ("q_log_ratio", "s_log_ratio", "q_log_ratio_iters", "s_log_ratio_iters", "q_pos_iters", "s_pos_iters"):
            got = torch.stack(out[k]) if k.endswith("_iters") else out[k]
            torch.testing.assert_close(got, fx[f"{name}/forward/{tag}{k}"], atol=1e-6, rtol=0, msg=f"{tag}{k}")
        for k in ("q_uv", "s_uv"):  # pixels: 1e-6 of the normalised positions
            torch.testing.assert_close(out[k], fx[f"{name}/forward/{tag}{k}"], atol=1e-6 * 128, rtol=0)


def test_forward_is_encode_support_then_decode_queries():
    net = _net()
    q_uv, q_vis, s_uv, s_vis, hw = _inputs(b=2, n=7, m=20)
    with torch.no_grad():
        out = net(q_uv, q_vis, s_uv, s_vis, hw)
        cache = net.encode_support(s_uv, s_vis, hw, outputs=True)
        q = net.decode_queries(cache, q_uv, q_vis, positions=True)
        part = net.decode_queries(cache, q_uv[:, 2:5], q_vis[:, 2:5])             # a chunk of the queries
        lean = net.encode_support(s_uv, s_vis, hw)                                # inference: no support outputs
        q_lean = net.decode_queries(lean, q_uv, q_vis)
    assert torch.equal(out["q_log_ratio"], q["q_log_ratio"]) and torch.equal(out["q_uv"], q["q_uv"])
    assert torch.equal(out["s_log_ratio"], cache.log_ratio_iters[-1])
    assert len(cache.kv) == 3 and len(cache.kv[0]) == 2 and cache.kv[0][0][0].shape == (2 * 8, 4, 20, 8)
    # float32 matmuls of other batch shapes round differently on some CPUs (1.3e-6 on an AMD EPYC)
    torch.testing.assert_close(part["q_log_ratio"], out["q_log_ratio"][:, 2:5], atol=1e-5, rtol=0)
    assert lean.log_ratio_iters == [] and "q_pos_iters" not in q_lean
    torch.testing.assert_close(q_lean["q_log_ratio"], out["q_log_ratio"], atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="two-branch"):
        _net(two_branch=False).encode_support(s_uv, s_vis, hw)


def test_training_gradients_reach_every_parameter():
    net = _net().train()
    q_uv, q_vis, s_uv, s_vis, hw = _inputs(b=2, n=4, m=18)
    out = net(q_uv, q_vis, s_uv, s_vis, hw)
    loss = sum(x.square().mean() for k in ("q_log_ratio_iters", "s_log_ratio_iters", "q_pos_iters", "s_pos_iters")
               for x in out[k])
    loss.backward()
    missing = [n for n, p in net.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert missing == []


def old_key_names(state: dict) -> dict:
    """A state dict under the key names of before `SupportEncoder` / `QueryDecoder` (the inverse of `upgrade_key`)."""
    from seurat_ros.model.network import OLD_KEY_PREFIXES

    def down(k: str) -> str:
        for old, new in OLD_KEY_PREFIXES:
            if k.startswith(new):
                return old + k[len(new):]
        return k

    return {down(k): v for k, v in state.items()}


def test_weights_stored_in_bfloat16_load_as_float32():
    """An ablation stored in bfloat16 (half the bytes in git) loads into float32 parameters holding
    exactly the stored values, and its motion terms hold the alpha it was trained with."""
    from seurat_ros.model.network_blocks import MOTION_GAIN

    path = REPO / "model/ablations/motion/seurat.pt"
    ck = torch.load(path, weights_only=True)
    assert {v.dtype for v in ck["model"].values() if v.is_floating_point()} == {torch.bfloat16}
    net, cfg = load_model(path)
    assert cfg.motion_bias
    state = net.state_dict()
    assert all(v.dtype == torch.float32 and torch.equal(v, ck["model"][k].float())
               for k, v in state.items() if v.is_floating_point())
    alphas = torch.cat([v for k, v in state.items() if k.endswith(".attn.motion")]) * MOTION_GAIN
    assert alphas.numel() == 2 * cfg.layers and torch.allclose(alphas, torch.full_like(alphas, 0.1), atol=1e-3)


@pytest.mark.parametrize("rel", ["model/ablations/room_world/seurat.pt", "model/weights/seurat.pt",
                                 "model/checkpoints/varied/last.pt"])
def test_checkpoints_with_the_old_key_names_load(rel, tmp_path):
    from seurat_ros.model.network import upgrade_key

    ck = torch.load(REPO / rel, weights_only=True)
    if "embed_s.0.weight" not in ck["model"]:          # written today: store it as the older code did
        ck = {**ck, "model": old_key_names(ck["model"])}
        torch.save(ck, tmp_path / "old.pt")
        rel = tmp_path / "old.pt"
    assert "embed_s.0.weight" in ck["model"]                                     # written before the modules
    net, cfg = load_model(REPO / rel)
    new = net.state_dict()
    assert sorted(upgrade_key(k) for k in ck["model"]) == sorted(new)
    assert all(torch.equal(new[upgrade_key(k)], v) for k, v in ck["model"].items())
    # the parameters keep their order (the optimiser state of a resumed run is matched by position)
    assert [k for k, _ in net.named_parameters()] == [upgrade_key(k) for k in ck["model"]]
    fresh = SeuratNet(cfg)
    fresh.load_state_dict(ck["model"])                                           # the pre-hook, strict
    fresh.load_state_dict(new)                                                   # and today's names


# ------------------------------------------------------------------ the held-still reference

def _still_pair(two_branch: bool = True):
    net = _net(two_branch=two_branch)
    still = SeuratNet(dataclasses.replace(net.cfg, still_reference=True)).eval()
    still.load_state_dict(net.state_dict())
    return net, still


@pytest.mark.parametrize("two_branch", [True, False])
def test_still_reference_is_the_output_minus_that_of_the_window_held_still(two_branch):
    from seurat_ros.model.network import held_still

    net, still = _still_pair(two_branch)
    q_uv, q_vis, s_uv, s_vis, hw = _inputs(b=2, n=6, m=18)
    with torch.no_grad():
        out = still(q_uv, q_vis, s_uv, s_vis, hw)
        a = net(q_uv, q_vis, s_uv, s_vis, hw)
        b = net(held_still(q_uv), q_vis, held_still(s_uv), s_vis, hw)
        plain = net(q_uv, q_vis, s_uv, s_vis, hw, still=False)
        forced = net(q_uv, q_vis, s_uv, s_vis, hw, still=True)
    for k in ("q_log_ratio", "s_log_ratio"):
        torch.testing.assert_close(out[k], a[k] - b[k], atol=1e-6, rtol=0)
        torch.testing.assert_close(forced[k], out[k], atol=0, rtol=0)
        assert (b[k][..., 1:].abs().max() > 1e-3)              # the held-still answer is not zero by itself
    torch.testing.assert_close(out["q_uv"], a["q_uv"], atol=1e-5, rtol=0)   # positions: the window's own
    assert torch.equal(plain["q_log_ratio"], a["q_log_ratio"])
    assert out["q_log_ratio"].shape == (2, 6, 8) and len(out["q_log_ratio_iters"]) == 3


@pytest.mark.parametrize("two_branch", [True, False])
def test_still_reference_gives_no_depth_change_where_nothing_moves(two_branch):
    from seurat_ros.model.network import held_still

    _, still = _still_pair(two_branch)
    q_uv, q_vis, s_uv, s_vis, hw = _inputs(b=2, n=6, m=18)
    with torch.no_grad():
        out = still(held_still(q_uv), q_vis, held_still(s_uv), s_vis, hw)
    assert torch.equal(out["q_log_ratio"], torch.zeros_like(out["q_log_ratio"]))
    assert torch.equal(out["s_log_ratio"], torch.zeros_like(out["s_log_ratio"]))


def test_still_reference_keeps_queries_independent_and_the_cached_path_equal():
    _, still = _still_pair()
    q_uv, q_vis, s_uv, s_vis, hw = _inputs(b=2, n=7, m=20)
    with torch.no_grad():
        full = still(q_uv, q_vis, s_uv, s_vis, hw)
        cache = still.encode_support(s_uv, s_vis, hw, fused=True)
        part = still.decode_queries(cache, q_uv[:, 2:5], q_vis[:, 2:5])
        one = still(q_uv[:, 3:4], q_vis[:, 3:4], s_uv, s_vis, hw)
    assert cache.still and cache.batch == 2
    torch.testing.assert_close(part["q_log_ratio"], full["q_log_ratio"][:, 2:5], atol=1e-5, rtol=0)
    torch.testing.assert_close(one["q_log_ratio"], full["q_log_ratio"][:, 3:4], atol=1e-5, rtol=0)


def test_still_reference_trains_and_fine_tunes_from_a_plain_checkpoint(tmp_path):
    from seurat_ros.model.run_files import init_weights

    net, still = _still_pair()
    q_uv, q_vis, s_uv, s_vis, hw = _inputs(b=2, n=4, m=18)
    still.train()
    out = still(q_uv, q_vis, s_uv, s_vis, hw)
    sum(x.abs().mean() for x in out["q_log_ratio_iters"] + out["s_log_ratio_iters"]).backward()
    assert all(p.grad is not None for n, p in still.named_parameters() if not n.startswith("support.heads")
               and "pos" not in n)
    # a checkpoint trained without the reference starts a run with it (same weights), and back
    cfg = {k: v for k, v in net.cfg.to_dict().items() if k != "still_reference"}   # an older config: no such key
    torch.save({"model": net.state_dict(), "config": cfg}, tmp_path / "plain.pt")
    fresh = SeuratNet(still.cfg)
    init_weights(fresh, tmp_path / "plain.pt", still.cfg)
    assert all(torch.equal(a, b) for a, b in zip(fresh.state_dict().values(), net.state_dict().values()))
    other = dataclasses.replace(still.cfg, hidden=64, heads=4)
    with pytest.raises(ValueError, match="another architecture"):
        init_weights(SeuratNet(other), tmp_path / "plain.pt", other)


@pytest.mark.parametrize("two_branch", [True, False])
def test_grow_adds_identity_layers_that_keep_the_output_and_train(tmp_path, two_branch):
    from seurat_ros.model.run_files import init_weights

    net = _net(two_branch=two_branch)
    torch.save({"model": net.state_dict(), "config": net.cfg.to_dict()}, tmp_path / "two.pt")
    deeper = dataclasses.replace(net.cfg, layers=3)
    grown = SeuratNet(deeper).eval()
    added = init_weights(grown, tmp_path / "two.pt", deeper, grow=True)
    want = (["support.time.2", "support.space.2", "query.time.2", "query.cross.2"] if two_branch
            else ["support.time.2", "support.space.2"])
    assert added == want
    q_uv, q_vis, s_uv, s_vis, hw = _inputs()
    with torch.no_grad():
        a, b = net(q_uv, q_vis, s_uv, s_vis, hw), grown(q_uv, q_vis, s_uv, s_vis, hw)
    for k in ("q_log_ratio", "s_log_ratio", "q_uv", "s_uv"):
        if k in a:
            torch.testing.assert_close(b[k], a[k], atol=1e-6, rtol=0)
    # the added layers learn: their zeroed output projections get gradients
    grown.train()
    out = grown(q_uv, q_vis, s_uv, s_vis, hw)
    (out["q_log_ratio"].square().mean() + out["s_log_ratio"].square().mean()).backward()
    assert grown.support.space[2].mlp.fc2.weight.grad.abs().sum() > 0
    # without --grow, or from a deeper checkpoint, the architectures differ
    with pytest.raises(ValueError, match="another architecture"):
        init_weights(SeuratNet(deeper), tmp_path / "two.pt", deeper)
    torch.save({"model": grown.state_dict(), "config": deeper.to_dict()}, tmp_path / "three.pt")
    with pytest.raises(ValueError, match="more than"):
        init_weights(SeuratNet(net.cfg), tmp_path / "three.pt", net.cfg, grow=True)


def _motion_pair(alpha: float = 0.3) -> tuple[SeuratNet, SeuratNet]:
    """A model and the same weights with the motion-similarity term, its scalars set to `alpha`."""
    net = _net()
    mot = SeuratNet(dataclasses.replace(net.cfg, motion_bias=True)).eval()
    missing, unexpected = mot.load_state_dict(net.state_dict(), strict=False)
    assert unexpected == [] and sorted(missing) == sorted(
        [f"support.space.{l}.attn.motion" for l in range(2)] + [f"query.cross.{l}.attn.motion" for l in range(2)])
    with torch.no_grad():
        for n, p in mot.named_parameters():
            if n.endswith(".attn.motion"):
                p.fill_(alpha)
    return net, mot


def test_motion_term_is_the_similarity_of_the_tracks_motion():
    from seurat_ros.model.network_blocks import MOTION_GAIN, Attention

    torch.manual_seed(3)
    att = Attention(32, heads=4, motion=True)
    with torch.no_grad():
        att.motion.copy_(torch.tensor([0.0, 0.01, 0.05, -0.02]))
    x, ctx = torch.randn(3, 5, 32), torch.randn(3, 40, 32)                      # 40 keys: the fused kernel
    uq, uk = torch.randn(3, 5, 16), torch.randn(3, 40, 16)
    with torch.no_grad():
        got = att.core(x, *att.keys_values(ctx, uk), motion=uq)
        got_short = att.core(x, *att.keys_values(ctx[:, :8], uk[:, :8]), motion=uq)   # the short-sequence path
        q = att.q(x).view(3, 5, 4, 8).transpose(1, 2)                             # (S, H, Lq, D)
        k, v = att.kv(ctx).view(3, 40, 2, 4, 8).permute(2, 0, 3, 1, 4)

        def explicit(n: int) -> torch.Tensor:
            dist = (uq[:, :, None] - uk[:, None, :n]).square().sum(-1)[:, None]     # (S, 1, Lq, n)
            logit = q @ k[:, :, :n].transpose(-1, -2) / 8 ** 0.5 - MOTION_GAIN * att.motion[None, :, None, None] * dist
            return (logit.softmax(-1) @ v[:, :, :n]).transpose(1, 2).reshape(3, 5, 32)

        torch.testing.assert_close(got, explicit(40), atol=1e-5, rtol=0)
        torch.testing.assert_close(got_short, explicit(8), atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="motion codes"):
        att.core(x, *att.keys_values(ctx, uk))


def test_motion_term_starts_at_zero_keeps_queries_independent_and_the_cached_path_equal():
    net, mot = _motion_pair(alpha=0.0)
    q_uv, q_vis, s_uv, s_vis, hw = _inputs(b=2, n=7, m=20)
    with torch.no_grad():
        base = net(q_uv, q_vis, s_uv, s_vis, hw)
        zero = mot(q_uv, q_vis, s_uv, s_vis, hw)
    torch.testing.assert_close(zero["q_log_ratio"], base["q_log_ratio"], atol=1e-5, rtol=0)
    torch.testing.assert_close(zero["s_log_ratio"], base["s_log_ratio"], atol=1e-5, rtol=0)
    _, mot = _motion_pair(alpha=0.3)
    with torch.no_grad():
        full = mot(q_uv, q_vis, s_uv, s_vis, hw)
        cache = mot.encode_support(s_uv, s_vis, hw, fused=True)
        part = mot.decode_queries(cache, q_uv[:, 2:5], q_vis[:, 2:5])
        one = mot(q_uv[:, 3:4], q_vis[:, 3:4], s_uv, s_vis, hw)
    assert (full["q_log_ratio"] - base["q_log_ratio"]).abs().max() > 1e-3        # the term does something
    torch.testing.assert_close(part["q_log_ratio"], full["q_log_ratio"][:, 2:5], atol=1e-5, rtol=0)
    torch.testing.assert_close(one["q_log_ratio"], full["q_log_ratio"][:, 3:4], atol=1e-5, rtol=0)


def test_motion_term_favours_supports_that_move_like_the_query():
    # queries held still; half the supports still, half moving: with a large alpha the queries
    # read the still half alone
    from seurat_ros.model.network_blocks import cross
    from seurat_ros.model.network_features import motion_code, normalise_positions

    _, mot = _motion_pair(alpha=5.0)
    q_uv, q_vis, s_uv, s_vis, hw = _inputs(b=1, n=3, m=20)
    q_uv = q_uv[:, :, :1].expand_as(q_uv).clone()
    s_uv[:, :10] = s_uv[:, :10, :1].expand(-1, -1, 8, -1)
    s_uv[:, 10:] += torch.linspace(0, 40, 8)[:, None]                            # move 40 px in the window
    s_vis[:] = True
    with torch.no_grad():
        k, v = mot.encode_support(s_uv, s_vis, hw).kv[0][0]                     # (W, H, M, D + 2W + 1)
        pq = normalise_positions(q_uv, hw)
        h = torch.randn(1, 3, 8, 32)
        every = cross(mot.query.cross[0], h, (k, v), motion=motion_code(pq))
        still = cross(mot.query.cross[0], h, (k[:, :, :10], v[:, :, :10]), motion=motion_code(pq))
        moving = cross(mot.query.cross[0], h, (k[:, :, 10:], v[:, :, 10:]), motion=motion_code(pq))
    assert k.shape == v.shape == (8, 4, 20, 8 + 17)
    torch.testing.assert_close(every, still, atol=1e-4, rtol=0)
    assert (every - moving).abs().max() > 1e-2


def test_motion_term_fine_tunes_from_a_checkpoint_without_it(tmp_path):
    from seurat_ros.model.run_files import init_weights

    net, mot = _motion_pair()
    cfg = {k: v for k, v in net.cfg.to_dict().items() if k != "motion_bias"}      # an older config: no such key
    torch.save({"model": net.state_dict(), "config": cfg}, tmp_path / "plain.pt")
    fresh = SeuratNet(mot.cfg)
    init_weights(fresh, tmp_path / "plain.pt", mot.cfg)
    state = fresh.state_dict()
    assert all(torch.equal(state[k], v) for k, v in net.state_dict().items())
    assert all(torch.equal(state[k], torch.zeros(4)) for k in state if k.endswith(".attn.motion"))
    torch.save({"model": mot.state_dict(), "config": mot.cfg.to_dict()}, tmp_path / "mot.pt")
    with pytest.raises(ValueError, match="another architecture"):        # not back: the terms would be lost
        init_weights(SeuratNet(net.cfg), tmp_path / "mot.pt", net.cfg)
    fresh.train()
    q_uv, q_vis, s_uv, s_vis, hw = _inputs(b=2, n=4, m=18)
    out = fresh(q_uv, q_vis, s_uv, s_vis, hw)
    sum(x.abs().mean() for x in out["q_log_ratio_iters"] + out["s_log_ratio_iters"]).backward()
    grads = {n: p.grad for n, p in fresh.named_parameters() if n.endswith(".attn.motion")}
    assert all(g is not None and g.abs().sum() > 0 for g in grads.values())    # they learn from 0



def _camera_window(frac_moving: float, camera: float, m: int = 256, w: int = 8, seed: int = 0):
    """Tracks of one window (1, M, W, 2) in normalised coordinates: a camera that rotates, zooms and
    shifts with strength `camera` (0: still), and the first frac_moving of the tracks also moving
    by themselves. Returns positions and the true affine maps (1, W, 3, 2)."""
    g = torch.Generator().manual_seed(seed)
    p0 = torch.rand(1, m, 2, generator=g) - 0.5
    a = torch.zeros(1, w, 3, 2)
    for t in range(w):
        th, s = torch.tensor(0.01 * t * camera), 1 + 0.02 * t * camera
        a[0, t, :2] = s * torch.stack([torch.stack([th.cos(), th.sin()]), torch.stack([-th.sin(), th.cos()])])
        a[0, t, 2] = torch.tensor([0.005, -0.003]) * t * camera
    x0 = torch.cat([p0, torch.ones(1, m, 1)], dim=-1)
    p = (x0[:, None] @ a).transpose(1, 2).clone()                                   # (1, M, W, 2)
    k = int(frac_moving * m)
    p[:, :k] += torch.linspace(0, 0.05, w)[:, None] * torch.tensor([1.0, 0.3])       # their own motion
    return p + 0.002 * torch.randn(p.shape, generator=g), a, k


@pytest.mark.parametrize("frac,camera", [(0.0, 1.0), (0.2, 0.0), (0.2, 3.0), (0.57, 0.0)])
def test_camera_flow_finds_the_camera_beside_things_that_move(frac, camera):
    from seurat_ros.model.network_features import camera_flow, motion_code

    p, a, k = _camera_window(frac, camera)
    vis = torch.ones(p.shape[:3])
    flow = camera_flow(p, vis)
    assert flow.shape == (1, 8, 3, 2)
    assert (flow - a).abs().max() < 0.01                                            # a still camera stays still
    u = motion_code(p, flow).norm(dim=-1)[0]                                        # (M,)
    if k:
        assert u[:k].mean() > 2.5 * u[k:].mean()                                    # movers stand out
    # tracks hidden in a frame do not count there; a frame without any keeps the identity
    vis[:, :, 5] = 0
    flow = camera_flow(p, vis)
    torch.testing.assert_close(flow[0, 5], torch.eye(3, 2), atol=1e-4, rtol=0)
    assert (flow[0, 4] - a[0, 4]).abs().max() < 0.01


def test_motion_strength_is_set_for_every_term():
    from seurat_ros.model.network_blocks import MOTION_GAIN, set_motion_strength

    net, mot = _motion_pair(alpha=0.0)
    set_motion_strength(mot, 0.2)
    terms = {n: p for n, p in mot.named_parameters() if n.endswith(".attn.motion")}
    assert len(terms) == 4 and all(torch.allclose(p * MOTION_GAIN, torch.full((4,), 0.2)) for p in terms.values())
    with pytest.raises(ValueError, match="no motion-similarity terms"):
        set_motion_strength(net, 0.2)
