"""`seurat perf`: the speed benchmark (model latency, FLOPs and efficiency, replay throughput,
live-node latency over DDS, memory growth). All numbers come from one run on this machine.

Sections (each a pure-ish function returning plain dicts, so the JSON is the table):
  latency   per-window latency of the window predictor for N query tracks (W frames, a
            grid x grid supporting grid, every refinement iteration), float32 and bfloat16
            autocast, the shipped `WindowPredictor` and its `fast` path (`SeuratNet.encode_support` once)
  flops     matmul FLOPs of one window, analytic (from the config) and counted
            (`torch.utils.flop_counter.FlopCounterMode`; both `seurat_ros.model.flops`),
            achieved GFLOP/s, fraction of a large matmul's GFLOP/s in the same dtype
  replay    frames/s of `seurat replay` on a 30 Hz `seurat synth` bag (support from
            /support_tracks; and LK-tracked from /image)
  node      the `lifter` node's stamp-to-receipt latency over DDS at 30 Hz
  memory    peak RSS and RSS growth of the pipeline over a long looped synthetic stream

Shapes: N queries, M = grid^2 supporting tracks, W window frames, C hidden, H heads.
"""
from __future__ import annotations

from seurat_ros.model.flops import block_flops, counted_flops, window_flops  # noqa: F401 - the FLOP formula
from seurat_ros.perf.core import (  # noqa: F401 - the public names of seurat_ros.perf
    DTYPES, MAX_FRAMES, MAX_QUERIES, ModelUnderTest, PREDICTORS, PerfOptions, SECTIONS, default_variant,
    fit_linear, load_average, load_model_under_test, machine_info, make_predictor, peak_rss_mb,
    percentile_stats, rss_mb, synthetic_window, time_calls, time_round_robin, variants)
from seurat_ros.perf.model_sections import (  # noqa: F401 - the public names of seurat_ros.perf
    flops_section, latency_section, matmul_call, speedups_section)
from seurat_ros.perf.stream_sections import (  # noqa: F401 - the public names of seurat_ros.perf
    make_synth_bag, memory_in_child, memory_section, node_section, replay_once, replay_section)
from seurat_ros.perf.report import (  # noqa: F401 - the public names of seurat_ros.perf
    LATENCY_LIMITS_MS, Target, format_table, run_perf, targets)
