"""The `lifter` node's start-up checks (issue 13.7, issue 15.7 / 15.11): a misspelt parameter is a
one-line error, malformed --ros-args are one line without a traceback, and an integer is accepted
for a float parameter."""
from __future__ import annotations

import signal
import subprocess

import pytest

import ros_helpers as rh


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return rh.tiny_checkpoint(tmp_path_factory.mktemp("params") / "tiny.pt")


def test_node_unknown_parameter_and_malformed_ros_args_are_one_line(ckpt, tmp_path):
    # a misspelt parameter is an error, not silently ignored
    lp = rh.start_lifter(tmp_path, {"checkpoint": str(ckpt), "windw": 4})
    assert lp.proc.wait(60) == 2
    assert lp.log().strip().splitlines() == ["lifter: error: unknown parameter 'windw' (did you mean 'window'?)"]
    # malformed --ros-args: one line, no traceback
    bad_yaml = tmp_path / "bad.yaml"
    bad_yaml.write_text("lifter:\n  ros__parameters:\n    window: [\n")
    for args in (["-p", "window"], ["--params-file", str(tmp_path / "missing.yaml")], ["--params-file", str(bad_yaml)]):
        res = subprocess.run([str(rh.VENV_BIN / "lifter"), "--ros-args", *args], capture_output=True, text=True,
                             timeout=60, env=rh.ros_env())
        lines = (res.stdout + res.stderr).strip().splitlines()
        assert res.returncode == 2 and len(lines) == 1 and lines[0].startswith("lifter: error: bad --ros-args: "), lines


def test_node_accepts_an_integer_for_a_float_parameter(ckpt, tmp_path):
    """`-p diagnostics_period:=2` (an integer for a float) starts the node."""
    g = rh.Graph("")
    try:
        lp = rh.start_lifter(tmp_path, {"checkpoint": str(ckpt), "diagnostics_period": 2, "flush_after": 3,
                                        "diagnostics_window": 10})
        ok = g.wait_connected(("camera_info", "tracks"), timeout=90)
        rc = lp.stop(signal.SIGINT)
        assert ok, lp.log()
        assert rc == 0 and "Traceback" not in lp.log() and "lifter stopped" in lp.log(), lp.log()
    finally:
        g.close()
