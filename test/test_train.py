"""Training data windows, the loss, the training loop (resume, checkpoints) and DDP on gloo."""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _toy_scenes import toy_scene  # noqa: E402

from seurat_ros.model.data import DataConfig, collate, fill_occluded, make_window  # noqa: E402
from seurat_ros.model.network import ModelConfig, SeuratNet, load_model  # noqa: E402
from seurat_ros.model.losses import window_loss  # noqa: E402
from seurat_ros.model.run_files import load_checkpoint  # noqa: E402
from seurat_ros.model.train import TrainConfig, make_optim, train, train_step  # noqa: E402

torch.set_num_threads(1)
TINY = ModelConfig(hidden=32, layers=1, heads=2, iters=2, window=8)
DCFG = DataConfig(window=8, num_frames=16, num_queries=16, grid=6, pool=2, refresh=4)


def test_fill_occluded_last_visible_and_first_before_start():
    uv = np.array([[[1, 1]], [[2, 2]], [[3, 3]], [[4, 4]], [[5, 5]]], np.float32)   # (T=5, K=1, 2)
    vis = np.array([[False], [True], [False], [True], [False]])
    out = fill_occluded(uv, vis)
    np.testing.assert_array_equal(out[:, 0, 0], [2, 2, 2, 4, 4])
    uv[2, 0] = np.nan                                           # NaN where occluded is fine
    np.testing.assert_array_equal(fill_occluded(uv, vis)[:, 0, 0], [2, 2, 2, 4, 4])
    never = fill_occluded(np.full((3, 1, 2), np.nan, np.float32), np.zeros((3, 1), bool))
    assert np.isfinite(never).all()


def test_window_targets_match_true_depth():
    sc = toy_scene(3)
    rng = np.random.default_rng(0)
    s = 5
    w = make_window(sc, s, DCFG, rng, use_tracker=False)
    assert w["q_uv"].shape == (16, 8, 2) and w["s_uv"].shape == (36, 8, 2)
    assert torch.isfinite(w["q_uv"]).all() and torch.isfinite(w["s_uv"]).all()
    assert w["s_vis"][:, 0].all()                                # supports chosen visible at frame 0
    # each query target (relative to its reference frame) equals the true log depth ratio
    qd = torch.from_numpy(sc.query_depth[s:s + 8].T.copy())     # (all N, W)
    for i in range(16):
        ref = int(w["q_ref"][i])
        m = w["q_mask"][i]
        assert not m[:ref].any() and m[ref]
        rel = w["q_lr"][i] - w["q_lr"][i, ref]
        # find the scene track: the one whose log-depth differences match
        cand = torch.log(qd / qd[:, ref:ref + 1])
        err = (cand[:, m] - rel[m]).abs().max(dim=1).values.min()
        assert err < 1e-4
    assert w["s_lr"][:, 0].abs().max() == 0


def test_late_starting_query_is_scored_from_its_first_frame():
    sc = toy_scene(4)
    sc.query_first[:] = 7                                        # all queries start at frame 7
    for t in range(7):
        sc.query_gt.vis[t] = False
        sc.query.vis[t] = False
    w = make_window(sc, 4, DCFG, np.random.default_rng(1), use_tracker=False)
    assert torch.all(w["q_ref"] == 3)
    assert not w["q_vis"][:, :3].any() and not w["q_mask"][:, :3].any()
    # before the first frame the input position is the first visible position
    torch.testing.assert_close(w["q_uv"][:, 0], w["q_uv"][:, 3], atol=3.0, rtol=0)


