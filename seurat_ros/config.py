"""`LifterConfig`: the one specification of every lifter / node parameter.

Each parameter is one field below: its default, its range (numbers) or choices (strings), its
description and whether it is dynamic (can be set while the node runs). Everything else is
generated from it: the node's parameter declarations and run-time validation
(`seurat_ros.node`), `PipelineConfig`'s defaults and checks (`seurat_ros.pipeline`), the options
of `seurat replay` and the lifter options of `seurat perf` (`add_arguments`), the launch file's
arguments (`launch/lifter.launch.py` imports this module) and `config/lifter.yaml`
(`render_params_yaml`; a test keeps the file equal to it).

This module imports nothing of the node, rclpy or torch: the core, the commands and the launch
file all read it.
"""
from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping

from seurat_ros.errors import ConfigError

#: values of `precision` ("auto" and seurat_ros.model.lifting.predictor.WindowPredictor.PRECISIONS)
PRECISION_CHOICES = ("auto", "fp32", "bf16", "bf16_weights")
#: values of `still_reference`: as the checkpoint was trained (`ModelConfig.still_reference`), on, off
STILL_REFERENCE_CHOICES = ("auto", "on", "off")
#: values of `points_filter`: which tracks of a frame `points` carries
POINTS_FILTERS = ("all", "visible")
#: the paper's supporting grid side (24 x 24): the bench's `seurat` row (the paper's configuration) and
#: the offline reference; the node's is `LifterConfig.support_grid`
PAPER_SUPPORT_GRID = 24
#: the node's values of `metric` (seurat replay also offers the lifter's others, for comparison)
NODE_METRICS = ("causal", "none")


def _param(default: Any, text: str, range: tuple | None = None, choices: tuple | None = None,
           dynamic: bool = False) -> Any:
    return field(default=default, metadata={"text": text, "range": range, "choices": choices, "dynamic": dynamic})


