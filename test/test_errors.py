"""One error family (seurat_ros.errors) and the two places that turn it into a line for the user."""
import subprocess
import sys

import pytest

from seurat_ros import cli, errors as E


def test_every_error_is_a_seurat_error_and_keeps_its_builtin_base():
    for cls in (E.ConfigError, E.StartupError, E.MessageError, E.BagError, E.CheckpointError):
        assert issubclass(cls, E.SeuratError), cls
    for cls in (E.ConfigError, E.MessageError, E.CheckpointError):
        assert issubclass(cls, ValueError), cls
    assert E.StartupError("x").exit_code == 2 and E.StartupError("x", exit_code=1).exit_code == 1
    assert str(E.StartupError("no rclpy", 1)) == "no rclpy"


def test_the_old_homes_of_the_classes_are_the_same_classes():
    import seurat_ros.msg_adapters as ma
    from seurat_ros import node
    from seurat_ros.msg_adapters import errors as ma_errors

    assert ma.MessageError is E.MessageError is ma_errors.MessageError
    assert node.StartupError is E.StartupError


def test_errors_module_imports_nothing_heavy():
    code = ("import sys, seurat_ros.errors, seurat_ros.msg_adapters; "
            "bad = [m for m in ('torch', 'rclpy', 'cv2', 'rosbags') if m in sys.modules]; print(bad); sys.exit(bool(bad))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr


def test_message_errors_from_the_adapters_are_seurat_errors():
    import seurat_ros.msg_adapters as ma

    with pytest.raises(E.SeuratError):
        ma.stamp_to_ns(object())


def test_bag_errors(tmp_path):
    from seurat_ros.bagio import BagReader

    with pytest.raises(E.BagError, match="no such file"):
        BagReader(tmp_path / "missing")
    (tmp_path / "junk.mcap").write_bytes(b"not a bag")
    with pytest.raises(E.BagError, match="not an MCAP file"):
        BagReader(tmp_path / "junk.mcap")


def test_configuration_errors():
    from seurat_ros.model.lifting.fusion import FusionParams

    with pytest.raises(E.ConfigError, match="smoothing"):
        FusionParams(smoothing=2.0)
    with pytest.raises(ValueError, match="depth source kind"):
        FusionParams.preset("lidar")


def test_checkpoint_errors_wrap_the_loader(tmp_path):
    torch = pytest.importorskip("torch")
    from seurat_ros.model.network import PRESETS, SeuratNet, load_model

    with pytest.raises(FileNotFoundError):
        load_model(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(E.CheckpointError, match="cannot read checkpoint"):
        load_model(tmp_path / "junk.pt")
    torch.save({"weights": {}}, tmp_path / "foreign.pt")
    with pytest.raises(E.CheckpointError, match="not a seurat checkpoint"):
        load_model(tmp_path / "foreign.pt")
    torch.save({"model": {}, "config": {"no_such_key": 1}}, tmp_path / "badcfg.pt")
    with pytest.raises(E.CheckpointError, match="does not fit the model: ValueError"):
        load_model(tmp_path / "badcfg.pt")
    cfg = PRESETS["cpu"]
    torch.save({"model": {"nope": torch.zeros(1)}, "config": cfg.to_dict()}, tmp_path / "badw.pt")
    with pytest.raises(ValueError, match="does not fit the model: RuntimeError"):
        load_model(tmp_path / "badw.pt")
    assert isinstance(SeuratNet(cfg), torch.nn.Module)


# ---------------------------------------------------------------------------- the command line
def test_run_guarded_prints_one_line_and_keeps_the_exit_codes(capsys):
    def fail(exc):
        def fn():
            raise exc
        return fn

    assert cli.run_guarded("seurat x", lambda: None) == 0
    assert cli.run_guarded("seurat x", lambda: 3) == 3
    for exc in (E.SeuratError("bad input"), E.MessageError("bad input"), E.BagError("bad input"),
                E.CheckpointError("bad input"), E.ConfigError("bad input")):
        assert cli.run_guarded("seurat x", fail(exc)) == 1
        assert capsys.readouterr().err == "seurat x: error: bad input\n"
    assert cli.run_guarded("seurat x", fail(KeyboardInterrupt())) == 130
    assert capsys.readouterr().err == "seurat x: interrupted\n"
    with pytest.raises(ZeroDivisionError):  # a bug keeps its traceback
        cli.run_guarded("seurat x", fail(ZeroDivisionError()))


def test_cli_main_reports_a_command_error_in_one_line(tmp_path, capsys):
    rc = cli.main(["eval", str(tmp_path / "nope"), "--gt", str(tmp_path / "nope2")])
    err = capsys.readouterr().err
    assert rc == 1 and err.startswith("seurat eval: error: ") and err.count("\n") == 1, err


def test_drift_uses_the_same_translation(tmp_path, capsys):
    from seurat_ros import drift

    assert drift.main([str(tmp_path / "missing")]) == 1
    err = capsys.readouterr().err
    assert err == f"seurat_ros.drift: error: bag {tmp_path / 'missing'}: no such file or directory\n"


# ---------------------------------------------------------------------------- the node
def test_node_main_is_the_one_place_for_start_up_errors(monkeypatch, capsys):
    from seurat_ros import node

    def run(argv):
        raise E.StartupError("rclpy is not available (test)", exit_code=1)

    monkeypatch.setattr(node, "_run", run)
    assert node.main(["lifter"]) == 1
    assert capsys.readouterr().err == "lifter: error: rclpy is not available (test)\n"
    monkeypatch.setattr(node, "_run", lambda argv: (_ for _ in ()).throw(E.StartupError("parameter 'x' bad")))
    assert node.main(["lifter"]) == 2
    assert capsys.readouterr().err == "lifter: error: parameter 'x' bad\n"