@pytest.mark.slow
def test_loss_decreases_on_a_fixed_batch():
    torch.manual_seed(0)
    sc = toy_scene(5)
    rng = np.random.default_rng(2)
    batch = collate([make_window(sc, s, DCFG, rng, use_tracker=False) for s in (0, 4, 8)])
    net = SeuratNet(TINY)
    cfg = TrainConfig(steps=40, warmup=4, lr=2e-3)
    opt, sched = make_optim(net, cfg)
    first = window_loss(net(batch["q_uv"], batch["q_vis"], batch["s_uv"], batch["s_vis"], batch["image_hw"]), batch, cfg)[1]
    for _ in range(40):
        parts = train_step(net, opt, sched, batch, cfg)
    assert parts["loss"] < 0.7 * first["loss"], (first, parts)
    assert parts["lr"] == pytest.approx(0.0)                    # linear decay reaches 0 at the last step


def test_held_still_loss_teaches_no_depth_change_where_nothing_moves():
    from seurat_ros.model.losses import still_loss
    from seurat_ros.model.network import held_still

    torch.manual_seed(0)
    sc = toy_scene(5)
    rng = np.random.default_rng(2)
    batch = collate([make_window(sc, s, DCFG, rng, use_tracker=False) for s in (0, 4, 8)])
    still = {**batch, "q_uv": held_still(batch["q_uv"]), "s_uv": held_still(batch["s_uv"])}
    net = SeuratNet(TINY)
    with torch.no_grad():   # the heads start at zero: give the untrained net a bias where nothing moves
        for p in net.parameters():
            p.add_(torch.randn_like(p) * 0.05)

    def held_loss() -> float:
        with torch.no_grad():
            out = net(still["q_uv"], still["q_vis"], still["s_uv"], still["s_vis"], still["image_hw"])
        return float(still_loss(out, still, 0.8))

    cfg = TrainConfig(steps=30, warmup=2, lr=2e-3, still_weight=1.0)
    opt, sched = make_optim(net, cfg)
    first = held_loss()
    for _ in range(30):
        parts = train_step(net, opt, sched, batch, cfg)
    assert "loss_still" in parts and parts["loss"] >= parts["loss_still"]
    assert held_loss() < 0.5 * first, (first, held_loss())
    assert "loss_still" not in train_step(net, opt, sched, batch, TrainConfig(steps=30))


def test_accel_loss_sees_jitter_not_offsets_or_trends():
    from seurat_ros.model.losses import accel_l1

    t = torch.arange(12, dtype=torch.float32)
    tgt = 0.01 * t ** 2                                   # a depth change with its own acceleration
    mask = torch.ones(12, dtype=torch.bool)
    smooth = tgt + 0.3 - 0.02 * t                         # wrong level and wrong rate: no acceleration error
    assert float(accel_l1(smooth, tgt, mask)[0]) == pytest.approx(0.0, abs=1e-5)
    jitter = tgt + 0.05 * (-1.0) ** t                     # per-frame flicker of +-0.05: |a| = 0.2 per triple
    s, n = accel_l1(jitter, tgt, mask)
    assert int(n) == 10 and float(s / n) == pytest.approx(0.2, rel=1e-5)
    mask[5] = False                                       # a hole removes the three triples through frame 5
    assert int(accel_l1(jitter, tgt, mask)[1]) == 7


def test_accel_weight_smooths_the_predicted_ratios():
    from seurat_ros.model.losses import accel_l1

    torch.manual_seed(0)
    sc = toy_scene(5)
    rng = np.random.default_rng(2)
    batch = collate([make_window(sc, s, DCFG, rng, use_tracker=False) for s in (0, 4, 8)])

    def accel_after(weight: float) -> float:
        torch.manual_seed(1)
        net = SeuratNet(TINY)
        cfg = TrainConfig(steps=30, warmup=2, lr=2e-3, accel_weight=weight)
        opt, sched = make_optim(net, cfg)
        for _ in range(30):
            parts = train_step(net, opt, sched, batch, cfg)
        assert ("loss_accel" in parts) == (weight > 0)
        with torch.no_grad():
            q = net(batch["q_uv"], batch["q_vis"], batch["s_uv"], batch["s_vis"], batch["image_hw"])["q_log_ratio"]
        s, n = accel_l1(q, batch["q_lr"], batch["q_mask"])
        return float(s / n)

    a0, a20 = accel_after(0.0), accel_after(20.0)                  # 1.5e-3 and 2.8e-4 when written
    assert a20 < 0.8 * a0, (a0, a20)


