"""Packaging: `colcon build` of this package yields the `lifter` executable, the ament index entry,
the launch and config files and the weights in share/seurat_ros; after `source install/setup.bash`
the installed `lifter` rejects a bad parameter with one clean line and starts with the shipped
weights from share/. The launch file and the params file agree with the node's parameters."""
from __future__ import annotations

import ast
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCES = ("package.xml", "setup.py", "setup.cfg", "resource", "seurat_ros", "msg_adapters", "model", "launch", "config")
VENV_BIN = Path(sys.executable).parent


@pytest.fixture(scope="module")
def workspace(tmp_path_factory) -> Path:
    colcon = shutil.which("colcon", path=str(VENV_BIN)) or shutil.which("colcon")
    if colcon is None:
        pytest.fail("colcon is not installed (colcon-core is in requirements.txt)")
    ws = tmp_path_factory.mktemp("ws")
    pkg = ws / "src" / "seurat_ros"
    pkg.mkdir(parents=True)
    for name in SOURCES:
        if (ROOT / name).exists():
            (pkg / name).symlink_to(ROOT / name)
    env = dict(os.environ, PATH=f"{VENV_BIN}{os.pathsep}{os.environ.get('PATH', '')}")
    res = subprocess.run([colcon, "build", "--base-paths", "src", "--event-handlers", "console_direct-"],
                         cwd=ws, env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    return ws


def _installed_env(ws: Path) -> dict[str, str]:
    """The environment after `. install/setup.sh` (PYTHONPATH, AMENT_PREFIX_PATH, ...)."""
    out = subprocess.run(["sh", "-c", f". '{ws / 'install' / 'setup.sh'}' && env -0"], capture_output=True,
                         check=True, env=dict(os.environ))
    env = dict(kv.split("=", 1) for kv in out.stdout.decode().split("\0") if "=" in kv)
    return env


def test_colcon_build_layout(workspace: Path):
    inst = workspace / "install" / "seurat_ros"
    assert (inst / "lib" / "seurat_ros" / "lifter").is_file()
    assert os.access(inst / "lib" / "seurat_ros" / "lifter", os.X_OK)
    assert (inst / "share" / "ament_index" / "resource_index" / "packages" / "seurat_ros").is_file()
    assert (inst / "share" / "seurat_ros" / "package.xml").is_file()
    assert (inst / "share" / "seurat_ros" / "launch" / "lifter.launch.py").is_file()
    share = inst / "share" / "seurat_ros"
    for name in ("config/lifter.yaml", "config/fastdds_large_data.xml", "weights/seurat.pt", "weights/config.json",
                 "weights/MODEL_CARD.md"):
        assert (share / name).is_file(), name
    assert (share / "weights" / "seurat.pt").read_bytes() == (ROOT / "model" / "weights" / "seurat.pt").read_bytes()
    # the weights live in share/, not inside a Python package
    assert not list((inst / "lib").rglob("*.pt"))
    assert (share / "package.bash").is_file()
    assert (workspace / "install" / "setup.bash").is_file()


def test_installed_lifter_starts_and_rejects_bad_window(workspace: Path):
    env = _installed_env(workspace)
    site = workspace / "install" / "seurat_ros" / "lib" / f"python{sys.version_info[0]}.{sys.version_info[1]}" / "site-packages"
    assert str(site) in env.get("PYTHONPATH", "")
    exe = workspace / "install" / "seurat_ros" / "lib" / "seurat_ros" / "lifter"
    res = subprocess.run([str(exe), "--ros-args", "-p", "window:=1"], env=env, capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 2, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert lines == ["lifter: error: parameter 'window' is out of range 2..64"], res.stderr
    assert "Traceback" not in res.stdout + res.stderr
    # the installed copy (not the development tree) is what ran
    probe = subprocess.run([sys.executable, "-c", "import seurat_ros.node as n; print(n.__file__)"], env=env,
                           capture_output=True, text=True, timeout=60, cwd=workspace)
    assert probe.stdout.strip().startswith(str(site)), probe.stdout + probe.stderr


def test_nothing_generic_installed_at_top_level(workspace: Path):
    """model/ and msg_adapters/ install as seurat_ros.model and seurat_ros.msg_adapters: site-packages holds
    seurat_ros/ (and its egg-info) only, so another `model` on the path cannot shadow the node's."""
    site = workspace / "install" / "seurat_ros" / "lib" / f"python{sys.version_info[0]}.{sys.version_info[1]}" / "site-packages"
    top = sorted(p.name for p in site.iterdir() if not p.name.endswith((".egg-info", ".dist-info")))
    assert top == ["seurat_ros"], top
    for info in site.glob("*.egg-info"):
        assert (info / "top_level.txt").read_text().split() == ["seurat_ros"]
    for name in ("model/__init__.py", "model/lifting/streaming.py", "model/lifting/fusion.py", "msg_adapters/__init__.py"):
        assert (site / "seurat_ros" / name).is_file(), name
    probe = (
        "import importlib, importlib.util\n"
        "for name in ('model', 'msg_adapters'):\n"
        "    assert importlib.util.find_spec(name) is None, name\n"
        "    try:\n"
        "        importlib.import_module(name)\n"
        "    except ModuleNotFoundError as exc:\n"
        "        assert exc.name == name, exc\n"
        "    else:\n"
        "        raise SystemExit(f'import {name} works')\n"
        "import seurat_ros.model.lifting.streaming, seurat_ros.model.lifting.fusion, seurat_ros.msg_adapters\n"
        "import seurat_ros.commands.replay\n"
        "from seurat_ros.model.shipped import default_weights\n"
        "from seurat_ros.model.lifting.fusion import load_presets, shipped_fusion_file\n"
        "assert set(load_presets()) == {'mono', 'camera'}, shipped_fusion_file()\n"
        "assert shipped_fusion_file().parent == default_weights().parent, shipped_fusion_file()\n"
        "for m in (seurat_ros.model.lifting.streaming, seurat_ros.model.lifting.fusion, seurat_ros.msg_adapters,\n"
        "          seurat_ros.commands.replay):\n"
        "    print(m.__file__)\n"
        "print(default_weights())\n")
    res = subprocess.run([sys.executable, "-c", probe], env=_installed_env(workspace), capture_output=True, text=True,
                         timeout=60, cwd=workspace)
    assert res.returncode == 0, res.stdout + res.stderr
    *files, weights = res.stdout.split()
    assert files and all(f.startswith(str(site / "seurat_ros")) for f in files), res.stdout
    assert weights == str(workspace / "install" / "seurat_ros" / "share" / "seurat_ros" / "weights" / "seurat.pt")


def _bash(ws: Path, command: str, timeout: float = 60) -> subprocess.CompletedProcess:
    """`source install/setup.bash && COMMAND` in bash, as a user does (the test's ROS_DOMAIN_ID kept)."""
    return subprocess.run(["bash", "-c", f"source '{ws / 'install' / 'setup.bash'}' && {command}"],
                          env=dict(os.environ), capture_output=True, text=True, timeout=timeout, cwd=ws)


#: what `ros2 run seurat_ros lifter` runs (the ros2 command line itself is not on PyPI)
LIFTER = "install/seurat_ros/lib/seurat_ros/lifter"


def test_source_setup_bash_then_lifter(workspace: Path):
    res = _bash(workspace, f"{LIFTER} --ros-args -p window:=1")
    assert res.returncode == 2, res.stdout + res.stderr
    assert [ln for ln in res.stderr.splitlines() if ln.strip()] == [
        "lifter: error: parameter 'window' is out of range 2..64"], res.stderr


def test_installed_lifter_runs_with_the_weights_from_share(workspace: Path, tmp_path: Path):
    """No checkpoint given: the installed node finds the shipped weights in share/seurat_ros/weights."""
    log = tmp_path / "lifter.log"
    cmd = f"OMP_NUM_THREADS=1 exec {LIFTER} --ros-args -p threads:=1 > '{log}' 2>&1"
    proc = subprocess.Popen(["bash", "-c", f"source '{workspace / 'install' / 'setup.bash'}' && {cmd}"],
                            env=dict(os.environ), cwd=workspace)
    try:
        deadline = time.monotonic() + 90
        while "lifter ready" not in log.read_text() if log.exists() else True:
            assert proc.poll() is None and time.monotonic() < deadline, log.read_text() if log.exists() else ""
            time.sleep(0.2)
        proc.send_signal(signal.SIGINT)
        assert proc.wait(60) == 0, log.read_text()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    text = log.read_text()
    weights = workspace / "install" / "seurat_ros" / "share" / "seurat_ros" / "weights" / "seurat.pt"
    assert f"checkpoint {weights};" in text, text
    assert "lifter stopped" in text and "Traceback" not in text, text


def test_launch_file_declares_the_lifter():
    tree = ast.parse((ROOT / "launch" / "lifter.launch.py").read_text())
    funcs = {n.name for n in ast.walk(tree) if isinstance(n, ast.FunctionDef)}
    assert "generate_launch_description" in funcs
    consts = {n.value for n in ast.walk(tree) if isinstance(n, ast.Constant) and isinstance(n.value, str)}
    assert {"seurat_ros", "lifter", "window", "stride", "device", "checkpoint"} <= consts


def _launch_tables() -> dict[str, object]:
    tree = ast.parse((ROOT / "launch" / "lifter.launch.py").read_text())
    return {t.id: ast.literal_eval(n.value) for n in ast.walk(tree) if isinstance(n, ast.Assign)
            for t in n.targets if isinstance(t, ast.Name) and t.id in ("ARGS", "TOPICS", "OTHER")}


def test_launch_arguments_match_the_node():
    """The launch file cannot run here (no launch / launch_ros wheels on PyPI); what it passes is checked
    against the node (its parameters and topics) and, in test_node_params.py, given to the real node."""
    from seurat_ros.config import PARAMS

    t = _launch_tables()
    assert set(t["ARGS"]) <= set(PARAMS)                          # every parameter argument is a node parameter
    assert {"window", "stride", "device", "checkpoint", "points_filter"} <= set(t["ARGS"])
    assert set(t["TOPICS"]) == {"camera_info", "tracks", "support_tracks", "image", "depth", "depth_ratios",
                                "points", "debug_image"}
    assert {"namespace", "use_sim_time", "params_file", "fastdds_profile"} <= set(t["OTHER"])
    assert t["OTHER"]["use_sim_time"][0] == "false"
    compile((ROOT / "launch" / "lifter.launch.py").read_text(), "lifter.launch.py", "exec")


def test_params_file_holds_every_parameter_at_its_default():
    import yaml

    from seurat_ros.config import PARAMS

    doc = yaml.safe_load((ROOT / "config" / "lifter.yaml").read_text())
    values = doc["/**"]["ros__parameters"]
    assert set(values) == set(PARAMS)
    for name, v in values.items():
        assert v == PARAMS[name].default and type(v) is PARAMS[name].type, name
