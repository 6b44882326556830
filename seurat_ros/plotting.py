"""Every PNG and MP4 the package writes (no display: matplotlib's Agg canvas, cv2.VideoWriter).

- `plot_depth_over_time(path, curves, ylabel)`      depth (or ratio) of chosen tracks over time
- `plot_tracks_3d(path, tracks, color_by)`          3D view of lifted tracks
- `ratio_colors(ratio, max_ratio)`                  BGR colours of depth ratios (<1 blue, >1 red)
- `RatioVideoWriter(path, fps, size)`               MP4 of the video with tracks coloured by ratio
- `plot_bar_chart(path, values, metric_names)`      horizontal bars per metric (bench / eval tables)
- `save_figure(fig, path)`, `save_image(path, bgr)` atomic PNG writers

Files are written next to their final name and renamed into place, so a failed run never leaves a
half-written picture behind.
"""
from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import cv2
import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import Normalize
from matplotlib.figure import Figure

from seurat_ros.errors import SeuratError

#: Line style per curve name in depth-over-time plots (others get matplotlib's defaults).
CURVE_STYLE: dict[str, dict] = {
    "ours": dict(color="C0", lw=2.0),
    "ours: node /points": dict(color="C0", lw=2.0),
    "truth": dict(color="k", lw=1.5, ls="--"),
    "per-frame lift": dict(color="C1", lw=1.0, alpha=0.8),
}
RATIO_CMAP = "coolwarm"


def _tmp_for(path: Path) -> Path:
    return path.with_name(f".{path.stem}.tmp{os.getpid()}{path.suffix}")


def save_figure(fig: Figure, path: str | Path, dpi: int = 110) -> Path:
    """Render `fig` to PNG at `path` atomically; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_for(path)
    try:
        FigureCanvasAgg(fig)
        fig.savefig(tmp, dpi=dpi, format="png")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def save_image(path: str | Path, bgr: np.ndarray) -> Path:
    """Write a (H, W, 3) uint8 BGR image as PNG atomically; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_for(path)
    try:
        if not cv2.imwrite(str(tmp), np.ascontiguousarray(bgr)):
            raise SeuratError(f"{path}: cannot write the image")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def plot_depth_over_time(path: str | Path, curves: Mapping[int, Mapping[str, tuple[np.ndarray, np.ndarray]]],
                         ylabel: str = "depth z (m)", xlabel: str = "frame", title: str | None = None) -> Path:
    """One panel per track: curves[track_id][name] = (t (K,), y (K,)). NaN values leave gaps."""
    if not curves:
        raise SeuratError("no tracks to plot")
    n = len(curves)
    cols = min(n, 3)
    rows = (n + cols - 1) // cols
    fig = Figure(figsize=(4.2 * cols, 2.8 * rows), layout="constrained")
    axes = np.atleast_1d(fig.subplots(rows, cols, squeeze=False)).ravel()
    for ax, (tid, named) in zip(axes, curves.items()):
        for name, (t, y) in named.items():
            ax.plot(np.asarray(t), np.asarray(y, dtype=float), label=name, **CURVE_STYLE.get(name, {}))
        ax.set_title(f"track {tid}", fontsize=9)
        ax.set_xlabel(xlabel, fontsize=8)
        ax.set_ylabel(ylabel, fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    for ax in axes[n:]:
        ax.set_visible(False)
    axes[0].legend(fontsize=7)
    if title:
        fig.suptitle(title, fontsize=10)
    return save_figure(fig, path)


def plot_tracks_3d(path: str | Path, tracks: Mapping[int, tuple[np.ndarray, np.ndarray]],
                   color_by: str = "track", title: str | None = None) -> Path:
    """3D view: tracks[track_id] = (t (K,) frame numbers, xyz (K, 3) optical-frame metres).

    color_by "track": one colour per track; "time": colour by frame. Drawn with z forward, x right
    and y down (the optical frame), so the picture looks like the camera's view from above-behind.
    """
    if color_by not in ("track", "time"):
        raise SeuratError(f"color_by must be 'track' or 'time', not {color_by!r}")
    items = [(tid, np.asarray(t), np.asarray(x, dtype=float)) for tid, (t, x) in tracks.items()]
    items = [(tid, t[np.isfinite(x).all(1)], x[np.isfinite(x).all(1)]) for tid, t, x in items]
    items = [it for it in items if len(it[1])]
    if not items:
        raise SeuratError("no finite 3D points to plot")
    fig = Figure(figsize=(7, 6), layout="constrained")
    ax = fig.add_subplot(projection="3d")
    t_all = np.concatenate([t for _, t, _ in items])
    norm = Normalize(float(t_all.min()), float(max(t_all.max(), t_all.min() + 1)))
    tab = colormaps["tab20"]
    for k, (tid, t, x) in enumerate(items):
        # plot (x, z, -y): z forward as depth axis, up is up
        if color_by == "track":
            c = tab(k % 20)
            ax.plot(x[:, 0], x[:, 2], -x[:, 1], color=c, lw=1.0, alpha=0.9)
            ax.scatter(x[-1:, 0], x[-1:, 2], -x[-1:, 1], color=c, s=6)
        else:
            ax.scatter(x[:, 0], x[:, 2], -x[:, 1], c=t, cmap="viridis", norm=norm, s=3)
    if color_by == "time":
        fig.colorbar(ax.collections[-1], ax=ax, shrink=0.6, label="frame")
    ax.scatter([0], [0], [0], marker="^", color="k", s=40, label="camera (optical frame origin)")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m, forward)")
    ax.set_zlabel("-y (m, up)")
    ax.legend(fontsize=8, loc="upper left")
    ax.set_title(title or f"{len(items)} lifted tracks", fontsize=10)
    return save_figure(fig, path)


