"""Reference outputs of the network for the checkpoints below (first recorded before the "one network" refactor, at commit 76f78c7; recorded again with `python test/data/make_network_reference.py . test/data/network_reference.pt` when a checkpoint they name changes)."""
import sys
import numpy as np, torch
torch.set_num_threads(1)
from seurat_ros.model.network import load_model
from seurat_ros.model.lifting.predictor import WindowPredictor
from pathlib import Path
src = Path(sys.argv[1])
out_path = sys.argv[2]

def tracks(rng, k, w, h, wd):
    start = rng.random((k, 1, 2)) * np.array([wd - 1, h - 1])
    walk = np.cumsum(rng.normal(0.0, 1.5, (k, w, 2)), axis=1)
    uv = np.clip(start + walk, 0, [wd - 1, h - 1]).astype(np.float32)
    return uv, rng.random((k, w)) > 0.1

rng = np.random.default_rng(20261216)
H, WD = 96, 128
fx = {"height": torch.tensor(H), "width": torch.tensor(WD)}
q_uv, q_vis = tracks(rng, 40, 8, H, WD)
s_uv, s_vis = tracks(rng, 64, 8, H, WD)
fx.update(q_uv=torch.from_numpy(q_uv), q_vis=torch.from_numpy(q_vis), s_uv=torch.from_numpy(s_uv), s_vis=torch.from_numpy(s_vis))
# a tiny window (N, M <= 16: the written-out attention everywhere) for forward
tq, tqv = tracks(rng, 2 * 5, 8, H, WD)
ts, tsv = tracks(rng, 2 * 12, 8, H, WD)
fx.update(t_q_uv=torch.from_numpy(tq).view(2, 5, 8, 2), t_q_vis=torch.from_numpy(tqv).view(2, 5, 8),
          t_s_uv=torch.from_numpy(ts).view(2, 12, 8, 2), t_s_vis=torch.from_numpy(tsv).view(2, 12, 8))
for name, rel in (("shipped", "model/weights/seurat.pt"), ("room_world", "model/ablations/room_world/seurat.pt"),
                  ("varied_last", "model/checkpoints/varied/last.pt"), ("one_branch", "model/ablations/one_branch/seurat.pt")):
    net, cfg = load_model(src / rel)
    if cfg.two_branch:
        fx[f"{name}/fast"] = torch.from_numpy(WindowPredictor(net, chunk=16).predict(q_uv, q_vis, s_uv, s_vis, H, WD))
        fx[f"{name}/fast_iters2"] = torch.from_numpy(WindowPredictor(net, iters=2).predict(q_uv, q_vis, s_uv, s_vis, H, WD))
    fx[f"{name}/plain"] = torch.from_numpy(WindowPredictor(net, chunk=16, fast=False).predict(q_uv, q_vis, s_uv, s_vis, H, WD))
    with torch.no_grad():
        for tag, args in (("", (fx["q_uv"][None], fx["q_vis"][None], fx["s_uv"][None], fx["s_vis"][None],
                                torch.tensor([[float(H), float(WD)]]))),
                          ("tiny/", (fx["t_q_uv"], fx["t_q_vis"], fx["t_s_uv"], fx["t_s_vis"],
                                     torch.tensor([[float(H), float(WD)]] * 2)))):
            if name not in ("shipped", "one_branch"):
                continue
            o = net(*args)
            for k in ("q_log_ratio", "s_log_ratio", "q_uv", "s_uv"):
                fx[f"{name}/forward/{tag}{k}"] = o[k].contiguous()
            for k in ("q_log_ratio_iters", "s_log_ratio_iters", "q_pos_iters", "s_pos_iters"):
                fx[f"{name}/forward/{tag}{k}"] = torch.stack(o[k]).contiguous()
torch.save(fx, out_path)
print({k: tuple(v.shape) for k, v in fx.items()})