@dataclass(frozen=True)
class LifterConfig:
    """Every parameter of the lifter node (and of `seurat replay`'s lifter), at its default."""

    window: int = _param(8, "frames per sliding window (W)", (2, 64))
    stride: int = _param(4, "frames between window starts (S), 1..window", (1, 64))
    #: the model's answer for a window's first frame carries a bias of its own; chained through that
    #: frame (the paper's Eq. 9, a = 0) it adds up window after window. Through frames 1 or 2 static
    #: points drift about half as much, but moving cameras score lower and the depth jitters more at
    #: window joins (model/ablations/README.md, "Chain anchor"): 0 stays the default
    chain_anchor: int = _param(0, "window frame a through which the windows are chained: frame stride + a of a "
                                  "window is frame a of the next (0: the paper's, each window's first frame; 1-2 "
                                  "halve the drift of static points, cost accuracy and smoothness on moving "
                                  "cameras); at most window - 1 - stride, a larger value acts as that", (0, 63))
    #: the paper uses 24 x 24; the shipped model is trained on grids drawn from 16..24, and 16 x 16
    #: costs about two thirds of the model time and under half of the Lucas-Kanade time of 24 x 24
    #: (docs/perf.md; `seurat bench --extra NAME=CKPT,grid=24` compares the accuracy)
    support_grid: int = _param(16, "supporting grid size (grid x grid tracks; the paper uses 24; 16 costs about two "
                                   "thirds of its model time)", (1, 128))
    #: the shipped model is trained with 1 (earlier models with 4, a loss on every iteration); each
    #: iteration costs about the same model time (docs/perf.md; `seurat bench --extra NAME=CKPT,iters=4` compares)
    iterations: int = _param(1, "refinement iterations of the model at inference; 0: the checkpoint's own (the "
                                "shipped model is trained with 1; each iteration costs about the same)", (0, 16))
    device: str = _param("cpu", "torch device for the model", choices=("cpu", "cuda"))
    precision: str = _param("auto", "model arithmetic: auto (bfloat16 weights on a CPU with AMX/AVX512-BF16, else "
                                    "float32), fp32, bf16 (autocast) or bf16_weights", choices=PRECISION_CHOICES)
    symmetric: bool = _param(False, "also run every window time-reversed and average (more accurate on near-static "
                                    "cameras, twice the model time)", dynamic=True)
    #: the model's output minus its output for the same window with every track held at its first
    #: position: where nothing moves there is no depth change, whatever the weights' bias (on the real
    #: clip pstudio the median drift of static points drops 2-3 fold, docs/real_clips.md)
    still_reference: str = _param("auto", "subtract the model's answer for the window held still (nothing moves: no "
                                          "depth change): auto (as the checkpoint was trained), on or off; on costs "
                                          "twice the model time", choices=STILL_REFERENCE_CHOICES, dynamic=True)
    #: in a window whose supporting tracks show no camera motion, subtract from each query the depth
    #: change the model gives the still supports near it (or, for a query occluded in the window,
    #: itself held still): a still camera's background keeps its depth; under a camera that only
    #: turns (one rotation per frame, fitted with the camera's intrinsics, maps the supports),
    #: subtract the model's error on the supports the rotations map, whose depth ratios are
    #: geometry; a track that passes the
    #: background's own test (within the still-track limit of where the background takes it in every
    #: frame it is seen, at least two) takes the background's depth ratio; windows of a camera that travels are
    #: untouched (`WindowPredictor`; on pstudio the static points' drift drops ~40-fold,
    #: docs/real_clips.md)
    background_reference: bool = _param(True, "under a still or only turning camera, subtract the model's error on "
                                              "the background near each track (still: no depth change; turning: the "
                                              "rotation's, fitted with the camera's intrinsics), and give a track "
                                              "that moves as the background does the "
                                              "background's depth ratio; decodes up to 128 supports, and each track "
                                              "occluded in the window as the background would move it, as extra queries",
                                              dynamic=True)
    #: under a camera that only turns, the rotations are fitted through camera_info's K: 3 parameters
    #: instead of a homography's 8, so far less noisy, but only as right as K (an assumed field of
    #: view can be far off; a window whose turn another focal length explains better falls back to
    #: the homographies, a small turn may not tell: `rotation.intrinsics_fit`)
    background_rotation: bool = _param(True, "under a turning camera, fit one rotation per frame with camera_info's "
                                             "intrinsics before a homography: far less noisy, but it trusts K; turn "
                                             "off when camera_info is not calibrated (an assumed field of view)",
                                       dynamic=True)
    threads: int = _param(0, "torch CPU threads; 0: torch's default", (0, 256))
    checkpoint: str = _param("", "model checkpoint path; empty: the weights shipped in the package")
    metric: str = _param("causal", "metric depth from `depth`: causal (the ratios fused frame by frame with the "
                                   "depth source), or none", choices=NODE_METRICS)
    depth_source: str = _param("mono", "kind of `depth`, picks the fusion's fitted noise levels: mono (a monocular "
                                       "depth network: scale flicker, smooth errors) or camera (a depth camera)",
                               choices=("mono", "camera"))
    depth_noise: float = _param(0.0, "variance of a depth sample's log error after the frame's global scale; 0: the "
                                     "depth_source preset's", (0.0, 10.0))
    ratio_noise: float = _param(0.0, "variance of one frame's log depth-ratio increment error; 0: the preset's",
                                (0.0, 10.0))
    qos_reliability: str = _param("best_effort", "reliability of the input subscriptions (sensor-data QoS by "
                                                 "default)", choices=("best_effort", "reliable"))
    qos_depth: int = _param(10, "history depth of the input subscriptions", (1, 1000))
    max_tracks: int = _param(4096, "query tracks per frame; larger clouds are skipped", (1, 1 << 20), dynamic=True)
    max_pending: int = _param(8, "incomplete frames held while waiting for their messages", (1, 1024))
    queue_size: int = _param(16, "frames queued for the model; beyond, the oldest are dropped", (1, 4096),
                             dynamic=True)
    use_image_support: bool = _param(True, "track a supporting grid on `image` when `support_tracks` is not "
                                           "published")
    diagnostics_period: float = _param(1.0, "seconds between /diagnostics messages", (0.05, 60.0), dynamic=True)
    sync_slop: float = _param(0.0, "seconds within which `depth` and `image` are matched to a frame's stamp (0: "
                                   "exact)", (0.0, 1.0))
    flush_after: float = _param(1.0, "seconds without input after which the frames still waiting are published "
                                     "(the stream ends there; the next frame starts a new chain); 0: never",
                                (0.0, 3600.0))
    diagnostics_window: float = _param(5.0, "seconds of the sliding window that /diagnostics levels and rates "
                                            "come from", (0.5, 600.0))
    stale_after: float = _param(3.0, "/diagnostics is ERROR when input stops for this many seconds once it has "
                                     "started", (0.1, 3600.0))
    intrinsics: str = _param("p", "fx, fy, cx, cy from camera_info's p (rectified images, the ROS convention; k "
                                  "where p is all zero) or k", choices=("p", "k"))
    strict_frame_id: bool = _param(True, "ignore a depth or image whose frame_id differs from camera_info's "
                                         "(counted); false: count and warn but use it", dynamic=True)
    points_filter: str = _param("all", "tracks in `points`: all (every track with a metric depth estimate) or "
                                       "visible (those that are also visible at the frame)", choices=POINTS_FILTERS,
                                dynamic=True)

    def validate(self, names: Iterable[str] | None = None) -> None:
        """ConfigError (a ValueError) with a one-line reason for the first unusable value (of `names`, default all)."""
        for name in PARAMS if names is None else names:
            why = check_value(name, getattr(self, name))
            if why:
                raise ConfigError(why)
        if (names is None or "stride" in names) and self.stride > self.window:
            raise ConfigError(f"stride={self.stride} must be in 1..window ({self.window})")

    def still_reference_flag(self) -> bool | None:
        """`still_reference` as `WindowPredictor` takes it: None (the checkpoint's), True or False."""
        return {"auto": None, "on": True, "off": False}[self.still_reference]

    def replace(self, **changes: Any) -> "LifterConfig":
        return dataclasses.replace(self, **changes)


