"""`seurat perf`'s targets, its text table and the run of every section (`run_perf`).
"""
from __future__ import annotations

import math
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Iterable

from seurat_ros.errors import SeuratError
from seurat_ros.perf.core import DTYPES, PerfOptions, SECTIONS, load_average, load_model_under_test, machine_info, peak_rss_mb, variants
from seurat_ros.perf.model_sections import flops_section, latency_section, speedups_section
from seurat_ros.perf.stream_sections import memory_in_child, node_section, replay_section

# ============================================================================ targets and the table
@dataclass
class Target:
    name: str
    value: float | None
    limit: float
    better: str                 # "<=" or ">=" or "<"
    passed: bool | None = None

    def evaluate(self) -> "Target":
        v = self.value
        if v is None or not math.isfinite(v):
            self.passed = None
        elif self.better == "<=":
            self.passed = v <= self.limit
        elif self.better == "<":
            self.passed = v < self.limit
        else:
            self.passed = v >= self.limit
        return self


def _best(rows: Iterable[dict[str, Any]], key: str, pick: Callable[..., Any], **where: Any) -> dict[str, Any] | None:
    sel = [r for r in rows if all(r.get(k) == v for k, v in where.items())]
    return pick(sel, key=lambda r: r[key]) if sel else None


#: (queries, per-window latency limit in ms) of the issue's targets
LATENCY_LIMITS_MS: tuple[tuple[int, float], ...] = ((1000, 133.0), (10000, 1000.0))


def targets(res: dict[str, Any]) -> list[Target]:
    """The issue's targets, evaluated on the best configuration measured."""
    out: list[Target] = []
    lat = res.get("latency", {}).get("rows", [])
    paper = res.get("latency", {}).get("paper_grid_rows", [])
    for n, limit in LATENCY_LIMITS_MS:
        r = _best(lat, "median_ms", min, queries=n)
        out.append(Target(f"window latency, {n} queries (median ms, best: {r['predictor']} {r['dtype']})" if r
                          else f"window latency, {n} queries (median ms)", r["median_ms"] if r else None, limit, "<="))
    eff = res.get("flops", {}).get("efficiency", [])
    node = res.get("machine", {}).get("node_default")
    if node:
        r = _best(eff, "fraction_of_matmul", max, dtype=node["dtype"], predictor=node["predictor"])
        if r is not None:
            out.append(Target(f"node default (precision auto = {node['predictor']} {node['dtype']}): fraction of its "
                              f"dtype's matmul ceiling, 1000 queries", r["fraction_of_matmul"], 0.30, ">="))
        r = _best(lat, "median_ms", min, queries=1000, dtype=node["dtype"], predictor=node["predictor"])
        if r is not None:
            out.append(Target(f"node default ({node['predictor']} {node['dtype']}): window latency, 1000 queries "
                              f"(median ms)", r["median_ms"], 133.0, "<="))
        for n, limit in LATENCY_LIMITS_MS:
            r = _best(paper, "median_ms", min, queries=n)
            if r is not None:
                out.append(Target(f"node default at the paper's {math.isqrt(r['support'])}^2 grid: window latency, {n} "
                                  f"queries (median ms)", r["median_ms"], limit, "<="))
        still = res.get("latency", {}).get("still_camera_rows", [])
        for n, limit in LATENCY_LIMITS_MS:
            r = _best(still, "median_ms", min, queries=n)
            if r is not None:
                out.append(Target(f"node default on a still camera's window (background reference): window latency, "
                                  f"{n} queries (median ms)", r["median_ms"], limit, "<="))
    for dtype in DTYPES:
        r = _best(eff, "fraction_of_matmul", max, dtype=dtype)
        if r is not None:
            out.append(Target(f"fraction of the {dtype} matmul ceiling, 1000 queries (best: {r['predictor']})",
                              r["fraction_of_matmul"], 0.30, ">="))
    rep = res.get("replay", {}).get("rows", [])
    r = _best(rep, "fps", max, input="support_tracks")
    out.append(Target(f"replay frames/s, 1000 queries, /support_tracks (best: {r['predictor']} {r['dtype']})" if r
                      else "replay frames/s, /support_tracks", r["fps"] if r else None, 30.0, ">="))
    r = _best(rep, "fps", max, input="image (LK)")
    out.append(Target(f"replay frames/s, 1000 queries, LK on /image ({r['predictor']} {r['dtype']})" if r
                      else "replay frames/s, LK on /image", r["fps"] if r else None, 30.0, ">="))
    mem = res.get("memory", {})
    out.append(Target(f"RSS growth frame {res.get('options', {}).get('mem_first', '?')} -> "
                      f"{res.get('options', {}).get('mem_frames', '?')}", mem.get("growth"), 0.05, "<"))
    return [t.evaluate() for t in out]


def _fmt(v: Any, spec: str = ".1f") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return format(v, spec)