def _toy_make(seed: int):
    return toy_scene(int(seed), num_frames=16, num_queries=32, num_support=300)


@pytest.mark.slow
def test_train_resume_checkpoints(tmp_path):
    tc = TrainConfig(steps=6, batch=2, warmup=2, log_every=2, ckpt_every=3, val_every=3, val_scenes=2,
                     val_per_scene=1, keep_steps=[3], threads=1, bf16=True)
    seeds = np.arange(10, 20)
    vseeds = np.arange(100, 102)
    out = tmp_path / "run"
    # a first job stops at step 3 (as if interrupted), the second resumes it to step 6
    s1 = train(out, TINY, DCFG, TrainConfig(**{**tc.to_dict(), "steps": 3}), make_scene=_toy_make,
               train_seeds=seeds, val_seeds=vseeds, progress=False)
    assert s1["step"] == 3
    ck = load_checkpoint(out / "last.pt")                       # weights_only=True
    assert ck["step"] == 3 and "optim" in ck and "rng" in ck and ck["ema"]["updates"] == 3
    s2 = train(out, TINY, DCFG, tc, resume=True, make_scene=_toy_make, train_seeds=seeds,
               val_seeds=vseeds, progress=False)
    assert s2["step"] == 6
    rows = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    steps = [r["step"] for r in rows if r["kind"] == "train"]
    assert steps == [2, 3, 4, 6]                                # resumed at 3, not from 0
    vals = [r for r in rows if r["kind"] == "val"]
    assert any(r["step"] == 6 for r in vals)
    assert all(0 < r["val_q_median"] < 10 and math.isfinite(r["val_q_l1"]) for r in vals)
    assert (out / "curve.png").stat().st_size > 1000
    assert (out / "step_3.pt").exists() and (out / "best.pt").exists()
    net, cfg = load_model(out / "best.pt")
    assert cfg == TINY
    ck6 = load_checkpoint(out / "last.pt")
    assert ck6["step"] == 6 and ck6["ema"]["updates"] == 6       # the average resumed too
    # what is shipped (best.pt) is the averaged model, not the raw weights
    best = load_checkpoint(out / "best.pt")
    k = "support.heads.ratio.weight"
    assert not torch.equal(best["model"][k], ck6["model"][k]) or best["step"] != 6
    from seurat_ros.model.run_files import export_weights

    cfg_exp = export_weights(out, tmp_path / "weights")
    card = (tmp_path / "weights" / "MODEL_CARD.md").read_text()
    assert card.count("| ") > 5 and "| median window (queries) |" in card
    assert json.loads((tmp_path / "weights" / "config.json").read_text())["step"] == cfg_exp["step"]
    net2, _ = load_model(tmp_path / "weights" / "seurat.pt")
    assert "optim" not in torch.load(tmp_path / "weights" / "seurat.pt", weights_only=True)
    # exporting the resumable last.pt ships its weight average too, not the raw weights
    export_weights(out, tmp_path / "last", which="last.pt")
    shipped = torch.load(tmp_path / "last" / "seurat.pt", weights_only=True)["model"]
    assert torch.equal(shipped[k], ck6["ema"]["model"][k]) and not torch.equal(shipped[k], ck6["model"][k])
    assert "`last.pt`, its weight average" in (tmp_path / "last" / "MODEL_CARD.md").read_text()