def ratio_colors(ratio: np.ndarray, max_ratio: float = 2.0) -> np.ndarray:
    """(N,) depth ratios -> (N, 3) uint8 BGR: log-symmetric around 1, blue < 1 < red,
    saturating at 1/max_ratio and max_ratio. Non-finite ratios are grey."""
    r = np.asarray(ratio, dtype=np.float64)
    lim = np.log(max(max_ratio, 1.0 + 1e-6))
    with np.errstate(divide="ignore", invalid="ignore"):
        x = np.clip(np.log(r) / lim, -1.0, 1.0) * 0.5 + 0.5
    rgba = colormaps[RATIO_CMAP](np.nan_to_num(x, nan=0.5))
    bgr = (rgba[:, [2, 1, 0]] * 255).round().astype(np.uint8)
    bgr[~np.isfinite(r) | (r <= 0)] = (128, 128, 128)
    return bgr


def colorbar_strip(height: int, max_ratio: float = 2.0, width: int = 110) -> np.ndarray:
    """(height, width, 3) uint8 BGR legend: the ratio colour bar with '<1 approaching' and
    '>1 receding' labels, to be placed right of the video frame."""
    strip = np.full((height, width, 3), 255, np.uint8)
    top, bot = 28, max(height - 28, 40)
    bar_h = bot - top
    if bar_h < 8:
        return strip
    # top of the bar = max_ratio (receding), bottom = 1/max_ratio (approaching)
    rs = np.exp(np.linspace(np.log(max_ratio), -np.log(max_ratio), bar_h))
    col = ratio_colors(rs, max_ratio)
    strip[top:bot, 8:28] = col[:, None, :]
    font, fs = cv2.FONT_HERSHEY_SIMPLEX, 0.36
    for r in (max_ratio, 1.0, 1.0 / max_ratio):
        y = top + int(round((np.log(max_ratio) - np.log(r)) / (2 * np.log(max_ratio)) * (bar_h - 1)))
        cv2.line(strip, (28, y), (33, y), (0, 0, 0), 1)
        cv2.putText(strip, f"{r:.2g}", (36, y + 4), font, fs, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(strip, ">1 receding", (4, 18), font, fs, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(strip, "<1 approaching", (2, min(bot + 18, height - 4)), font, fs, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(strip, "ratio", (40, top + bar_h // 2 - 14), font, fs, (80, 80, 80), 1, cv2.LINE_AA)
    return strip


def draw_tracks(rgb: np.ndarray, uv: np.ndarray, ratio: np.ndarray, visible: np.ndarray,
                tails: Sequence[np.ndarray] = (), max_ratio: float = 2.0, radius: int = 3) -> np.ndarray:
    """(H, W, 3) RGB frame -> BGR frame with tracks: filled dots where visible, rings where
    occluded, coloured by ratio; `tails` are (N, 2) earlier positions of the same N tracks."""
    img = cv2.cvtColor(np.ascontiguousarray(rgb, dtype=np.uint8), cv2.COLOR_RGB2BGR)
    col = ratio_colors(ratio, max_ratio)
    pts = np.round(np.asarray(uv, dtype=np.float64) * 4).astype(np.int64)   # 2 fractional bits
    finite = np.isfinite(uv).all(axis=1)
    for k in range(1, len(tails)):
        a, b = tails[k - 1], tails[k]
        ok = finite & np.isfinite(a).all(1) & np.isfinite(b).all(1)
        for i in np.flatnonzero(ok):
            cv2.line(img, tuple((a[i] * 4).round().astype(int)), tuple((b[i] * 4).round().astype(int)),
                     tuple(int(c) for c in col[i]), 1, cv2.LINE_AA, shift=2)
    for i in np.flatnonzero(finite):
        c = tuple(int(x) for x in col[i])
        cv2.circle(img, tuple(pts[i]), radius * 4, c, -1 if visible[i] else 1, cv2.LINE_AA, shift=2)
    return img


def lookup_positions(ids: np.ndarray, known_ids: np.ndarray, known_uv: np.ndarray) -> np.ndarray:
    """(N, 2) positions of `ids` among (known_ids (M,), known_uv (M, 2)); NaN where unknown."""
    pos = np.full((len(ids), 2), np.nan, np.float32)
    if len(known_ids) == 0 or len(ids) == 0:
        return pos
    order = np.argsort(known_ids)
    sid = known_ids[order]
    j = np.clip(np.searchsorted(sid, ids), 0, len(sid) - 1)
    hit = sid[j] == ids
    pos[hit] = known_uv[order][j[hit]]
    return pos


class RatioVideoWriter:
    """MP4 (mp4v) of frames with tracks coloured by depth ratio and a colour-bar legend.

    with RatioVideoWriter(path, fps, (w, h)) as w: w.add(rgb, uv, ratio, visible)
    The file appears at `path` only when the writer closes without an error.
    """

    def __init__(self, path: str | Path, fps: float, size: tuple[int, int], max_ratio: float = 2.0,
                 tail: int = 6) -> None:
        self.path = Path(path)
        self.size = (int(size[0]), int(size[1]))
        self.max_ratio = float(max_ratio)
        self.tail = int(tail)
        self._strip = colorbar_strip(self.size[1], self.max_ratio)
        self._history: list[tuple[np.ndarray, np.ndarray]] = []   # (ids, uv) of recent frames
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = _tmp_for(self.path)
        out_size = (self.size[0] + self._strip.shape[1], self.size[1])
        self._writer = cv2.VideoWriter(str(self._tmp), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), out_size)
        if not self._writer.isOpened():
            raise SeuratError(f"{self.path}: OpenCV cannot write an mp4v video here")
        self.frames = 0

    def add(self, rgb: np.ndarray, ids: np.ndarray, uv: np.ndarray, ratio: np.ndarray, visible: np.ndarray) -> None:
        """One frame: rgb (H, W, 3) uint8 with size (W, H) == size; N tracks ids/uv (N, 2)/ratio/visible."""
        if (rgb.shape[1], rgb.shape[0]) != self.size:
            rgb = cv2.resize(rgb, self.size, interpolation=cv2.INTER_AREA)
        tails = [lookup_positions(ids, hid, huv) for hid, huv in self._history[-self.tail:]]
        tails.append(np.asarray(uv, np.float32))
        frame = draw_tracks(rgb, uv, ratio, np.asarray(visible, bool), tails, self.max_ratio)
        self._writer.write(np.ascontiguousarray(np.concatenate([frame, self._strip], axis=1)))
        self._history.append((np.asarray(ids).copy(), np.asarray(uv, np.float32).copy()))
        self._history = self._history[-self.tail:]
        self.frames += 1

    def close(self, ok: bool = True) -> Path | None:
        self._writer.release()
        try:
            if ok and self.frames > 0:
                os.replace(self._tmp, self.path)
                return self.path
            return None
        finally:
            self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> "RatioVideoWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(ok=exc_type is None)


def plot_bar_chart(path: str | Path, values: Mapping[str, Mapping[str, float]], metric_names: Sequence[str],
                   title: str | None = None, higher_is_better: Mapping[str, bool] | None = None) -> Path:
    """Horizontal bars: values[method][metric]; one panel per metric, one bar per method (in the
    order given, top to bottom; the panels of a row share the method labels). Methods named
    "...@camera" (the depth-camera rows of the bench) take the second colour."""
    methods = list(values)
    if not methods or not metric_names:
        raise SeuratError("nothing to chart")
    k = len(metric_names)
    ncols = min(k, 4)
    nrows = (k + ncols - 1) // ncols
    label_in = 0.075 * max(len(m) for m in methods)      # room for the method names, inches
    panel_h = max(2.4, 0.2 * len(methods) + 0.6)
    fig = Figure(figsize=(label_in + 2.6 * ncols, panel_h * nrows + 0.4), layout="constrained")
    axes = np.atleast_1d(fig.subplots(nrows, ncols, squeeze=False, sharey=True)).ravel()
    for ax in axes[k:]:
        ax.set_visible(False)
    palette = colormaps["tab10"]
    colors = [palette(1) if m.endswith("@camera") else palette(0) for m in methods]
    y = np.arange(len(methods))
    for i, (ax, metric) in enumerate(zip(axes, metric_names)):
        xs = np.array([float(values[m].get(metric, np.nan)) for m in methods])
        ax.barh(y, np.nan_to_num(xs), color=colors, height=0.75)
        top = float(np.nanmax(np.abs(xs))) if np.isfinite(xs).any() else 1.0
        for yi, x in zip(y, xs):
            ax.text(0 if not np.isfinite(x) else x + 0.01 * top, yi, "n/a" if not np.isfinite(x) else f"{x:.3g}",
                    ha="left", va="center", fontsize=6)
        ax.set_xlim(0, 1.22 * top if top > 0 else 1.0)
        arrow = ""
        if higher_is_better and metric in higher_is_better:
            arrow = " ↑" if higher_is_better[metric] else " ↓"
        ax.set_title(metric + arrow, fontsize=9)
        if i % ncols == 0:
            ax.set_yticks(y, methods, fontsize=7)
        if i == 0:
            ax.invert_yaxis()  # the first method on top (the axes share y)
        ax.tick_params(axis="x", labelsize=7)
        ax.grid(axis="x", alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=10)
    return save_figure(fig, path)