def format_table(res: dict[str, Any]) -> str:
    """The human-readable report of a result dict."""
    L: list[str] = []
    m = res.get("machine", {})
    L.append(f"seurat perf  {m.get('cpu', '?')}  torch {m.get('torch', '?')}  threads {m.get('torch_threads')}  "
             f"load {m.get('load_average_start')} -> {m.get('load_average_end')}  model: {res.get('model', {}).get('source')}")
    if "avx512_bf16" in m:
        nd = m.get("node_default") or {}
        L.append(f"  CPU: AMX-BF16 {'yes' if m.get('amx_bf16') else 'no'}, AVX512-BF16 "
                 f"{'yes' if m.get('avx512_bf16') else 'no'}, AVX512F {'yes' if m.get('avx512f') else 'no'}; "
                 f"the node's precision:=auto runs {nd.get('predictor')} {nd.get('dtype')} here")
    lat = res.get("latency")
    if lat:
        L.append("")
        L.append(f"per-window latency (W={res['options']['window']}, support {res['options']['grid']}^2, "
                 f"{lat['iters']} iteration{'s' if lat['iters'] != 1 else ''})")
        L.append(f"  {'predictor':<9} {'dtype':<9} {'N':>6} {'median ms':>10} {'p90 ms':>9} {'fit ms':>9} {'runs':>5}")

        def row_line(r: dict[str, Any]) -> str:
            return (f"  {r['predictor']:<9} {r['dtype']:<9} {r['queries']:>6} {_fmt(r['median_ms']):>10} "
                    f"{_fmt(r['p90_ms']):>9} {_fmt(r['fit_ms']):>9} {r['n']:>5}")
        L.extend(row_line(r) for r in lat["rows"])
        if lat.get("paper_grid_rows"):
            L.append(f"  the node's default configuration at the paper's {lat['paper_grid']}^2 grid "
                     f"({lat['paper_grid'] ** 2} supporting tracks):")
            L.extend(row_line(r) for r in lat["paper_grid_rows"])
        if lat.get("still_camera_rows"):
            L.append("  the node's default configuration on a still camera's window (background_reference decodes the "
                     "still supports and the occluded queries too):")
            L.extend(row_line(r) for r in lat["still_camera_rows"])
        for k, f in lat["fit"].items():
            L.append(f"  fit {k:<18} fixed {_fmt(f['fixed_ms'])} ms + {_fmt(f['per_query_us'], '.2f')} us/query")
        for d, s in lat.get("support_only", {}).items():
            L.append(f"  supporting branch alone (fast path, {d}): {_fmt(s['median_ms'])} ms")
    fl = res.get("flops")
    if fl:
        L.append("")
        L.append(f"FLOPs of one window (N={fl['queries']}, M={fl['support']}, W={fl['window']}, {fl['iters']} iteration{'s' if fl['iters'] != 1 else ''})")
        for p, d in fl["paths"].items():
            rel = d["relative_difference"]
            L.append(f"  {p:<8} analytic {_fmt(d['analytic_gflop'], '.2f')} GFLOP, FlopCounterMode "
                     f"{_fmt(d['counted_gflop'], '.2f')} GFLOP (diff {_fmt(None if rel is None else 100 * rel, '.2f')} %)")
        L.append(f"  fast path: fixed {_fmt(fl['fast_fixed_gflop'], '.2f')} GFLOP + {_fmt(fl['fast_per_query_mflop'], '.2f')} MFLOP/query")
        for d, c in fl["matmul"].items():
            L.append(f"  matmul {c['size']}^3 {d:<9} {_fmt(c['gflops'])} GFLOP/s")
        L.append("  (the windows below timed round-robin with the matmuls above)")
        for e in fl["efficiency"]:
            L.append(f"  {e['predictor']:<8} {e['dtype']:<9} {_fmt(e.get('median_ms'))} ms, {_fmt(e['executed_gflop'], '.2f')} GFLOP in the window: "
                     f"{_fmt(e['gflops'])} GFLOP/s = {_fmt(None if e['fraction_of_matmul'] is None else 100 * e['fraction_of_matmul'])} % of matmul")
    sp = res.get("speedups")
    if sp:
        L.append("")
        L.append(f"speed-ups one at a time (N={sp['queries']}, M={sp['support']}): median ms, speed-up vs baseline "
                 f"(measured / predicted by matmul FLOPs{' at each dtype' + chr(39) + 's matmul ceiling' if sp.get('ceilings_used') else ''}), "
                 f"max |log-ratio diff| vs baseline")
        for r in sp["rows"]:
            L.append(f"  {r['step']:<52} {_fmt(r['median_ms']):>8} ms  x{_fmt(r['speedup_vs_baseline'], '.2f')} "
                     f"/ x{_fmt(r['flop_predicted_speedup'], '.2f')}  diff {_fmt(r['max_abs_diff_vs_baseline'], '.3g')}")
    rp = res.get("replay")
    if rp:
        L.append("")
        L.append(f"seurat replay, {rp['bag_frames']} frames at 30 Hz, {rp['image_size']}px")
        for r in rp["rows"]:
            L.append(f"  {r['input']:<15} {r['predictor']:<8} {r['dtype']:<9} N={r['queries']:<5} "
                     f"{_fmt(r['fps']):>7} frames/s ({r['frames_out']} frames in {_fmt(r['seconds'], '.2f')} s, "
                     f"support from {r['support_source']})")
    nd = res.get("node")
    if nd:
        L.append("")
        if nd.get("error"):
            L.append(f"lifter node over DDS: error: {nd['error']}")
        else:
            s = nd["latency"]
            L.append(f"lifter node over DDS, {nd['queries']} queries at 30 Hz: stamp-to-receipt median "
                     f"{_fmt(s['median_ms'])} ms, p90 {_fmt(s['p90_ms'])} ms, max {_fmt(s['max_ms'])} ms "
                     f"({nd['frames_received']}/{nd['frames_sent']} frames; waiting for the window alone: "
                     f"{_fmt(nd['window_latency_floor_ms']['min'])}..{_fmt(nd['window_latency_floor_ms']['max'])} ms; lifter peak RSS {_fmt(nd['lifter_peak_rss_mb'], '.0f')} MiB)")
    mem = res.get("memory")
    if mem:
        L.append("")
        L.append(f"memory: RSS {_fmt(mem['rss_first_mb'], '.0f')} MiB at frame {res['options']['mem_first']} -> "
                 f"{_fmt(mem['rss_last_mb'], '.0f')} MiB at frame {mem['frames']} ({_fmt(100 * mem['growth'], '+.2f')} %), "
                 f"{_fmt(mem['fps'])} frames/s, peak RSS of the pipeline process {_fmt(mem['peak_rss_mb'], '.0f')} MiB")
    for name, err in res.get("errors", {}).items():
        L.append(f"{name}: error: {err}")
    L.append("")
    L.append("targets")
    for t in res.get("targets", []):
        mark = "PASS" if t["passed"] else ("FAIL" if t["passed"] is False else "n/a ")
        L.append(f"  [{mark}] {t['name']}: {_fmt(t['value'], '.3g')} (target {t['better']} {t['limit']:g})")
    return "\n".join(L)