DDP_SCRIPT = textwrap.dedent("""
    import sys, json, os
    sys.path.insert(0, {testdir!r})
    import numpy as np, torch
    from _toy_scenes import toy_scene
    from seurat_ros.model.data import DataConfig
    from seurat_ros.model.network import ModelConfig
    from seurat_ros.model.run_files import load_checkpoint
    from seurat_ros.model.train import TrainConfig, train
    def make(seed):
        return toy_scene(int(seed), num_frames=16, num_queries=32, num_support=300)
    cfg = ModelConfig(hidden=32, layers=1, heads=2, iters=2, window=8)
    d = DataConfig(window=8, num_frames=16, num_queries=16, grid=6, pool=2, refresh=4)
    t = TrainConfig(steps=4, batch=1, warmup=1, log_every=2, ckpt_every=4, val_every=0, threads=1)
    out = {out!r}
    s = train(out, cfg, d, t, make_scene=make, train_seeds=np.arange(20), val_seeds=np.arange(2), progress=False)
    import torch.distributed as dist
    with open(os.path.join(out, "rank%d.json" % dist.get_rank()), "w") as f:
        json.dump({{"rank": dist.get_rank(), "world": dist.get_world_size(), "step": s["step"],
                   "checksum": s["param_checksum"]}}, f)
    dist.destroy_process_group()
""")


@pytest.mark.slow
def test_ddp_two_processes_gloo(tmp_path):
    script = tmp_path / "ddp.py"
    out = tmp_path / "ddp_run"
    script.write_text(DDP_SCRIPT.format(testdir=str(Path(__file__).resolve().parent), out=str(out)))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    r = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
                        "--master_port", str(29500 + os.getpid() % 1000), str(script)],
                       capture_output=True, text=True, timeout=180, env=env,
                       cwd=str(Path(__file__).resolve().parents[1]))
    assert r.returncode == 0, r.stderr[-3000:]
    rows = [json.loads((out / f"rank{k}.json").read_text()) for k in (0, 1)]
    assert sorted(x["rank"] for x in rows) == [0, 1]
    assert all(x["world"] == 2 and x["step"] == 4 for x in rows)
    assert rows[0]["checksum"] == rows[1]["checksum"]           # gradients were all-reduced
    ck = load_checkpoint(out / "last.pt")
    assert ck["step"] == 4 and json.loads((out / "config.json").read_text())["world"] == 2


def test_time_budget_schedule_decays_to_zero_and_resumes():
    from seurat_ros.model.train import Schedule

    p = torch.nn.Parameter(torch.zeros(1))
    opt = torch.optim.SGD([p], lr=1.0)
    sch = Schedule(opt, warmup=2, steps=1000, budget_s=10.0)
    lrs = []
    while not sch.done():
        sch.step(1.0)                                            # one "second" per step
        lrs.append(opt.param_groups[0]["lr"])
    assert len(lrs) == 10 and lrs[-1] == 0.0                     # ended by time, not by steps
    assert lrs[1] == 1.0 and all(a >= b for a, b in zip(lrs[1:], lrs[2:]))
    st = sch.state_dict()
    sch2 = Schedule(torch.optim.SGD([p], lr=1.0), warmup=2, steps=1000, budget_s=10.0)
    sch2.load_state_dict(st)
    assert sch2.done() and sch2.step_count == 10


def test_time_budget_ends_a_run_still_in_warm_up():
    """A budget shorter than the warm-up still ends the run on time (slow whole-sequence runs)."""
    from seurat_ros.model.train import Schedule

    p = torch.nn.Parameter(torch.zeros(1))
    sch = Schedule(torch.optim.SGD([p], lr=1.0), warmup=1000, steps=5000, budget_s=10.0)
    n = 0
    while not sch.done():
        sch.step(seconds=1.0)
        n += 1
    assert n == 10 and sch.step_count < sch.warmup


