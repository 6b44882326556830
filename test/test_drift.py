"""Static drift figures (`seurat_ros.drift`): the definition of a static point and the numbers."""
from __future__ import annotations

import numpy as np

from seurat_ros.msg_adapters import ROSBAGS, make_ratio_cloud
from seurat_ros.bagio import BagWriter
from seurat_ros.drift import bag_static_drift, static_mask, summarise


def _ratio_bag(path, T=120):
    """Track 0..9 static in the image with |log ratio| growing to (k+1)/100 at the last frame;
    track 10 moves 3 px; track 11 lives only 50 frames."""
    rng = np.random.default_rng(0)
    with BagWriter(str(path)) as bw:
        bw.add_topic("/depth_ratios", "sensor_msgs/msg/PointCloud2")
        for t in range(T):
            ids = np.arange(12, dtype=np.uint32) if t < 50 else np.arange(11, dtype=np.uint32)
            uv = np.tile(np.array([[100.0, 80.0]], np.float32), (ids.size, 1)) + rng.uniform(-0.3, 0.3, (ids.size, 2))
            uv[10] += np.array([3.0 * t / (T - 1), 0.0], np.float32)
            lr = np.array([(k + 1) / 100.0 * t / (T - 1) * (-1) ** k for k in range(ids.size)])
            stamp = 1_000_000_000 + t * 33_333_333
            bw.write("/depth_ratios", make_ratio_cloud(ROSBAGS, ROSBAGS.header(stamp, "cam"), ids, uv.astype(np.float32),
                                                       np.exp(lr).astype(np.float32), np.ones(ids.size, bool)), stamp)


def test_bag_static_drift_uses_static_long_tracks(tmp_path):
    bag = tmp_path / "r.mcap"
    _ratio_bag(bag)
    d = bag_static_drift(bag, min_frames=100, max_motion_px=1.5)
    assert d.points == 10 and d.frames == 119
    np.testing.assert_allclose(d.median, 0.055, atol=1e-4)          # |log r| of tracks 0..9: 0.01..0.10
    np.testing.assert_allclose(d.p90, np.percentile(np.arange(1, 11) / 100, 90), atol=1e-4)
    # log ratios alternate in sign (+0.01, -0.02, ...): the signed median is that of the ten
    np.testing.assert_allclose(d.signed_median, np.median([(k + 1) / 100 * (-1) ** k for k in range(10)]), atol=1e-4)
    assert "signed median" in d.row()
    assert bag_static_drift(bag, min_frames=40, max_motion_px=5.0).points == 12


def test_summary_and_static_mask():
    assert np.isnan(summarise(np.array([np.nan]), 5).median)

    class S:
        meta = {"query_obj": np.array([-1, -1, 0, -1]), "query_swap_frame": np.array([-1, 3, -1, -1])}
        query_first = np.array([0, 0, 0, 2])

    np.testing.assert_array_equal(static_mask(S), [True, False, False, False])