# ============================================================================ the run
def run_perf(opt: PerfOptions) -> dict[str, Any]:
    """Every requested section; a failing section is recorded under "errors" and the rest go on."""
    import torch
    from tqdm import tqdm

    opt.validate()
    torch.set_num_threads(opt.threads)
    res: dict[str, Any] = {"options": asdict(opt), "machine": machine_info(opt.threads), "errors": {}}
    tmp = tempfile.TemporaryDirectory(prefix="seurat_perf_") if opt.workdir is None else None
    workdir = Path(opt.workdir) if opt.workdir is not None else Path(tmp.name)
    workdir.mkdir(parents=True, exist_ok=True)
    try:
        mut = load_model_under_test(opt.checkpoint, workdir)
        res["model"] = {"source": mut.source, "config": mut.cfg.to_dict(),
                        "parameters": sum(p.numel() for p in mut.net.parameters())}
        steps = {"latency": len(opt.queries) * len(variants(opt))}
        total = sum(steps.get(s, 1) for s in opt.sections)
        with tqdm(total=total, desc="perf", unit="step", disable=not opt.progress, file=sys.stderr) as bar:
            for sec in SECTIONS:
                if sec not in opt.sections:
                    continue
                t0 = time.perf_counter()
                try:
                    if sec == "latency":
                        res["latency"] = latency_section(mut, opt, bar)
                    elif sec == "flops":
                        res["flops"] = flops_section(mut, opt)
                    elif sec == "speedups":
                        ceil = {d: c["gflops"] for d, c in res.get("flops", {}).get("matmul", {}).items()}
                        res["speedups"] = speedups_section(mut, opt, ceil or None)
                    elif sec == "replay":
                        res["replay"] = replay_section(mut, opt, workdir, bar)
                    elif sec == "node":
                        res["node"] = node_section(mut, opt, workdir)
                        if res["node"].get("error"):
                            res["errors"]["node"] = res["node"]["error"]
                    elif sec == "memory":
                        res["memory"] = memory_in_child(mut, opt)
                except SeuratError as exc:
                    res["errors"][sec] = str(exc)
                except Exception as exc:  # noqa: BLE001 - one broken section must not lose the others
                    res["errors"][sec] = f"{type(exc).__name__}: {exc}"
                res.setdefault("section_seconds", {})[sec] = time.perf_counter() - t0
                res.setdefault("peak_rss_mb_after", {})[sec] = peak_rss_mb()
                if sec != "latency":
                    bar.update(1)
    finally:
        if tmp is not None:
            tmp.cleanup()
    res["machine"]["load_average_end"] = load_average()
    res["targets"] = [asdict(t) for t in targets(res)]
    return res