def test_reverse_scene_plays_backwards_and_keeps_windows_valid():
    import numpy as np

    from seurat_ros.model.data import DataConfig, make_window, reverse_scene
    from seurat_ros.model.synth import SceneConfig, make_scene

    sc = make_scene(3, SceneConfig(render=False, num_frames=16, num_queries=32))
    rv = reverse_scene(sc)
    assert np.array_equal(rv.query_depth, sc.query_depth[::-1])
    assert np.array_equal(rv.support.uv[0], sc.support.uv[-1], equal_nan=True)
    vis = np.asarray(rv.query_gt.vis)
    has = vis.any(0)
    assert np.all(vis[rv.query_first[has], np.flatnonzero(has)])                 # first visible frame
    assert reverse_scene(rv).query_depth.tolist() == sc.query_depth.tolist()    # an involution on depth
    w = make_window(rv, 4, DataConfig(window=8, num_frames=16, num_queries=16, grid=8), np.random.default_rng(0))
    ok = w["q_mask"].numpy()
    lr = w["q_lr"].numpy()
    assert ok.any() and np.isfinite(lr).all()


@pytest.mark.slow
def test_init_starts_a_fresh_run_from_given_weights(tmp_path):
    """--init: the weights of another run (other iteration count allowed), a fresh schedule from
    step 0; another architecture is a clear error."""
    from dataclasses import replace

    tc = TrainConfig(steps=2, batch=1, warmup=1, log_every=1, ckpt_every=2, val_every=0, threads=1, ema=0.0)
    seeds = np.arange(10, 20)
    src = tmp_path / "src"
    train(src, TINY, DCFG, tc, make_scene=_toy_make, train_seeds=seeds, val_seeds=seeds[:1], progress=False)
    src_w = load_checkpoint(src / "last.pt")["model"]
    more_iters = replace(TINY, iters=TINY.iters + 1)
    out = tmp_path / "ft"
    s = train(out, more_iters, DCFG, TrainConfig(**{**tc.to_dict(), "steps": 1}), make_scene=_toy_make,
              train_seeds=seeds, val_seeds=seeds[:1], progress=False, init=src / "last.pt")
    assert s["step"] == 1
    rows = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows if r["kind"] == "train"] == [1]
    got = load_checkpoint(out / "last.pt")["model"]
    # one small step away from the source weights, far from a fresh initialisation
    fresh = SeuratNet(more_iters).state_dict()
    k = "support.embed.fc1.weight"
    assert (got[k] - src_w[k]).abs().max() < 0.5 * (fresh[k] - src_w[k]).abs().max()
    with pytest.raises(ValueError, match="another architecture"):
        train(tmp_path / "bad", replace(TINY, hidden=TINY.hidden * 2), DCFG, tc, make_scene=_toy_make,
              train_seeds=seeds, val_seeds=seeds[:1], progress=False, init=src / "last.pt")
    with pytest.raises(ValueError, match="does not exist"):
        train(tmp_path / "bad2", TINY, DCFG, tc, make_scene=_toy_make, train_seeds=seeds,
              val_seeds=seeds[:1], progress=False, init=tmp_path / "nope.pt")
    # --grow: a deeper model starts from the shallower run's weights, its added layers the identity
    deeper = replace(TINY, layers=TINY.layers + 1)
    s = train(tmp_path / "grown", deeper, DCFG, TrainConfig(**{**tc.to_dict(), "steps": 1}), make_scene=_toy_make,
              train_seeds=seeds, val_seeds=seeds[:1], progress=False, init=src / "last.pt", grow=True)
    grown = load_checkpoint(tmp_path / "grown" / "last.pt")
    assert s["step"] == 1 and grown["config"]["layers"] == TINY.layers + 1
    assert (grown["model"][k] - src_w[k]).abs().max() < 0.5 * (fresh[k] - src_w[k]).abs().max()