@dataclass(frozen=True)
class Param:
    """One parameter of `LifterConfig` (generated from its field)."""

    name: str
    type: type
    default: Any
    text: str
    range: tuple | None
    choices: tuple | None
    dynamic: bool

    def bounds_text(self) -> str:
        """'[2..64]', '[0.0..10.0]', '[cpu | cuda]', or '' (as the params file's comments show them)."""
        if self.range is not None:
            return f"[{self.range[0]}..{self.range[1]}]"
        if self.choices is not None:
            return "[" + " | ".join(self.choices) + "]"
        return ""


#: name -> Param, in declaration order
PARAMS: dict[str, Param] = {f.name: Param(f.name, type(f.default), f.default, f.metadata["text"], f.metadata["range"],
                                          f.metadata["choices"], f.metadata["dynamic"])
                            for f in dataclasses.fields(LifterConfig)}
#: parameters that can be changed while the node runs; the others fix the model, the windows, the
#: QoS or the synchroniser and are read-only
DYNAMIC: tuple[str, ...] = tuple(n for n, p in PARAMS.items() if p.dynamic)
#: every parameter at its default
DEFAULTS = LifterConfig()


def _number(v: Any) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def check_value(name: str, value: Any) -> str | None:
    """A one-line reason why `value` is not usable for parameter `name` (type, range, choices), or None."""
    p = PARAMS[name]
    if p.type is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if type(value) is not p.type:
        return f"{name} must be of type {p.type.__name__}, got {type(value).__name__}"
    if p.range is not None and not p.range[0] <= value <= p.range[1]:
        return f"{name}={_number(value)} must be in {_number(p.range[0])}..{_number(p.range[1])}"
    if p.choices is not None and value not in p.choices:
        return f"{name}='{value}' must be one of: {', '.join(p.choices)}"
    return None


