"""Train/inference window parity: a training window (`model/data.py`, tracker input, no
augmentation) holds exactly what the streaming lifter gives the network for the same frames of
the same scene: the same query positions and visibility, the same supporting grid."""
from __future__ import annotations

import numpy as np
import pytest

from seurat_ros.model import synth
from seurat_ros.model.data import DataConfig, make_window
from seurat_ros.model.lifting import streaming
from seurat_ros.model.predict import predict_scene


class _Zero:
    """A predictor that returns zero log ratios (the windows' inputs are what is compared)."""

    def predict(self, q_uv, q_vis, s_uv, s_vis, height, width, K=None):
        return np.zeros(q_vis.shape, np.float32)


def _inference_windows(scene, monkeypatch, window: int, stride: int, grid: int) -> list[tuple]:
    """(query ids, q_uv, q_vis, s_uv, s_vis) of every window the lifter runs over `scene`."""
    seen: list[tuple] = []
    inputs = streaming.StreamingLifter._window_inputs

    def record(self, frames):
        out = inputs(self, frames)
        q, q_uv, q_vis, s_uv, s_vis = out[:5]
        seen.append((self._ids[q].copy(), q_uv.copy(), q_vis.copy(), s_uv.copy(), s_vis.copy()))
        return out

    monkeypatch.setattr(streaming.StreamingLifter, "_window_inputs", record)
    predict_scene(scene, _Zero(), window=window, stride=stride, metric="none", grid=grid)
    return seen


# moving cameras make tracks leave the image and supports fall out of cells; a static one does not
@pytest.mark.parametrize("family,seed", [("dolly", 2000006), ("driving", 2000002), ("static", 2000001)])
def test_training_windows_equal_the_lifters(family, seed, monkeypatch):
    window, stride, grid = 8, 4, 16
    scene = synth.make_scene(seed, synth.SceneConfig.varied(num_frames=20, family=family))
    cfg = DataConfig(window=window, num_frames=20, grid=grid)
    col = {int(i): j for j, i in enumerate(np.asarray(scene.query.ids))}
    runs = _inference_windows(scene, monkeypatch, window, stride, grid)
    assert len(runs) >= 3
    for k, (ids, q_uv, q_vis, s_uv, s_vis) in enumerate(runs[:3]):
        qi = np.array([col[int(i)] for i in ids])
        win = make_window(scene, k * stride, cfg, np.random.default_rng(0), use_tracker=True, grid=grid, qi=qi)
        np.testing.assert_array_equal(win["q_vis"].numpy(), q_vis, err_msg=f"window {k}: query visibility")
        np.testing.assert_array_equal(win["q_uv"].numpy(), q_uv, err_msg=f"window {k}: query positions")
        np.testing.assert_array_equal(win["s_vis"].numpy(), s_vis, err_msg=f"window {k}: support visibility")
        np.testing.assert_array_equal(win["s_uv"].numpy(), s_uv, err_msg=f"window {k}: support positions")