def test_motion_bias_fine_tunes_from_plain_weights_at_its_initial_strength(tmp_path):
    """--motion-bias --motion-init A with --init from a run without the term: the run starts from
    those weights with every alpha at A, trains it, and resumes with it; --motion-fixed keeps it."""
    from dataclasses import replace

    from seurat_ros.model.network_blocks import MOTION_GAIN

    tc = TrainConfig(steps=1, batch=1, warmup=1, log_every=1, ckpt_every=1, val_every=0, threads=1, ema=0.0)
    seeds = np.arange(10, 20)
    train(tmp_path / "src", TINY, DCFG, tc, make_scene=_toy_make, train_seeds=seeds, val_seeds=seeds[:1],
          progress=False)
    mot = replace(TINY, motion_bias=True)
    tm = TrainConfig(**{**tc.to_dict(), "steps": 2, "lr": 0.0, "motion_init": 0.3})   # lr 0: weights kept
    train(tmp_path / "ft", mot, DCFG, tm, make_scene=_toy_make, train_seeds=seeds, val_seeds=seeds[:1],
          progress=False, init=tmp_path / "src" / "last.pt")
    ck = load_checkpoint(tmp_path / "ft" / "last.pt")
    alphas = [v * MOTION_GAIN for k, v in ck["model"].items() if k.endswith(".attn.motion")]
    assert ck["config"]["motion_bias"] and len(alphas) == 2 * TINY.layers
    assert all(torch.allclose(a, torch.full_like(a, 0.3)) for a in alphas)
    src = load_checkpoint(tmp_path / "src" / "last.pt")["model"]
    assert all(torch.equal(ck["model"][k], v) for k, v in src.items())
    s = train(tmp_path / "ft", mot, DCFG, TrainConfig(**{**tm.to_dict(), "steps": 3, "lr": 1e-2}), resume=True,
              make_scene=_toy_make, train_seeds=seeds, val_seeds=seeds[:1], progress=False)
    assert s["step"] == 3
    moved = [v * MOTION_GAIN for k, v in load_checkpoint(tmp_path / "ft" / "last.pt")["model"].items()
             if k.endswith(".attn.motion")]
    assert any((a - 0.3).abs().max() > 1e-4 for a in moved)                      # alpha is learned
    # --motion-fixed: alpha stays at --motion-init while the rest learns
    tf = TrainConfig(**{**tm.to_dict(), "steps": 2, "lr": 1e-2, "motion_fixed": True})
    train(tmp_path / "fixed", mot, DCFG, tf, make_scene=_toy_make, train_seeds=seeds, val_seeds=seeds[:1],
          progress=False, init=tmp_path / "src" / "last.pt")
    fixed = load_checkpoint(tmp_path / "fixed" / "last.pt")["model"]
    assert all(torch.allclose(v * MOTION_GAIN, torch.full_like(v, 0.3)) for k, v in fixed.items()
               if k.endswith(".attn.motion"))
    assert not torch.equal(fixed["support.embed.fc1.weight"], src["support.embed.fc1.weight"])
    # the model cards say which: learned from 0.3, or fixed at 0.3
    from seurat_ros.model.run_files import export_weights

    export_weights(tmp_path / "ft", tmp_path / "ft_out", which="last.pt")
    export_weights(tmp_path / "fixed", tmp_path / "fixed_out", which="last.pt")
    assert "learned per layer and head, starting at 0.3" in (tmp_path / "ft_out" / "MODEL_CARD.md").read_text()
    assert "fixed at 0.3 in every layer" in (tmp_path / "fixed_out" / "MODEL_CARD.md").read_text()


def test_train_cli_motion_init_needs_motion_bias(tmp_path, capsys):
    from seurat_ros.cli import main

    for flag in (["--motion-init", "0.1"], ["--motion-fixed"]):
        assert main(["train", "--out", str(tmp_path / "r"), *flag, "--steps", "1"]) == 1
        assert "--motion-init and --motion-fixed need --motion-bias" in capsys.readouterr().err


def test_train_cli_grow_needs_init(tmp_path, capsys):
    from seurat_ros.cli import main

    assert main(["train", "--out", str(tmp_path / "r"), "--layers", "3", "--grow", "--steps", "1"]) == 1
    assert "--grow needs --init" in capsys.readouterr().err


