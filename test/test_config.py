"""One lifter configuration (`seurat_ros.config`): every place that shows a parameter's default,
range or description agrees with the spec - the node's declarations, `seurat replay`'s and `seurat
perf`'s options, the launch file, the params file, `PipelineConfig` and the lifter; the core does
not import the node; a frame's `meta` travels through the lifter untouched."""
from __future__ import annotations

import argparse
import importlib.util
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from seurat_ros import config as C

ROOT = Path(__file__).resolve().parents[1]


def test_spec_defaults_are_the_documented_ones():
    d = C.DEFAULTS
    assert (d.window, d.stride, d.support_grid, d.iterations, d.device, d.precision, d.metric) == \
        (8, 4, 16, 1, "cpu", "auto", "causal")
    assert C.DYNAMIC == ("symmetric", "still_reference", "background_reference", "background_rotation", "max_tracks",
                         "queue_size", "diagnostics_period", "strict_frame_id", "points_filter")
    for p in C.PARAMS.values():
        assert type(p.default) is p.type and p.text, p.name
        assert C.check_value(p.name, p.default) is None, p.name
        assert p.range is None or p.type in (int, float), p.name
        assert p.choices is None or p.type is str, p.name
    C.DEFAULTS.validate()


def test_spec_checks_ranges_choices_and_stride():
    assert C.check_value("window", 65) == "window=65 must be in 2..64"
    assert C.check_value("sync_slop", 2) == "sync_slop=2 must be in 0..1"
    assert C.check_value("points_filter", "some") == "points_filter='some' must be one of: all, visible"
    assert C.check_value("window", "8") is not None
    with pytest.raises(ValueError, match=r"stride=9 must be in 1..window \(8\)"):
        C.DEFAULTS.replace(stride=9).validate()


def test_choices_agree_with_the_code_that_uses_them():
    import seurat_ros.msg_adapters as ma
    from seurat_ros.model.lifting.predictor import WindowPredictor
    from seurat_ros.model.lifting.streaming import METRICS

    assert C.PARAMS["intrinsics"].choices == tuple(ma.INTRINSICS_SOURCES)
    assert C.PARAMS["precision"].choices == ("auto",) + tuple(WindowPredictor.PRECISIONS)
    assert set(C.PARAMS["metric"].choices) <= set(METRICS)


def test_params_file_is_generated_from_the_spec():
    import yaml

    text = (ROOT / "config" / "lifter.yaml").read_text()
    assert text == C.render_params_yaml(), "regenerate: python -m seurat_ros.config > config/lifter.yaml"
    values = yaml.safe_load(text)["/**"]["ros__parameters"]
    assert values == {n: p.default for n, p in C.PARAMS.items()}
    assert all(type(values[n]) is p.type for n, p in C.PARAMS.items())


class _FakeNode:
    """What `declare_parameters` uses of an rclpy node: the overrides and declare_parameter."""

    def __init__(self, overrides: dict | None = None) -> None:
        self._parameter_overrides = dict(overrides or {})
        self.declared: dict = {}

    def declare_parameter(self, name, value, descriptor):
        self.declared[name] = (value, descriptor)
        given = self._parameter_overrides.get(name)
        return types.SimpleNamespace(value=value if given is None else given.value)


def test_node_declarations_are_generated_from_the_spec():
    from seurat_ros.node import declare_parameters

    node = _FakeNode()
    params = declare_parameters(node)
    assert params == C.DEFAULTS
    assert list(node.declared) == list(C.PARAMS)
    for name, (value, d) in node.declared.items():
        p = C.PARAMS[name]
        assert value == p.default and type(value) is p.type, name
        assert d.name == name and d.description == p.text and d.read_only == (not p.dynamic), name
        if p.type is int and p.range:
            assert (d.integer_range[0].from_value, d.integer_range[0].to_value) == p.range, name
        elif p.type is float and p.range:
            r = d.floating_point_range[0]
            assert (r.from_value, r.to_value) == p.range, name
        else:
            assert not d.integer_range and not d.floating_point_range, name
        if p.choices:
            assert d.additional_constraints == "one of: " + ", ".join(p.choices), name


def test_node_unknown_parameter_is_a_one_line_error():
    from rclpy.parameter import Parameter

    from seurat_ros.node import StartupError, declare_parameters

    with pytest.raises(StartupError) as exc:
        declare_parameters(_FakeNode({"windw": Parameter("windw", value=3)}))
    assert str(exc.value) == "unknown parameter 'windw' (did you mean 'window'?)"
    with pytest.raises(StartupError, match="^parameter 'points_filter'='x' must be one of: all, visible$"):
        declare_parameters(_FakeNode({"points_filter": Parameter("points_filter", value="x")}))


def _parse(add, argv):
    p = argparse.ArgumentParser()
    add(p)
    return p.parse_args(argv)