def check_choice(name: str, value: Any) -> str | None:
    """The node's one-line reason why `value` is not one of the choices of string parameter `name`, or None."""
    p = PARAMS[name]
    if p.choices is not None and value not in p.choices:
        return f"parameter '{name}'='{value}' must be one of: {', '.join(p.choices)}"
    return None


# ------------------------------------------------------------------------------ the params file
def render_params_yaml() -> str:
    """The text of `config/lifter.yaml`: every parameter at its default with its description."""
    lines = [
        "# Parameters of the lifter (ros2 run seurat_ros lifter --ros-args --params-file lifter.yaml,",
        "# or the launch file's params_file argument). '/**' matches the node in any namespace.",
        "# These are the node's defaults; marked (dynamic) can also be set while it runs",
        "# (ros2 param set /cam/lifter max_tracks 2000); the others are read at start-up.",
        "# Generated from seurat_ros/config.py (python -m seurat_ros.config > config/lifter.yaml).",
        "/**:",
        "  ros__parameters:",
    ]
    for p in PARAMS.values():
        notes = " ".join(x for x in (p.bounds_text(), "(dynamic)" if p.dynamic else "") if x)
        lines.append(f"    # {p.text}" + (f" {notes}" if notes else ""))
        if p.type is bool:
            value = "true" if p.default else "false"
        elif p.type is str:
            value = f'"{p.default}"'
        else:
            value = repr(p.default)
        lines.append(f"    {p.name}: {value}")
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------ command lines
def flag_of(name: str) -> str:
    """The command-line option of parameter `name`: --support-grid; a boolean that is true by
    default is switched off with --no-...: --no-strict-frame-id, --no-image-support."""
    p = PARAMS[name]
    stem = name.removeprefix("use_").replace("_", "-")
    return f"--no-{stem}" if p.type is bool and p.default else f"--{stem}"


def add_arguments(parser: argparse.ArgumentParser, names: Iterable[str], *, flags: Mapping[str, str] | None = None,
                  dests: Mapping[str, str] | None = None, choices: Mapping[str, tuple] | None = None,
                  helps: Mapping[str, str] | None = None, defaults: Mapping[str, Any] | None = None,
                  what: str = "the node's") -> None:
    """Options for the parameters `names`, each `flag_of(name)` (or `flags[name]`) with the spec's
    default, choices and description; `dest` is the parameter's name unless `dests` renames it.
    `helps[name]` replaces the generated help, `choices` / `defaults` override the spec's."""
    flags, dests, choices, helps, defaults = (dict(x or {}) for x in (flags, dests, choices, helps, defaults))
    for name in names:
        p = PARAMS[name]
        flag = flags.get(name, flag_of(name))
        dest = dests.get(name, name)
        default = defaults.get(name, p.default)
        text = helps.get(name)
        if p.type is bool:
            if text is None:
                text = (f"as {what} `{name}:=false` (the parameter, true by default: {p.text})" if p.default
                        else f"as {what} `{name}:=true` (the parameter: {p.text})")
            parser.add_argument(flag, dest=dest, action="store_false" if p.default else "store_true", help=text)
            continue
        allowed = choices.get(name, p.choices)
        if text is None:
            shown = "" if default == "" else f" (default {default})"
            bounds = f" [{_number(p.range[0])}..{_number(p.range[1])}]" if p.range is not None else ""
            text = f"as {what} `{name}` parameter: {p.text}{bounds}{shown}"
        metavar = None if allowed else {int: "N", float: "X"}.get(p.type, name.upper())
        parser.add_argument(flag, dest=dest, type=p.type, default=default, choices=allowed, help=text, metavar=metavar)


def from_args(args: argparse.Namespace, names: Iterable[str], dests: Mapping[str, str] | None = None,
              base: LifterConfig = DEFAULTS) -> LifterConfig:
    """`base` with the parameters `names` taken from parsed options (as `add_arguments` made them)."""
    dests = dict(dests or {})
    return base.replace(**{n: getattr(args, dests.get(n, n)) for n in names if hasattr(args, dests.get(n, n))})


if __name__ == "__main__":
    print(render_params_yaml(), end="")
