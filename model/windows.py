"""Compatibility imports: the lifting core now lives in `seurat_ros.model.lifting` (one module per
concern) and `seurat_ros.model.geometry`. Import from there; this module only re-exports the public
names it used to define, for scripts written against earlier versions.
"""
from __future__ import annotations

from seurat_ros.model.geometry import bilinear_sample, lift_points
from seurat_ros.model.lifting.chaining import (advance_chain, chain_windows, check_window_stride, decided_window,
                                               link_index, num_windows, ratio_at, start_chain)
from seurat_ros.model.lifting.offline import known_mask, window_log_ratios
from seurat_ros.model.lifting.predictor import (Predictor, WindowPredictor, cpu_has_fast_bf16, keep_freed_memory,
                                                resolve_precision)
from seurat_ros.model.lifting.scale import CausalScaler, scale_causal, scale_offline, visible_runs
from seurat_ros.model.lifting.streaming import (MAX_PIXELS, MAX_TRACKS, METRICS, FrameInput, FrameOutput,
                                                StreamingLifter, validate_frame)
from seurat_ros.model.lifting.support import fill_empty_cells, prepare_support, prepare_window, select_support_grid

__all__ = ["bilinear_sample", "lift_points", "advance_chain", "chain_windows", "check_window_stride",
           "decided_window", "link_index", "num_windows", "ratio_at", "start_chain", "known_mask",
           "window_log_ratios", "Predictor", "WindowPredictor", "cpu_has_fast_bf16", "keep_freed_memory",
           "resolve_precision", "CausalScaler", "scale_causal", "scale_offline", "visible_runs", "MAX_PIXELS",
           "MAX_TRACKS", "METRICS", "FrameInput", "FrameOutput", "StreamingLifter", "validate_frame",
           "fill_empty_cells", "prepare_support", "prepare_window", "select_support_grid"]