def test_replay_options_are_generated_from_the_spec():
    from seurat_ros.commands import replay as R

    args = _parse(R.add_arguments, ["in", "out"])
    assert R.lifter_config(args) == C.DEFAULTS
    for name in R.LIFTER_OPTIONS:
        assert getattr(args, name) == C.PARAMS[name].default, name
    # the option names of the contract and the earlier ones
    args = _parse(R.add_arguments, ["in", "out", "--window", "6", "--stride", "3", "--checkpoint", "x.pt", "--device",
                                    "cuda", "--support-grid", "8", "--no-image-support", "--no-strict-frame-id",
                                    "--symmetric", "--sync-slop", "0.01", "--metric", "offline", "--iterations", "0"])
    cfg = R.lifter_config(args)
    assert (cfg.window, cfg.stride, cfg.checkpoint, cfg.device, cfg.support_grid) == (6, 3, "x.pt", "cuda", 8)
    assert (cfg.use_image_support, cfg.strict_frame_id, cfg.symmetric, cfg.sync_slop) == (False, False, True, 0.01)
    assert (cfg.metric, cfg.iterations) == ("offline", 0)
    pc = R._pipeline_config(args)
    assert (pc.window, pc.stride, pc.support_grid, pc.use_image_support, pc.blocking, pc.inline) == \
        (6, 3, 8, False, True, True)
    from seurat_ros.errors import SeuratError

    with pytest.raises(SeuratError, match=r"^--iterations 17 must be in 0..16$"):
        R.lifter_config(_parse(R.add_arguments, ["in", "out", "--iterations", "17"]))


def test_perf_lifter_options_are_generated_from_the_spec():
    from seurat_ros.commands import perf as P
    from seurat_ros.perf import PerfOptions

    args = _parse(P.add_arguments, [])
    assert (args.window, args.grid, args.iters) == (C.DEFAULTS.window, C.DEFAULTS.support_grid, C.DEFAULTS.iterations)
    assert (PerfOptions().window, PerfOptions().grid) == (C.DEFAULTS.window, C.DEFAULTS.support_grid)
    opt = P.build_options(_parse(P.add_arguments, ["--window", "6", "--grid", "8", "--iters", "2"]))
    assert (opt.window, opt.grid, opt.iters) == (6, 8, 2)


