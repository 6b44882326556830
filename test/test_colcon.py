"""Packaging: `colcon build` of this package yields the `lifter` executable and the ament index entry,
and the installed executable starts (it rejects a bad parameter with one clean line)."""
from __future__ import annotations

import ast
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCES = ("package.xml", "setup.py", "setup.cfg", "resource", "seurat_ros", "msg_adapters", "model", "launch")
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


def test_launch_file_declares_the_lifter():
    tree = ast.parse((ROOT / "launch" / "lifter.launch.py").read_text())
    funcs = {n.name for n in ast.walk(tree) if isinstance(n, ast.FunctionDef)}
    assert "generate_launch_description" in funcs
    consts = {n.value for n in ast.walk(tree) if isinstance(n, ast.Constant) and isinstance(n.value, str)}
    assert {"seurat_ros", "lifter", "window", "stride", "device", "checkpoint"} <= consts


def test_launch_defaults_are_the_nodes():
    from seurat_ros.node import PARAMETERS

    tree = ast.parse((ROOT / "launch" / "lifter.launch.py").read_text())
    args = next(ast.literal_eval(n.value) for n in ast.walk(tree)
                if isinstance(n, ast.Assign) and any(getattr(t, "id", None) == "ARGS" for t in n.targets))
    shared = set(args) & set(PARAMETERS)
    assert {"window", "stride", "support_grid", "iterations", "precision"} <= shared
    for name in shared:
        default = PARAMETERS[name][0]
        want = str(default).lower() if isinstance(default, bool) else str(default)
        assert args[name][0] == want, (name, args[name][0], default)
