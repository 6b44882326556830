"""Image-sized traffic at 30 Hz over real DDS to the lifter: with the shipped Fast DDS profile
(config/fastdds_large_data.xml, as the README says) every message of every frame arrives and every
frame is output; with the default transport messages are lost here (the figures are printed) but
every frame the node takes is still output, once.

The driver is a separate process (test/_publish_frames.py) so that its DDS participant is created
with the environment each case gives it; the lifter is another; this process only listens to the
outputs and /diagnostics (small messages).
"""
from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest

import ros_helpers as rh

ROOT = Path(__file__).resolve().parents[1]
PROFILE = ROOT / "config" / "fastdds_large_data.xml"
FRAMES, WIDTH, HEIGHT = 90, 640, 480

CASES = {
    # name: (environment of both processes, lifter parameters, driver arguments)
    "profile": ({"FASTDDS_DEFAULT_PROFILES_FILE": str(PROFILE)}, {}, []),
    "default": ({}, {}, []),
}
#: the lifter as the README advises for image-sized inputs on a busy CPU: sensor-data QoS with a
#: deeper history (qos_depth 60: while the executor waits for the CPU, which this shared 2-core
#: machine gives a test at nice 10 only now and then, up to 2 s of frames wait in DDS instead of
#: being overwritten; with the default 10, 60 to 90 of 90 frames arrived with the profile, whole
#: frames missing); no Lucas-Kanade grid on the 640x480 images (the image still travels and is
#: counted; the node's own tracking at 30 Hz takes the CPU its DDS threads need here)
LIFTER = {"diagnostics_period": 0.2, "queue_size": 256, "max_pending": 16, "qos_depth": 60,
          "use_image_support": False}


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return rh.tiny_checkpoint(tmp_path_factory.mktemp("transport") / "tiny.pt")


@pytest.mark.parametrize("case", list(CASES))
def test_image_sized_frames_at_30hz(case, ckpt, tmp_path, capsys):
    env, params, driver_args = CASES[case]
    lp = rh.start_lifter(tmp_path, {"checkpoint": str(ckpt), **LIFTER, **params}, env=env)
    g = rh.Graph()
    try:
        assert g.wait_connected(("camera_info", "tracks", "image", "depth"), 90), lp.log()
        drv = subprocess.run([sys.executable, str(ROOT / "test" / "_publish_frames.py"), "--frames", str(FRAMES),
                              "--width", str(WIDTH), "--height", str(HEIGHT), *driver_args],
                             env=rh.ros_env(**env), capture_output=True, text=True, timeout=120)
        assert drv.returncode == 0, drv.stdout + drv.stderr
        sent = json.loads(drv.stdout.strip().splitlines()[-1])
        assert sent["frames"] == FRAMES
        settled = lambda: int(g.last_diag().get("messages_in/tracks", -1)) == FRAMES  # noqa: E731
        rh.wait_for(settled, 5)
        d = g.last_diag()
        rc = lp.stop(signal.SIGINT)
        log = lp.log()
        assert rc == 0 and "Traceback" not in log, log[-3000:]
        m = re.search(r"lifter stopped: frames in (\d+), out (\d+)", log)
        assert m, log[-3000:]
        frames_in, frames_out = int(m.group(1)), int(m.group(2))
        # whatever the transport lost, every frame the node took is output, once
        assert rh.wait_for(lambda: len(g.ratios.arrays) == frames_out, 10), (len(g.ratios.arrays), frames_out)
        assert set(g.ratios.counts.values()) == {1} and frames_in >= frames_out
        arrived = {t: int(d.get(f"messages_in/{t}", 0)) for t in ("camera_info", "tracks", "image", "depth")}
        missing = sorted(set(range(FRAMES)) - {round((s - 10**9) * 30 / 1e9) for s in g.ratios.arrays})
        with capsys.disabled():
            print(f"\n[transport {case}] {WIDTH}x{HEIGHT} rgb8 ({sent['image_bytes'] // 1000} kB) + 32FC1 "
                  f"({sent['depth_bytes'] // 1000} kB) per frame at 30 Hz, {FRAMES} frames in {sent['seconds']} s: "
                  f"messages arrived {arrived}; frames output {frames_out} of {FRAMES}, with points "
                  f"{len(g.points.arrays)}; missing frames {missing}")
        if case == "default":  # here the default transport loses messages: no more is asserted
            return
        assert arrived == {t: FRAMES for t in arrived}, d
        assert frames_in == frames_out == FRAMES and missing == [], d
        assert len(g.points.arrays) == FRAMES                   # depth arrived with every frame
        assert not any(k.startswith("skipped/frame_without") for k in d), d
    finally:
        if lp.alive():
            lp.stop(signal.SIGKILL)
        g.close()
