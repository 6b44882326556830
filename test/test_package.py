"""The package skeleton: package.xml format 3 / ament_python, console scripts, CLI dispatch."""
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_package_xml_is_format3_ament_python():
    root = ET.parse(ROOT / "package.xml").getroot()
    assert root.get("format") == "3"
    assert root.findtext("name") == "seurat_ros"
    deps = {e.text for e in root.findall("exec_depend")}
    assert {"rclpy", "sensor_msgs", "std_msgs", "diagnostic_msgs", "rcl_interfaces", "builtin_interfaces", "launch",
            "launch_ros"} <= deps
    assert root.find("export/build_type").text == "ament_python"
    assert (ROOT / "resource" / "seurat_ros").exists()


def test_console_scripts_installed():
    bindir = Path(sys.executable).parent
    assert (bindir / "seurat").exists()
    assert (bindir / "lifter").exists()


def test_cli_help_lists_contract_commands():
    out = subprocess.run([sys.executable, "-m", "seurat_ros.cli", "--help"], capture_output=True, text=True, check=True)
    for cmd in ("replay", "eval", "synth", "bench", "train", "perf"):
        assert cmd in out.stdout


def test_cli_unknown_command_fails():
    res = subprocess.run([sys.executable, "-m", "seurat_ros.cli", "frobnicate"], capture_output=True, text=True)
    assert res.returncode != 0


def test_shipped_weights_found_in_the_checkout_and_in_an_install_prefix(tmp_path, monkeypatch):
    from seurat_ros.model import shipped

    assert shipped.default_weights() == ROOT / "model" / "weights" / "seurat.pt" and shipped.default_weights().is_file()
    # an install without the checkout's copy: <prefix>/share/seurat_ros/weights from AMENT_PREFIX_PATH
    prefix = tmp_path / "install" / "seurat_ros"
    (prefix / "share" / "seurat_ros" / "weights").mkdir(parents=True)
    (prefix / "share" / "seurat_ros" / "weights" / "seurat.pt").write_bytes(b"x")
    monkeypatch.setattr(shipped, "SOURCE_WEIGHTS", tmp_path / "none" / "seurat.pt")
    monkeypatch.setenv("AMENT_PREFIX_PATH", f"{tmp_path / 'other'}:{prefix}")
    assert shipped.default_weights() == prefix / "share" / "seurat_ros" / "weights" / "seurat.pt"


def test_model_and_msg_adapters_import_only_under_the_package_namespace(tmp_path):
    """model/ and msg_adapters/ are `seurat_ros.model` and `seurat_ros.msg_adapters` (setup.py's package_dir):
    from the repository root (as pytest runs, the checkout's seurat_ros/ first on sys.path) and from any other
    directory, they resolve to the checkout's folders; `import model` finds nothing outside the checkout."""
    probe = ("import importlib.util, sys\n"
             "import seurat_ros, seurat_ros.model, seurat_ros.model.lifting.fusion, seurat_ros.msg_adapters\n"
             "from seurat_ros.model.shipped import default_weights\n"
             "print(seurat_ros.__file__, seurat_ros.model.__file__, seurat_ros.model.lifting.fusion.__file__,\n"
             "      seurat_ros.msg_adapters.__file__, default_weights())\n"
             "print(importlib.util.find_spec('model') is None, importlib.util.find_spec('msg_adapters') is None)\n")
    expected = [ROOT / "seurat_ros" / "__init__.py", ROOT / "model" / "__init__.py",
                ROOT / "model" / "lifting" / "fusion.py", ROOT / "msg_adapters" / "__init__.py",
                ROOT / "model" / "weights" / "seurat.pt"]
    for cwd, generic_found in ((ROOT, True), (tmp_path, False)):
        res = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, cwd=cwd, timeout=60)
        assert res.returncode == 0, res.stdout + res.stderr
        paths, missing = res.stdout.splitlines()
        assert [Path(p).resolve() for p in paths.split()] == expected, (cwd, paths)
        # in the repository root the folders themselves are on sys.path (the current directory); nowhere else
        assert missing.split() == [str(not generic_found)] * 2, (cwd, missing)