def test_train_cli_chain_anchor_range(tmp_path, capsys):
    from seurat_ros.cli import main

    # W 8, stride 4: the chained loss can link through window frames 4..7, so the anchor is 0..3
    args = ["train", "--out", str(tmp_path / "r"), "--chain", "2", "--stride", "4", "--steps", "1"]
    assert main(args + ["--chain-anchor", "4"]) == 1
    assert "--chain-anchor 4 must be in 0..W-1-stride (3)" in capsys.readouterr().err


def test_resume_a_checkpoint_with_the_old_key_names(tmp_path):
    """A resumable checkpoint written before the branches were modules (the committed one, its
    keys renamed as the older code wrote them): its weights, optimiser state (matched by
    parameter position) and average resume."""
    from test_network import old_key_names

    src = Path(__file__).resolve().parents[1] / "model" / "checkpoints" / "varied" / "last.pt"
    ck = load_checkpoint(src)
    if "embed_s.0.weight" not in ck["model"]:          # the committed run is newer: store it as the older code did
        ck = {**ck, "model": old_key_names(ck["model"]),
              "ema": {**ck["ema"], "model": old_key_names(ck["ema"]["model"])}}
    assert "embed_s.0.weight" in ck["model"]
    out = tmp_path / "run"
    out.mkdir()
    torch.save(ck, out / "last.pt")
    mcfg = ModelConfig.from_dict(ck["config"])
    tc = TrainConfig(**{**ck["train"], "steps": ck["step"] + 1, "val_every": 0, "log_every": 1, "ckpt_every": 1,
                        "threads": 1, "workers": 0, "keep_steps": [], "time_budget_s": 0.0})
    seeds = np.arange(10, 14)
    s = train(out, mcfg, DCFG, tc, resume=True, make_scene=_toy_make, train_seeds=seeds, val_seeds=seeds[:1],
              progress=False)
    assert s["step"] == ck["step"] + 1
    new = load_checkpoint(out / "last.pt")
    assert new["ema"]["updates"] == ck["ema"]["updates"] + 1
    old = ck["model"]["embed_s.0.weight"]
    step = (new["model"]["support.embed.fc1.weight"] - old).abs().max()
    assert 0 < step < 0.01                                        # one small Adam step from the resumed state
    ema_old, ema_new = ck["ema"]["model"]["q_cross.0.attn.kv.weight"], new["ema"]["model"]["query.cross.0.attn.kv.weight"]
    assert (ema_new - ema_old).abs().max() < 1e-3


def test_the_gpu_script_passes_options_seurat_train_knows():
    """model/train_gpu.sh is run only where a GPU is: its `seurat train` options must parse here."""
    import argparse
    import re
    import shlex

    from seurat_ros.commands import train as train_cmd

    text = (Path(__file__).resolve().parents[1] / "model" / "train_gpu.sh").read_text()
    assert subprocess.run(["bash", "-n", "-c", text]).returncode == 0
    first = text.split("seurat_ros.cli train ", 1)[1].split('"$@"', 1)[0].replace("\\\n", " ")
    subst = {'"$RUN/lk_cache"': "runs/gpu/lk_cache", '"$RUN"': "runs/gpu", '"${resume[@]}"': "", '"$WORKERS"': "2", '"$BATCH"': "16", '"$MINUTES"': "120"}
    for k, v in subst.items():
        first = first.replace(k, v)
    assert "$" not in first, first
    p = argparse.ArgumentParser()
    train_cmd.add_arguments(p)
    args = p.parse_args(shlex.split(first))
    assert (args.device, args.bf16, args.chain, args.still_weight) == ("cuda", True, 3, 1.0)
    assert (args.lk_cache, args.lk_fraction) == ("runs/gpu/lk_cache", 0.25)
    # the LK image cache it trains on is rendered first, for the run's frames
    lk = text.split("seurat_ros.model.lk_data ", 1)[1].split("\n", 1)[0]
    assert '--out "$RUN/lk_cache"' in lk and f"--frames {args.frames}" in lk
    assert re.search(r"--export \"\$RUN/export\"", text)
