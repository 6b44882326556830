"""`seurat perf` smoke tests (no timed assertions) and the fast inference path's equivalence.

- the harness on a tiny model completes and writes valid JSON with every section asked for;
- the analytic FLOP count (`seurat_ros.model.flops`) equals FlopCounterMode's for both inference paths;
- `WindowPredictor`'s fast path gives the same log ratios as its plain forward.
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from seurat_ros.model import flops
from seurat_ros.model.network import ModelConfig, SeuratNet
from seurat_ros.model.lifting.predictor import WindowPredictor
from seurat_ros import perf
from seurat_ros.cli import main
from seurat_ros.errors import SeuratError

torch.set_num_threads(1)


def _net(cfg: ModelConfig, seed: int = 0) -> SeuratNet:
    torch.manual_seed(seed)
    net = SeuratNet(cfg).eval()
    for m in net.modules():  # the heads start at zero: randomise them so outputs are non-trivial
        if isinstance(m, torch.nn.Linear) and m.out_features <= 2:
            torch.nn.init.normal_(m.weight, std=0.3)
            torch.nn.init.normal_(m.bias, std=0.1)
    return net


def test_still_camera_window_is_the_background_references_most_expensive() -> None:
    """`seurat perf`'s still-camera rows: a window that passes the still-camera gate and whose
    queries all move by themselves, so every query is decoded, with the still supports and the
    occluded queries held still."""
    from seurat_ros.model.lifting.predictor import background_queries, still_background
    from seurat_ros.perf.core import still_camera_window

    q_uv, q_vis, s_uv, s_vis = still_camera_window(200, 256, 8, 256, 256)
    assert still_background(s_uv, s_vis, 256, 256) is not None
    assert not background_queries(q_uv, q_vis, s_uv, s_vis, None)[0].any()
    assert (~q_vis.all(axis=1)).mean() > 0.3


@pytest.mark.parametrize("bf16", [False, True])
@pytest.mark.parametrize("layers,iters", [(1, 1), (2, 3)])
def test_fast_predictor_equals_shipped(bf16: bool, layers: int, iters: int) -> None:
    net = _net(ModelConfig(hidden=32, layers=layers, heads=4, iters=iters))
    q_uv, q_vis, s_uv, s_vis = perf.synthetic_window(70, 40, 8, 96, 128, seed=3)
    ref = WindowPredictor(net, bf16=bf16, chunk=1000, fast=False).predict(q_uv, q_vis, s_uv, s_vis, 96, 128)
    fast = WindowPredictor(net, bf16=bf16, chunk=23).predict(q_uv, q_vis, s_uv, s_vis, 96, 128)
    assert np.abs(ref[:, 1:]).max() > 1e-3                          # not a trivial output
    tol = 5e-2 if bf16 else 1e-5
    np.testing.assert_allclose(fast, ref, atol=tol, rtol=0)
    # the queries' results do not depend on the chunking
    again = WindowPredictor(net, bf16=bf16, chunk=70).predict(q_uv, q_vis, s_uv, s_vis, 96, 128)
    np.testing.assert_allclose(fast, again, atol=tol, rtol=0)


@pytest.mark.parametrize("disp_freqs,pos_freqs", [(8, 4), (3, 5)])
def test_grouped_features_are_track_features_reordered(disp_freqs: int, pos_freqs: int) -> None:
    from seurat_ros.model.network import feature_order, grouped_features, normalise_positions, track_features

    cfg = ModelConfig(hidden=32, layers=1, heads=2, disp_freqs=disp_freqs, pos_freqs=pos_freqs)
    q_uv, q_vis, _s, _sv = perf.synthetic_window(13, 4, 8, 96, 128, seed=5)
    p = normalise_positions(torch.from_numpy(q_uv)[None], torch.tensor([[96.0, 128.0]]))
    vis = torch.from_numpy(q_vis)[None].float()
    vis[0, 3, 2:5] = 0.0                                              # some occluded frames
    ref = track_features(p, vis, torch.zeros(p.shape[:-1]), cfg)[..., :-1]
    order = feature_order(cfg)
    assert sorted(order) == list(range(cfg.in_features - 1))           # a permutation of every column
    torch.testing.assert_close(grouped_features(p, vis, cfg), ref[..., order], atol=0, rtol=0)


def test_fused_linears_change_nothing(monkeypatch) -> None:
    import seurat_ros.model.network_blocks as nb

    if nb._LINEAR_POINTWISE is None or not torch.backends.mkldnn.is_available():
        pytest.skip("this torch build has no oneDNN linear post-ops")
    net = _net(ModelConfig(hidden=32, layers=2, heads=2, iters=2))
    win = perf.synthetic_window(40, 30, 8, 64, 80, seed=2)
    x = torch.zeros(3, 4)
    with torch.no_grad():
        assert nb.fusable(x) and not nb.fusable(x.double())
        with torch.autocast("cpu", torch.bfloat16):
            assert not nb.fusable(x)                                  # autocast keeps the plain modules
    assert not nb.fusable(x)                                          # autograd keeps the plain modules
    pred = WindowPredictor(net, chunk=1000)
    assert pred.fused and not WindowPredictor(net, fast=False).fused
    calls = []
    real = nb._LINEAR_POINTWISE
    monkeypatch.setattr(nb, "_LINEAR_POINTWISE", type("Counted", (), {
        "__call__": lambda self, *a: calls.append("gelu") or real(*a),
        "binary": lambda self, *a: calls.append("add") or real.binary(*a)})())
    fused = pred.predict(*win, 64, 80)
    assert "gelu" in calls and "add" in calls                         # the fused kernels ran
    n_calls = len(calls)
    WindowPredictor(net, chunk=1000, fast=False).predict(*win, 64, 80)
    assert len(calls) == n_calls                                      # the plain forward is not fused
    monkeypatch.setattr(nb, "_LINEAR_POINTWISE", None)
    plain = WindowPredictor(net, chunk=1000).predict(*win, 64, 80)
    np.testing.assert_allclose(fused, plain, atol=1e-6, rtol=0)


def test_fast_path_matches_forward_tensors() -> None:
    net = _net(ModelConfig(hidden=32, layers=2, heads=2, iters=2))
    q_uv, q_vis, s_uv, s_vis = (torch.from_numpy(a)[None] for a in perf.synthetic_window(9, 30, 6, 64, 80))
    hw = torch.tensor([[64.0, 80.0]])
    with torch.inference_mode():
        ref = net(q_uv, q_vis, s_uv, s_vis, hw)["q_log_ratio"]
        got = net.decode_queries(net.encode_support(s_uv, s_vis, hw, fused=True), q_uv, q_vis)["q_log_ratio"]
    torch.testing.assert_close(got, ref, atol=1e-5, rtol=0)
    with pytest.raises(ValueError):
        net.decode_queries(net.encode_support(s_uv, s_vis, hw), q_uv[:, :, :5], q_vis[:, :, :5])


def test_pure_bf16_close_to_float32() -> None:
    net = _net(ModelConfig(hidden=32, layers=2, heads=4, iters=2))
    q_uv, q_vis, s_uv, s_vis = perf.synthetic_window(50, 40, 8, 96, 128, seed=4)
    ref = WindowPredictor(net, fast=False).predict(q_uv, q_vis, s_uv, s_vis, 96, 128)
    pure = WindowPredictor(net, pure_bf16=True)
    got = pure.predict(q_uv, q_vis, s_uv, s_vis, 96, 128)
    assert next(pure.net.parameters()).dtype == torch.bfloat16
    assert next(net.parameters()).dtype == torch.float32              # the caller's model is untouched
    assert got.dtype == np.float32 and np.all(got[:, 0] == 0)
    np.testing.assert_allclose(got, ref, atol=0.1 * max(1.0, np.abs(ref).max()), rtol=0)
    assert not np.allclose(got, 0)


def test_one_branch_model_falls_back() -> None:
    net = _net(ModelConfig(hidden=32, layers=1, heads=2, iters=1, two_branch=False))
    q_uv, q_vis, s_uv, s_vis = perf.synthetic_window(5, 12, 8, 64, 64)
    ref = WindowPredictor(net, fast=False).predict(q_uv, q_vis, s_uv, s_vis, 64, 64)
    got = WindowPredictor(net).predict(q_uv, q_vis, s_uv, s_vis, 64, 64)
    np.testing.assert_allclose(got, ref, atol=1e-5, rtol=0)


@pytest.mark.parametrize("path", ["forward", "fast"])
@pytest.mark.parametrize("two_branch,motion", [(True, False), (False, False), (True, True), (False, True)])
def test_analytic_flops_equal_flop_counter(path: str, two_branch: bool, motion: bool) -> None:
    cfg = ModelConfig(hidden=32, layers=2, heads=4, iters=2, mlp_ratio=1.5, two_branch=two_branch, motion_bias=motion)
    if path == "fast" and not two_branch:
        pytest.skip("the fast path needs two branches")
    net = _net(cfg)
    # M > 16 so the cross/spatial attention goes through SDPA, W = 8 through the batched matmul
    analytic = sum(flops.window_flops(cfg, 20, 36, 8, path=path).values())
    assert analytic == flops.counted_flops(net, 20, 36, 8, None, path)
    # no queries: the supporting branch (and its cross keys/values) alone
    assert sum(flops.window_flops(cfg, 0, 36, 8, path=path).values()) == flops.counted_flops(net, 0, 36, 8, None, path)
    assert sum(flops.window_flops(cfg, 5, 12, 6, 3, path).values()) == flops.counted_flops(net, 5, 12, 6, 3, path)


def test_fast_path_does_less_work() -> None:
    cfg = ModelConfig(hidden=64, layers=2, heads=4, iters=3)
    fwd = sum(flops.window_flops(cfg, 100, 64, 8, path="forward").values())
    fast = sum(flops.window_flops(cfg, 100, 64, 8, path="fast").values())
    assert 0 < fast < fwd
    assert perf.window_flops is flops.window_flops                   # perf counts with the network's formula


def test_fit_linear_recovers_a_line() -> None:
    n = [1, 10, 100, 1000]
    fixed, per = perf.fit_linear(n, [5.0 + 0.02 * x for x in n])
    assert math.isclose(fixed, 5.0, rel_tol=1e-9) and math.isclose(per, 0.02, rel_tol=1e-9)
    assert perf.fit_linear([3], [2.0]) == (2.0, 0.0)


def test_targets_pass_and_fail() -> None:
    res = {"latency": {"rows": [{"predictor": "fast", "dtype": "bfloat16", "queries": 1000, "median_ms": 100.0},
                                {"predictor": "fast", "dtype": "bfloat16", "queries": 10000, "median_ms": 2000.0}]}}
    got = {t.name.split(" (")[0]: t.passed for t in perf.targets(res)}
    assert got["window latency, 1000 queries"] is True
    assert got["window latency, 10000 queries"] is False
    assert any(v is None for v in got.values())                   # not measured: neither PASS nor FAIL


def test_targets_name_the_node_default_configuration() -> None:
    from seurat_ros.model.lifting.predictor import resolve_precision

    kind, dtype = perf.default_variant()
    assert (kind, dtype) == (("fast_pure", "bfloat16") if resolve_precision("auto") == "bf16_weights"
                             else ("fast", "float32"))
    res = {"machine": {"node_default": {"predictor": "fast", "dtype": "float32"}},
           "latency": {"rows": [{"predictor": "fast", "dtype": "float32", "queries": 1000, "median_ms": 400.0},
                                {"predictor": "fast_pure", "dtype": "bfloat16", "queries": 1000, "median_ms": 90.0}]},
           "flops": {"efficiency": [{"predictor": "fast", "dtype": "float32", "fraction_of_matmul": 0.4},
                                    {"predictor": "fast_pure", "dtype": "bfloat16", "fraction_of_matmul": 0.1}]}}
    got = {t.name: t.passed for t in perf.targets(res)}
    node = {k: v for k, v in got.items() if k.startswith("node default")}
    assert len(node) == 2
    res["latency"]["paper_grid_rows"] = [{"predictor": "fast", "dtype": "float32", "queries": 1000, "support": 576,
                                          "median_ms": 120.0}]
    got = {t.name: t.passed for t in perf.targets(res)}
    assert got["node default at the paper's 24^2 grid: window latency, 1000 queries (median ms)"] is True
    assert [v for k, v in node.items() if "latency" in k] == [False]  # the default's own 400 ms, not the best 90
    assert [v for k, v in node.items() if "ceiling" in k] == [True]


def test_options_are_checked() -> None:
    with pytest.raises(SeuratError, match="queries"):
        perf.PerfOptions(queries=(0,)).validate()
    with pytest.raises(SeuratError, match="sections"):
        perf.PerfOptions(sections=("nope",)).validate()
    with pytest.raises(SeuratError, match="fast_pure"):
        perf.PerfOptions(predictors=("fast_pure",), dtypes=("float32",)).validate()
    with pytest.raises(SeuratError, match="mem-first"):
        perf.PerfOptions(mem_frames=10, mem_first=10).validate()


@pytest.mark.slow
def test_cli_tiny_run_writes_json(tmp_path, capsys) -> None:
    ckpt = tmp_path / "tiny.pt"
    cfg = ModelConfig(hidden=32, layers=1, heads=2, iters=2)
    torch.save({"model": _net(cfg).state_dict(), "config": cfg.to_dict()}, ckpt)
    out = tmp_path / "perf.json"
    rc = main(["perf", "--quick", "--sections", "latency,flops,speedups,memory", "--queries", "1,20", "--repeats", "2",
               "--warmup", "0", "--threads", "1", "--grid", "4", "--matmul-size", "64", "--mem-frames", "30",
               "--mem-first", "10", "--checkpoint", str(ckpt), "--json", str(out), "--no-progress"])
    text = capsys.readouterr().out
    assert rc == 0, text
    res = json.loads(out.read_text())
    assert res["errors"] == {}
    rows = res["latency"]["rows"]
    assert {(r["predictor"], r["dtype"], r["queries"]) for r in rows} == {
        (p, d, n) for p in ("shipped", "fast") for d in ("float32", "bfloat16") for n in (1, 20)} | {
        ("fast_pure", "bfloat16", n) for n in (1, 20)}
    assert all(r["median_ms"] > 0 and r["n"] == 2 and r["support"] == 16 for r in rows)
    # the node's default configuration again at the paper's 24 x 24 grid, with its own targets
    paper = res["latency"]["paper_grid_rows"]
    assert [(r["predictor"], r["dtype"], r["queries"], r["support"]) for r in paper] == [
        (*perf.default_variant(), n, 576) for n in (1, 20)]
    assert "the node's default configuration at the paper's 24^2 grid" in text
    assert res["flops"]["paths"]["fast"]["relative_difference"] == 0
    sp = res["speedups"]["rows"]
    assert len(sp) == 7 and sp[0]["speedup_vs_baseline"] == 1.0
    assert sp[2]["max_abs_diff_vs_baseline"] < 1e-4                 # support once: the same numbers
    assert res["memory"]["frames"] == 30 and res["memory"]["rss_first_mb"] > 0
    assert len(res["targets"]) >= 5 and ("PASS" in text or "FAIL" in text)
    assert res["machine"]["load_average_start"]


def test_cli_bad_input(tmp_path, capsys) -> None:
    assert main(["perf", "--queries", "0", "--json", str(tmp_path / "x.json")]) == 1
    assert "error" in capsys.readouterr().err
    assert main(["perf", "--checkpoint", str(tmp_path / "missing.pt"), "--sections", "latency",
                 "--json", str(tmp_path / "y.json"), "--no-progress"]) == 1
    assert not (tmp_path / "y.json").exists() or json.loads((tmp_path / "y.json").read_text())["errors"]


def test_round_robin_interleaves_and_counts() -> None:
    calls: list[str] = []
    fns = {"a": lambda: calls.append("a"), "b": lambda: calls.append("b")}
    ts = perf.time_round_robin(fns, {"a": 3, "b": 1}, warmup=1)
    assert calls == ["a", "b", "a", "b", "a", "a"]            # warm-up round, then one call of each per round
    assert [len(ts["a"]), len(ts["b"])] == [3, 1] and all(t >= 0 for t in ts["a"] + ts["b"])


def test_round_robin_settles_each_fn_before_timing_it() -> None:
    calls: list[str] = []
    fns = {"a": lambda: calls.append("a"), "b": lambda: calls.append("b")}
    ts = perf.time_round_robin(fns, 2, warmup=0, settle=1)
    # every timed call follows an untimed call of the same fn, not a call of the other one
    assert calls == ["a", "a", "b", "b", "a", "a", "b", "b"]
    assert [len(ts["a"]), len(ts["b"])] == [2, 2]
