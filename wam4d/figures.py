"""Tables, videos, picture grids and plots a person reads: markdown, mp4, matplotlib PNGs."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np


def write_mp4(path: str | Path, frames: Sequence[np.ndarray], fps: int = 80) -> Path:
    """H.264 mp4 of uint8 [H, W, 3] frames (odd sizes are padded to even)."""
    import av

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not frames:
        raise ValueError(f"{path}: no frames to write")
    h, w = frames[0].shape[:2]
    ph, pw = h + h % 2, w + w % 2
    tmp = path.with_name(path.name + ".partial.mp4")
    with av.open(str(tmp), mode="w") as container:
        stream = container.add_stream("libx264", rate=int(fps))
        stream.width, stream.height, stream.pix_fmt = pw, ph, "yuv420p"
        stream.options = {"crf": "18", "preset": "veryfast"}
        for frame in frames:
            img = np.ascontiguousarray(frame[..., :3], dtype=np.uint8)
            if (ph, pw) != (h, w):
                img = np.pad(img, ((0, ph - h), (0, pw - w), (0, 0)), mode="edge")
            for packet in stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    tmp.replace(path)
    return path


def read_mp4(path: str | Path) -> np.ndarray:
    """All frames of an mp4 as uint8 [F, H, W, 3]."""
    import av

    with av.open(str(path)) as container:
        return np.stack([f.to_ndarray(format="rgb24") for f in container.decode(video=0)])


def _fmt(value: Any, pct: bool) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "–"
    return f"{100 * value:.1f}" if pct else f"{value:.3g}" if isinstance(value, float) else str(value)


def _cell(value: Any) -> str:
    """One table cell: line breaks (e.g. from a folded YAML string) would end the row, and a
    bare pipe would split the cell, so whitespace is collapsed and pipes are escaped."""
    return " ".join(str(value).split()).replace("|", "\\|")


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    lines = ["| " + " | ".join(map(_cell, header)) + " |",
             "|" + "|".join(["---"] + [":---:"] * (len(header) - 1)) + "|"]
    lines += ["| " + " | ".join(map(_cell, r)) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def rollout_table(summary: dict[str, Any]) -> str:
    """Per-task and overall success (with 95 % Wilson interval), progress and length."""
    rows = []
    for cond, per in summary["conditions"].items():
        for task, s in list(per["tasks"].items()) + [("**all**", per["overall"])]:
            lo, hi = s["ci95"]
            rows.append([cond, task, f"{s['successes']}/{s['episodes']}",
                         f"{_fmt(s['success_rate'], True)} [{_fmt(lo, True)}, {_fmt(hi, True)}]",
                         f"{_fmt(s['progress'], True)}", f"{s['mean_length']:.1f}"])
    return markdown_table(["condition", "task", "successes", "success % [95 % CI]", "progress %",
                           "mean length"], rows)


def model_table(rows: dict[str, dict[str, float]], columns: Sequence[str], *, average: bool = True,
                title: str = "Model", approximated: Sequence[str] = ()) -> str:
    """Rows = models, columns = conditions (success %), with an Average column, and one without
    the ``approximated`` columns when there are any."""
    approx = [c for c in columns if c in approximated] if average else []
    header = ([title, *[c.capitalize() for c in columns]] + (["Average"] if average else [])
              + (["Average without approx."] if approx else []))
    body = []
    best = {c: max((r.get(c, float("nan")) for r in rows.values()), default=float("nan")) for c in columns}
    for model, vals in rows.items():
        cells = []
        for c in columns:
            v = vals.get(c, float("nan"))
            cell = _fmt(v, True)
            cells.append(f"**{cell}**" if len(rows) > 1 and not math.isnan(v) and v == best[c] else cell)
        for skip in ([()] if average else []) + ([approx] if approx else []):
            present = [vals[c] for c in columns if c in vals and c not in skip and not math.isnan(vals[c])]
            cells.append(_fmt(float(np.mean(present)) if present else float("nan"), True))
        body.append([model, *cells])
    return markdown_table(header, body)


def mosaic(images: Sequence[Sequence[np.ndarray]], gap: int = 2) -> np.ndarray:
    """Tile rows of equally sized uint8 images into one image with white gaps."""
    h, w = images[0][0].shape[:2]
    nr, nc = len(images), max(len(r) for r in images)
    out = np.full((nr * (h + gap) - gap, nc * (w + gap) - gap, 3), 255, np.uint8)
    for i, row in enumerate(images):
        for j, img in enumerate(row):
            out[i * (h + gap):i * (h + gap) + h, j * (w + gap):j * (w + gap) + w] = img[..., :3]
    return out


def text_tile(text: str, size: int, width_chars: int = 0) -> np.ndarray:
    """A white square uint8 tile with ``text`` word-wrapped on it (for instruction grids)."""
    import textwrap

    import cv2

    tile = np.full((size, size, 3), 255, np.uint8)
    scale = max(0.25, size / 400)
    chars = width_chars or max(8, int(size / (22 * scale)))
    y = int(14 * scale / 0.3)
    for line in textwrap.wrap(text, chars):
        cv2.putText(tile, line, (3, y), cv2.FONT_HERSHEY_SIMPLEX, scale, (20, 20, 20), 1, cv2.LINE_AA)
        y += int(12 * scale / 0.3)
        if y > size:
            break
    return tile


def image_grid(images: Sequence[Sequence[np.ndarray]], row_labels: Sequence[str],
               col_labels: Sequence[str], path: str | Path, title: str = "") -> Path:
    """A labelled grid of images (rows x columns) saved as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    gap = 2
    big = mosaic(images, gap)
    h, w = images[0][0].shape[:2]
    scale = 1.3 / max(h, 1) * 1.0
    fig, ax = plt.subplots(figsize=(big.shape[1] * scale + 1.2, big.shape[0] * scale + 0.4 + 0.15 * title.count("\n")))
    ax.imshow(big)
    ax.set_xticks([j * (w + gap) + w / 2 for j in range(len(col_labels))], list(col_labels), fontsize=7)
    ax.set_yticks([i * (h + gap) + h / 2 for i in range(len(row_labels))], list(row_labels), fontsize=7)
    ax.xaxis.tick_top()
    ax.tick_params(length=0)
    for side in ax.spines.values():
        side.set_visible(False)
    if title:
        ax.set_xlabel(title, fontsize=7)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def bar_figure(rows: dict[str, dict[str, float]], columns: Sequence[str], ylabel: str = "success rate (%)",
               errors: dict[str, dict[str, tuple[float, float]]] | None = None,
               reference: dict[str, float] | None = None,
               colours: dict[str, Any] | None = None) -> tuple[Any, Any]:
    """Grouped bars: one group per column, one bar per model (with optional CI whiskers), and a
    dashed line per model at its ``reference`` rate (e.g. clean success) in the bar's colour;
    ``colours`` fixes a model's colour (else matplotlib's cycle)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(max(4.0, 0.9 * len(columns) * max(1, len(rows)) + 1.5), 3.2))
    width = 0.8 / max(1, len(rows))
    x = np.arange(len(columns))
    for i, (model, vals) in enumerate(rows.items()):
        heights = [100 * vals.get(c, float("nan")) for c in columns]
        yerr = None
        if errors and model in errors:
            lo = [h - 100 * errors[model].get(c, (np.nan, np.nan))[0] for h, c in zip(heights, columns, strict=True)]
            hi = [100 * errors[model].get(c, (np.nan, np.nan))[1] - h for h, c in zip(heights, columns, strict=True)]
            yerr = np.array([lo, hi])
        bars = ax.bar(x + (i - (len(rows) - 1) / 2) * width, heights, width, label=model, yerr=yerr, capsize=2,
                      color=(colours or {}).get(model))
        if reference and model in reference:
            name = "clean" if len(rows) == 1 else f"{model}: clean"
            ax.axhline(100 * reference[model], color=bars.patches[0].get_facecolor(), ls="--", lw=1.2,
                       label=f"{name} ({100 * reference[model]:.0f} %)")
    ax.set_xticks(x, [c.capitalize() for c in columns], rotation=30, ha="right", fontsize=8)
    ax.set_ylabel(ylabel)
    ax.set_ylim(0, 105)
    return fig, ax


def bar_plot(rows: dict[str, dict[str, float]], columns: Sequence[str], path: str | Path,
             ylabel: str = "success rate (%)", title: str = "",
             errors: dict[str, dict[str, tuple[float, float]]] | None = None,
             reference: dict[str, float] | None = None, colours: dict[str, Any] | None = None) -> Path:
    """:func:`bar_figure` saved as PNG."""
    fig, ax = bar_figure(rows, columns, ylabel, errors, reference, colours)
    return _finish(fig, ax, path, title)


def line_plot(series: dict[str, tuple[Sequence[float], Sequence[float]]], path: str | Path, *,
              xlabel: str, ylabel: str, title: str = "") -> Path:
    """One line per named series of (x, y) values."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.8, 3.2))
    for name, (xs, ys) in series.items():
        ax.plot(list(xs), list(ys), marker="o", label=name)
    ax.axhline(0.0, color="grey", lw=0.6)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    return _finish(fig, ax, path, title)


def outside_legend(ax: Any) -> None:
    """The legend to the right of the plot, where it covers no bar or curve (save with
    ``bbox_inches="tight"`` so it is kept)."""
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, frameon=False)


def _finish(fig: Any, ax: Any, path: str | Path, title: str) -> Path:
    """Title, legend beside the plot, layout; save as PNG and close the figure."""
    import matplotlib.pyplot as plt

    if title:
        ax.set_title(title, fontsize=9)
    outside_legend(ax)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path
