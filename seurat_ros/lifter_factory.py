"""The one way a `LifterConfig` becomes a lifter: the checkpoint's `WindowPredictor` and a factory
of `StreamingLifter`s around it (a fresh one when the stream restarts). The node and `seurat
replay` both build theirs here; each turns a `LifterBuildError` into its own one-line message.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

from seurat_ros.config import DEFAULTS, LifterConfig
from seurat_ros.errors import CheckpointError, ConfigError


class LifterBuildError(ConfigError):
    """Why a configuration gives no lifter: `kind` is one of "no_model" (the model is not in this
    build), "no_cuda", "checkpoint_missing" (`path` is no file), "checkpoint_bad" (`path` could not
    be loaded), "fusion" (the fusion's parameters), "config" (a value the lifter rejects);
    str(): the one-line detail."""

    def __init__(self, kind: str, detail: str, path: str = "") -> None:
        super().__init__(detail)
        self.kind = kind
        self.path = path


def explain(exc: LifterBuildError, messages: dict[str, str], checkpoint: str) -> str:
    """`exc` as one line in a tool's words: `messages[exc.kind]` formatted with the checkpoint's
    path (`path`), the name the user gave it (`checkpoint`) and the detail (`detail`); the
    detail alone for kinds without a message."""
    template = messages.get(exc.kind)
    return template.format(path=exc.path, checkpoint=checkpoint, detail=exc) if template else str(exc)


def fusion_params(depth_source: str = DEFAULTS.depth_source, depth_noise: float = DEFAULTS.depth_noise,
                  ratio_noise: float = DEFAULTS.ratio_noise) -> Any:
    """The causal fusion's noise levels: the fitted preset of `depth_source` with the overrides
    that are > 0."""
    from seurat_ros.model.lifting.fusion import FusionParams

    return FusionParams.preset(depth_source, depth_noise=depth_noise, ratio_noise=ratio_noise)


class LifterFactory:
    """Makes StreamingLifters (a fresh one when the stream restarts) around one shared predictor."""

    def __init__(self, predictor: Any, config: LifterConfig = DEFAULTS, checkpoint: str = "",
                 fusion: Any = None) -> None:
        self.predictor = predictor
        self.config = config
        self.checkpoint = checkpoint  # the file the weights came from
        self.fusion = fusion          # the causal fusion's noise levels (seurat_ros.model.lifting.fusion.FusionParams)

    def __call__(self) -> Any:
        from seurat_ros.model.lifting.streaming import StreamingLifter

        c = self.config
        return StreamingLifter(self.predictor, window=c.window, stride=c.stride, grid=c.support_grid, metric=c.metric,
                               fusion=self.fusion, anchor=c.chain_anchor)


def build_lifter(config: LifterConfig) -> LifterFactory:
    """The factory of StreamingLifters for `config` (values already validated), sharing the
    checkpoint's WindowPredictor; LifterBuildError with a one-line reason."""
    try:
        from seurat_ros.model.lifting.predictor import WindowPredictor, resolve_precision
        from seurat_ros.model.shipped import default_weights
    except ImportError as exc:
        raise LifterBuildError("no_model", f"the model is not available in this build ({exc})") from None
    import torch

    if config.threads > 0:
        torch.set_num_threads(config.threads)
    if config.device == "cuda" and not torch.cuda.is_available():
        raise LifterBuildError("no_cuda", "torch sees no CUDA device")
    checkpoint = config.checkpoint or str(default_weights())
    if not Path(checkpoint).is_file():
        raise LifterBuildError("checkpoint_missing", f"checkpoint not found: {checkpoint}", checkpoint)
    try:
        predictor = WindowPredictor.from_checkpoint(checkpoint, device=config.device,
                                                    precision=resolve_precision(config.precision, config.device),
                                                    symmetric=config.symmetric, iters=config.iterations or None,
                                                    still_reference=config.still_reference_flag(),
                                                    background_reference=config.background_reference,
                                                    background_rotation=config.background_rotation)
    except CheckpointError as exc:
        raise LifterBuildError("checkpoint_bad", str(exc), checkpoint) from None
    except Exception as exc:  # noqa: BLE001 - any unusable checkpoint is a one-line error
        raise LifterBuildError("checkpoint_bad", f"{type(exc).__name__}: {exc}", checkpoint) from None
    try:
        fusion = fusion_params(config.depth_source, config.depth_noise, config.ratio_noise)
    except (ValueError, OSError) as exc:
        raise LifterBuildError("fusion", f"fusion parameters: {exc}") from None
    make = LifterFactory(predictor, config, checkpoint, fusion)
    try:
        make()  # values the lifter rejects fail here, at start-up
    except ValueError as exc:
        raise LifterBuildError("config", str(exc)) from None
    return make
