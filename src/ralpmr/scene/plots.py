"""Report figures as PNG bytes (matplotlib, Agg backend, no display needed).

- :func:`error_histogram_png`: distribution of the distances of the stereo
  points to the registered pre-op surface, with mean / median / 95th
  percentile marked, like Fig. 1 (right) of the RALP mixed-reality paper.
- :func:`timings_bar_png`: per-stage seconds of a run.
- :func:`png_data_uri`: embed a PNG in markdown (``![alt](data:image/png;base64,...)``)
  so Prefect artifacts render offline.

Figures are built on :class:`matplotlib.figure.Figure` directly (no pyplot
state), so these functions are safe to call from worker threads.
"""

from __future__ import annotations

import base64
import io

import numpy as np

__all__ = ["error_histogram_png", "timings_bar_png", "png_data_uri", "markdown_image", "distance_summary"]

_DPI = 100


def _figure(width_in: float, height_in: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), dpi=_DPI)
    FigureCanvasAgg(fig)
    return fig


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=_DPI)
    return buf.getvalue()


def distance_summary(distances_mm) -> dict[str, float | int]:
    """``n``, ``mean``, ``median``, ``p95``, ``max`` (mm) of the finite distances (NaN when none)."""
    d = np.asarray(distances_mm, dtype=float).reshape(-1)
    d = d[np.isfinite(d)]
    if len(d) == 0:
        return {"n": 0, "mean": float("nan"), "median": float("nan"), "p95": float("nan"), "max": float("nan")}
    return {"n": int(len(d)), "mean": float(d.mean()), "median": float(np.median(d)),
            "p95": float(np.percentile(d, 95)), "max": float(d.max())}


def error_histogram_png(
    distances_mm,
    title: str = "Distance of stereo points to the registered surface",
    *,
    bins: int | str = "auto",
    max_mm: float | None = None,
    width_px: int = 720,
    height_px: int = 400,
) -> bytes:
    """Histogram of point-to-surface distances as PNG bytes.

    Parameters
    ----------
    distances_mm : array
        Distances (mm; unsigned or signed -- the absolute value is plotted).
        Non-finite values are ignored.
    title : str
        Figure title.
    bins : int or str
        Passed to :func:`numpy.histogram_bin_edges` (capped at 80 bins).
    max_mm : float, optional
        Upper end of the axis; default the 99.5th percentile, so a few far
        outliers don't squash the histogram (they're counted in the legend).
    width_px, height_px : int
        Figure size.

    Returns
    -------
    bytes
        PNG image.
    """
    d = np.abs(np.asarray(distances_mm, dtype=float).reshape(-1))
    d = d[np.isfinite(d)]
    fig = _figure(width_px / _DPI, height_px / _DPI)
    ax = fig.add_subplot(1, 1, 1)
    ax.set_title(title, fontsize=11)
    ax.set_xlabel("distance (mm)")
    ax.set_ylabel("points")
    if len(d) == 0:
        ax.text(0.5, 0.5, "no distances", ha="center", va="center", transform=ax.transAxes, fontsize=12)
        ax.set_xticks([])
        ax.set_yticks([])
        fig.tight_layout()
        return _png(fig)
    s = distance_summary(d)
    top = float(max_mm) if max_mm is not None else float(np.percentile(d, 99.5))
    top = max(top, s["p95"], 1e-3)
    shown = d[d <= top]
    edges = np.histogram_bin_edges(shown, bins=bins, range=(0.0, top))
    if len(edges) > 81:
        edges = np.linspace(0.0, top, 81)
    ax.hist(shown, bins=edges, color="#4c72b0", edgecolor="white", linewidth=0.4)
    for value, label, color, style in (
        (s["mean"], f"mean {s['mean']:.2f} mm", "#c44e52", "-"),
        (s["median"], f"median {s['median']:.2f} mm", "#dd8452", "--"),
        (s["p95"], f"95th percentile {s['p95']:.2f} mm", "#55a868", ":"),
    ):
        ax.axvline(value, color=color, linestyle=style, linewidth=2, label=label)
    n_out = int(len(d) - len(shown))
    extra = f", {n_out} beyond {top:.1f} mm" if n_out else ""
    ax.legend(title=f"n = {s['n']}{extra}", fontsize=9, title_fontsize=9, loc="upper right")
    ax.set_xlim(0.0, top)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    return _png(fig)


def timings_bar_png(timings: dict, title: str = "Time per stage", *, width_px: int = 720) -> bytes:
    """Horizontal bar chart of per-stage seconds as PNG bytes.

    Parameters
    ----------
    timings : dict
        ``stage -> seconds``.  A ``"total"`` entry is shown in the title rather
        than as a bar (it would dwarf the stages).  Non-numeric values are skipped.
    title : str
        Figure title.
    width_px : int
        Figure width; the height grows with the number of stages.
    """
    items = []
    total = None
    for k, v in (timings or {}).items():
        try:
            val = float(v)
        except (TypeError, ValueError):
            continue
        if not np.isfinite(val):
            continue
        if str(k).lower() == "total":
            total = val
        else:
            items.append((str(k), val))
    height_px = 110 + 32 * max(len(items), 1)
    fig = _figure(width_px / _DPI, height_px / _DPI)
    ax = fig.add_subplot(1, 1, 1)
    if total is None and items:
        total = sum(v for _, v in items)
    ax.set_title(f"{title} (total {total:.2f} s)" if total is not None else title, fontsize=11)
    if not items:
        ax.text(0.5, 0.5, "no timings", ha="center", va="center", transform=ax.transAxes)
        ax.set_xticks([])
        ax.set_yticks([])
    else:
        names = [k for k, _ in items][::-1]
        vals = [v for _, v in items][::-1]
        bars = ax.barh(names, vals, color="#4c72b0")
        vmax = max(vals) if max(vals) > 0 else 1.0
        for bar, v in zip(bars, vals):
            ax.text(bar.get_width() + 0.01 * vmax, bar.get_y() + bar.get_height() / 2, f"{v:.3f} s",
                    va="center", fontsize=9)
        ax.set_xlim(0, vmax * 1.18)
        ax.set_xlabel("seconds")
        ax.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    return _png(fig)


def png_data_uri(png_bytes: bytes) -> str:
    """``data:image/png;base64,...`` URI of PNG bytes."""
    if not bytes(png_bytes[:8]) == b"\x89PNG\r\n\x1a\n":
        raise ValueError("png_data_uri: the bytes are not a PNG image")
    return "data:image/png;base64," + base64.b64encode(bytes(png_bytes)).decode("ascii")


def markdown_image(png_bytes: bytes, alt: str = "figure") -> str:
    """Markdown image with the PNG inlined (renders offline, e.g. in Prefect artifacts)."""
    alt = str(alt).replace("[", "(").replace("]", ")")
    return f"![{alt}]({png_data_uri(png_bytes)})"
