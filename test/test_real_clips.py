"""Real clips (no ground truth): `seurat track` + `seurat replay` + `seurat plot` end to end on a
few frames, with the shipped weights; every published track gets a finite ratio."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

from seurat_ros.cli import main

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[1]
WEIGHTS = ROOT / "model" / "weights" / "seurat.pt"
#: the real clips beside the repository (../shared/data/real_videos), or SEURAT_REAL_CLIPS
CLIPS = Path(os.environ.get("SEURAT_REAL_CLIPS", ROOT.parent / "shared" / "data" / "real_videos"))
CLIP = CLIPS / "bear.mp4"

pytestmark = [
    pytest.mark.skipif(not CLIP.is_file(), reason=f"real clip {CLIP} not on this machine"),
    pytest.mark.skipif(not WEIGHTS.is_file(), reason="the shipped weights model/weights/seurat.pt are not there yet"),
]


@pytest.mark.slow
def test_real_clip_track_replay_plot(tmp_path, capsys):
    from seurat_ros.scene_bag import read_contract_bag, read_predictions

    tracked, rep, pics = tmp_path / "bear.mcap", tmp_path / "bear_ratios.mcap", tmp_path / "pics"
    assert main(["track", str(CLIP), str(tracked), "--max-frames", "16", "--resize", "320", "--queries", "64",
                 "--quiet"]) == 0
    assert main(["replay", str(tracked), str(rep), "--no-progress"]) == 0
    assert main(["plot", str(rep), "--input", str(tracked), "--out", str(pics)]) == 0
    printed = capsys.readouterr().out
    for name in ("depth_over_time.png", "tracks_3d.png", "tracks.mp4", "tracks_last.png", "summary.json"):
        assert (pics / name).is_file() and str(pics / name) in printed

    inp = read_contract_bag(tracked, ["/camera_info", "/tracks"])
    preds = read_predictions(rep)
    assert np.array_equal(preds.stamps, inp.stamps) and len(preds.stamps) == 16
    for t, fr in enumerate(inp.frames):
        ids = fr.tracks.ids
        cols = np.searchsorted(preds.ids, ids)
        assert np.array_equal(preds.ids[cols], ids)                    # every input track is published
        r = preds.ratio[t, cols]
        assert np.isfinite(r).all() and (r > 0).all()                  # with a finite, positive ratio
    # a track's ratio is 1 at its first frame
    first = np.argmax(np.isfinite(preds.ratio), axis=0)
    assert np.allclose(preds.ratio[first, np.arange(len(preds.ids))], 1.0, atol=1e-4)
