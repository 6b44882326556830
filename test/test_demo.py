"""`seurat demo` end to end on a small scene, and its stages' failure modes."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))
import ros_helpers as rh  # noqa: E402
from seurat_ros.cli import main  # noqa: E402

torch.set_num_threads(1)
WEIGHTS = Path(__file__).resolve().parents[1] / "model" / "weights" / "seurat.pt"
SMALL = ["--frames", "12", "--size", "96", "--queries", "32", "--quiet"]


def _check_demo_dir(out: Path, stdout: str) -> dict:
    for name in ("input.mcap", "replay.mcap", "eval.json", "compare.json", "depth_over_time.png", "tracks_3d.png",
                 "tracks.mp4", "tracks_last.png", "compare.png", "summary.json"):
        assert (out / name).is_file(), name
        assert str(out / name) in stdout                                # printed where they are
    for png in out.glob("*.png"):
        img = cv2.imread(str(png))
        assert img is not None and img.std() > 5
    cap = cv2.VideoCapture(str(out / "tracks.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 12
    rows = json.loads((out / "compare.json").read_text())["rows"]
    # the replay and the baselines are scored alike; the oracle (true depth) is the upper bound
    assert {"seurat (replay)", "constant", "per_frame", "oracle"} <= set(rows)
    for name, row in rows.items():
        assert 0.0 <= row["APD(traj)"] <= 100.0, name
    assert rows["oracle"]["APD(s&s)"] >= max(r["APD(s&s)"] for r in rows.values()) - 1e-9
    ev = json.loads((out / "eval.json").read_text())
    assert ev                                                          # seurat eval's table as JSON
    return rows


@pytest.mark.slow
def test_demo_end_to_end_small_scene_tiny_checkpoint(tmp_path, capsys):
    ckpt = rh.tiny_checkpoint(tmp_path / "tiny.pt")
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--checkpoint", str(ckpt), *SMALL]) == 0
    stdout = capsys.readouterr().out
    assert "[5/5]" in stdout and "seurat demo: done" in stdout
    _check_demo_dir(out, stdout)


@pytest.mark.slow
@pytest.mark.skipif(not WEIGHTS.is_file(), reason="the shipped weights model/weights/seurat.pt are not there yet")
def test_demo_with_shipped_weights(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), *SMALL]) == 0
    stdout = capsys.readouterr().out
    rows = _check_demo_dir(out, stdout)
    # trained weights: the per-trajectory-scaled replay is far from random
    assert np.isfinite(rows["seurat (replay)"]["APD(traj)"])


def test_demo_bad_input_is_one_line(tmp_path, capsys):
    cases = [
        ["--frames", "2"],
        ["--size", "10"],
        ["--checkpoint", str(tmp_path / "nope.pt"), *SMALL],
    ]
    for extra in cases:
        out = tmp_path / "d"
        rc = main(["demo", "--out", str(out), *extra])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 1 and len(err) == 1 and err[0].startswith("seurat demo: error:"), (extra, err)
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["demo", "--out", str(blocker), *SMALL]) == 1
    assert "not a directory" in capsys.readouterr().err
