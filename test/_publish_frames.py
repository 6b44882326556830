"""A stand-in camera driver for the transport tests, run as its own process (so that its DDS
participant gets the environment the test gives it, e.g. FASTDDS_DEFAULT_PROFILES_FILE):

    python test/_publish_frames.py --width 640 --height 480 --frames 90 --rate 30 [--reliable]

Per frame, back to back as a driver does: camera_info, tracks (64 points), image (rgb8) and depth
(32FC1, a plane at 2 m), all with one stamp; frames paced at --rate. It waits until the lifter
subscribes to every topic, then prints one JSON line with what it sent.
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--frames", type=int, default=90)
    ap.add_argument("--rate", type=float, default=30.0)
    ap.add_argument("--reliable", action="store_true", help="reliable publishers (default: best effort, as drivers)")
    ap.add_argument("--depth", type=int, default=10, help="history depth of the reliable publishers")
    ap.add_argument("--namespace", default="")
    a = ap.parse_args()

    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
    from sensor_msgs.msg import CameraInfo, Image, PointCloud2

    import seurat_ros.msg_adapters as ma

    rclpy.init()
    node = rclpy.create_node("seurat_test_driver")
    qos = QoSProfile(depth=a.depth, reliability=ReliabilityPolicy.RELIABLE) if a.reliable else qos_profile_sensor_data
    ns = a.namespace.rstrip("/")
    types = {"camera_info": CameraInfo, "tracks": PointCloud2, "image": Image, "depth": Image}
    pubs = {k: node.create_publisher(t, f"{ns}/{k}", qos) for k, t in types.items()}
    deadline = time.monotonic() + 60
    while any(p.get_subscription_count() < 1 for p in pubs.values()):
        if time.monotonic() > deadline:
            print(json.dumps({"error": "the lifter never subscribed"}))
            return 1
        time.sleep(0.05)
    time.sleep(0.5)  # let the matching settle on both sides

    f = ma.rclpy_factory()
    w, h = a.width, a.height
    K = np.array([[0.8 * w, 0, w / 2 - 0.5], [0, 0.8 * w, h / 2 - 0.5], [0, 0, 1]])
    rng = np.random.default_rng(0)
    uv0 = rng.uniform([40, 40], [w - 40, h - 40], size=(64, 2)).astype(np.float32)
    tex = (rng.random((h, w + 128, 3)) * 255).astype(np.uint8)
    depth = np.full((h, w), 2.0, np.float32)
    sent, late, t0 = 0, 0, time.monotonic()
    for t in range(a.frames):
        stamp = 1_000_000_000 + int(round(t * 1e9 / a.rate))
        hd = f.header(stamp, "camera_optical")
        msgs = {"camera_info": ma.make_camera_info(f, hd, K, w, h),
                "tracks": ma.make_tracks_cloud(f, hd, np.arange(64, dtype=np.uint32), uv0 + 0.3 * t, np.ones(64, bool)),
                "image": ma.make_image(f, hd, np.ascontiguousarray(tex[:, t % 128: t % 128 + w]), "rgb8"),
                "depth": ma.make_image(f, hd, depth, "32FC1")}
        for k, m in msgs.items():
            pubs[k].publish(m)
        sent += 1
        wait = t0 + (t + 1) / a.rate - time.monotonic()
        late += wait < 0
        time.sleep(max(0.0, wait))
    elapsed = time.monotonic() - t0
    time.sleep(0.5)
    print(json.dumps({"frames": sent, "seconds": round(elapsed, 3), "late_frames": late,
                      "image_bytes": w * h * 3, "depth_bytes": w * h * 4}))
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