def _load_launch_file():
    """The launch file with stand-ins for launch / launch_ros (no wheels of them on PyPI)."""
    stubs = {}
    for mod, names in {"launch": ["LaunchDescription"], "launch.actions": ["DeclareLaunchArgument", "OpaqueFunction"],
                       "launch.substitutions": ["LaunchConfiguration"], "launch_ros": [],
                       "launch_ros.actions": ["Node"], "launch_ros.substitutions": ["FindPackageShare"]}.items():
        m = types.ModuleType(mod)
        for n in names:
            setattr(m, n, lambda *a, **kw: (a, kw))
        stubs[mod] = m
    saved = {k: sys.modules.get(k) for k in stubs}
    sys.modules.update(stubs)
    try:
        spec = importlib.util.spec_from_file_location("lifter_launch", ROOT / "launch" / "lifter.launch.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        return mod
    finally:
        for k, v in saved.items():
            if v is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = v


def test_launch_arguments_are_generated_from_the_spec():
    launch = _load_launch_file()
    assert set(launch.ARGS) <= set(C.PARAMS)
    declared = {a[0][0]: a[1] for a in launch.generate_launch_description()[0][0][:-1]}
    for name in launch.ARGS:
        p = C.PARAMS[name]
        # empty: the params file's value (the spec's default, test_params_file_is_generated_from_the_spec)
        assert declared[name]["default_value"] == ""
        assert declared[name]["description"].startswith(p.text), name
        if p.default != "":
            assert f"(node default: {str(p.default).lower() if p.type is bool else p.default})" in \
                declared[name]["description"], name
        text = {bool: "true", int: "3", float: "0.5", str: "x"}[p.type]
        assert type(launch._value(name, text)) is p.type, name
    assert launch._value("use_sim_time", "true") is True


def test_pipeline_config_defaults_are_the_spec():
    from seurat_ros.pipeline import CONFIG_FIELDS, PipelineConfig

    assert PipelineConfig.from_config(C.DEFAULTS) == PipelineConfig()
    for name in CONFIG_FIELDS:
        assert getattr(PipelineConfig(), name) == C.PARAMS[name].default, name
    with pytest.raises(ValueError, match="queue_size=0 must be in 1..4096"):
        PipelineConfig(queue_size=0).validate()


def test_lifter_defaults_are_the_spec():
    from seurat_ros.lifter_factory import LifterFactory
    from seurat_ros.model.lifting.streaming import StreamingLifter

    lifter = StreamingLifter(_ZeroPredictor())
    assert (lifter.window, lifter.stride, lifter.grid, lifter.metric) == \
        (C.DEFAULTS.window, C.DEFAULTS.stride, C.DEFAULTS.support_grid, C.DEFAULTS.metric)
    made = LifterFactory(_ZeroPredictor(), C.DEFAULTS.replace(window=6, stride=2, support_grid=4, metric="none"))()
    assert (made.window, made.stride, made.grid, made.metric) == (6, 2, 4, "none")


def test_the_core_does_not_import_the_node():
    code = "import sys, seurat_ros.pipeline, seurat_ros.lifter_factory; print('seurat_ros.node' in sys.modules)"
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and res.stdout.strip() == "False", res.stderr


# ------------------------------------------------------------------------------ per-frame meta
class _ZeroPredictor:
    def predict(self, q_uv, q_vis, s_uv, s_vis, height, width, K=None):
        return np.zeros(q_uv.shape[:2], np.float32)


def _frame(t: int, meta=None, depth: bool = False):
    from seurat_ros.model.lifting.streaming import FrameInput

    ids = np.arange(5, dtype=np.uint32)
    uv = np.stack([10.0 + ids + t, 20.0 + ids], axis=1).astype(np.float32)
    K = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
    d = np.full((48, 64), 2.0, np.float32) if depth else None
    return FrameInput(1000 + t, K, 48, 64, ids, uv, np.ones(5, bool), depth=d, meta=meta)


@pytest.mark.parametrize("metric", ["causal", "offline", "none"])
def test_meta_travels_from_input_to_output_untouched(metric):
    from seurat_ros.model.lifting.streaming import StreamingLifter

    lifter = StreamingLifter(_ZeroPredictor(), 8, 4, grid=4, metric=metric)
    metas = [object() for _ in range(23)]
    outs = []
    for t, m in enumerate(metas):
        outs += lifter.push(_frame(t, m, depth=True))
        if t == 13:
            lifter.reset_chain()
    outs += lifter.flush()
    assert [o.stamp_ns for o in outs] == [1000 + t for t in range(len(metas))]
    assert all(o.meta is m for o, m in zip(outs, metas))


def test_depth_use_is_the_one_depth_resolution_policy():
    from seurat_ros.model.lifting.streaming import depth_use

    d = np.zeros((48, 64), np.float32)
    assert depth_use(d, 48, 64) == "same"
    assert depth_use(np.zeros((24, 32), np.float32), 48, 64) == "scaled"
    assert depth_use(np.zeros((24, 32), np.float32), 48, 64, other_size=False) is None
    assert depth_use(d, 48, 64, metric="none") is None
    assert depth_use(None, 48, 64) is None


def test_queries_serve_as_support_by_one_rule():
    """The pipeline's query fallback hands the lifter no support: the lifter's rule applies, and
    the offline reference runs the same windows."""
    from seurat_ros.model.lifting.offline import window_log_ratios
    from seurat_ros.model.lifting.support import queries_as_support

    rng = np.random.default_rng(0)
    q_uv = rng.uniform(0, 60, (30, 8, 2)).astype(np.float32)
    q_vis = np.ones((30, 8), bool)
    s_uv, s_vis = queries_as_support(q_uv, q_vis, np.ones(30, bool), 48, 64, 4)
    assert s_uv.shape[1:] == (8, 2) and 0 < s_uv.shape[0] <= 16 and s_vis.shape == s_uv.shape[:2]
    s_uv, _ = queries_as_support(q_uv, q_vis, np.zeros(30, bool), 48, 64, 4)
    assert s_uv.shape[0] == 30                                   # none selectable: all of them

    seen = []

    class Spy(_ZeroPredictor):
        def predict(self, q_uv, q_vis, s_uv, s_vis, height, width, K=None):
            seen.append(s_uv.shape[0])
            return super().predict(q_uv, q_vis, s_uv, s_vis, height, width)

    uv = rng.uniform(5, 40, (12, 30, 2)).astype(np.float32)
    window_log_ratios(Spy(), uv, np.ones((12, 30), bool), np.ones((12, 30), bool), 48, 64, 8, 4, None, 4)
    assert seen and all(0 < m <= 16 for m in seen)


def test_pipeline_hands_the_lifter_no_support_for_the_query_fallback_and_meta_for_the_output():
    import ros_helpers as rh

    import seurat_ros.msg_adapters as ma
    from seurat_ros.frame_parts import FrameMeta
    from seurat_ros.pipeline import LifterPipeline, PipelineConfig

    class Spy:
        def __init__(self):
            self.frames = []

        def push(self, frame):
            self.frames.append(frame)
            return []

        def flush(self):
            return []

        def reset_chain(self):
            pass

    spy = Spy()
    pipe = LifterPipeline(spy, PipelineConfig(blocking=True, inline=True), lambda *a: None, lambda *a: None)
    scene = rh.small_scene(frames=4, render=False)
    for t in range(4):
        for topic, msg in rh.scene_frame_messages(ma.ROSBAGS, scene, t, support=False, depth=False):
            pipe.on_message(topic, msg)
    pipe.close()
    assert len(spy.frames) == 4 and pipe.stats().support_source == "query"
    assert all(f.support_ids is None and f.support_uv is None and f.support_vis is None for f in spy.frames)
    assert all(isinstance(f.meta, FrameMeta) and f.meta.frame_id for f in spy.frames)
