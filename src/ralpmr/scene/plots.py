"""Report figures as PNG bytes, drawn with OpenCV (on the capture's path): the error histogram, and data URIs."""

from __future__ import annotations

import base64

import numpy as np

from .images import encode_png

__all__ = ["error_histogram_png", "png_data_uri", "markdown_image", "distance_summary"]


def distance_summary(distances_mm) -> dict[str, float | int]:
    """``n``, ``mean``, ``median``, ``p95``, ``max`` (mm) of the finite distances (NaN when none)."""
    d = np.asarray(distances_mm, dtype=float).reshape(-1)
    d = d[np.isfinite(d)]
    if len(d) == 0:
        return {"n": 0, "mean": float("nan"), "median": float("nan"), "p95": float("nan"), "max": float("nan")}
    return {
        "n": int(len(d)),
        "mean": float(d.mean()),
        "median": float(np.median(d)),
        "p95": float(np.percentile(d, 95)),
        "max": float(d.max()),
    }


_BAR = (76, 114, 176)  # RGB
_MARKERS = (
    ("mean", "mean", (196, 78, 82), "-"),
    ("median", "median", (221, 132, 82), "--"),
    ("p95", "95th percentile", (85, 168, 104), ":"),
)


def error_histogram_png(
    distances_mm,
    title: str = "Distance of stereo points to the registered surface",
    *,
    bins: int | str = "auto",
    max_mm: float | None = None,
    width_px: int = 720,
    height_px: int = 400,
) -> bytes:
    """Histogram of point-to-surface distances (mm, the absolute value; non-finite ignored) as PNG bytes.

    *bins* goes to :func:`numpy.histogram_bin_edges` (at most 80 bins); *max_mm*, the axis' end, is
    by default the 99.5th percentile, so that a few far outliers (counted in the legend) don't
    squash the histogram.
    """
    cv = _Canvas(width_px, height_px)
    x0, x1, y0, y1 = cv.box
    cv.text(title, (width_px // 2, 20), 0.55, anchor="center")
    cv.text("distance (mm)", ((x0 + x1) // 2, height_px - 10), anchor="center")
    cv.text("points", (6, y0 - 8))
    d = np.abs(np.asarray(distances_mm, dtype=float).reshape(-1))
    d = d[np.isfinite(d)]
    if len(d) == 0:
        import cv2

        cv2.rectangle(cv.img, (x0, y0), (x1, y1), cv.black, 1)
        cv.text("no distances", ((x0 + x1) // 2, (y0 + y1) // 2), 0.6, anchor="center")
        return encode_png(cv.img)
    s = distance_summary(d)
    top = max(float(max_mm) if max_mm is not None else float(np.percentile(d, 99.5)), s["p95"], 1e-3)
    shown = d[d <= top]
    edges = np.histogram_bin_edges(shown, bins=bins, range=(0.0, top))
    if len(edges) > 81:
        edges = np.linspace(0.0, top, 81)
    counts, _ = np.histogram(shown, bins=edges)
    n_out = int(len(d) - len(shown))
    X, _ = _draw_bars(cv, edges, counts, top)
    entries: list[tuple[str, tuple | None, str | None]] = [
        (f"n = {s['n']}" + (f", {n_out} beyond {top:.1f} mm" if n_out else ""), None, None)
    ]
    for key, label, color, style in _MARKERS:
        x = int(round(X(s[key])))
        _dashed(cv.img, (x, y0), (x, y1), color, style)
        entries.append((f"{label} {s[key]:.2f} mm", color, style))
    _draw_legend(cv, entries)
    return encode_png(cv.img)


def _nice_ticks(vmax: float, n: int = 6) -> np.ndarray:
    """Round tick values 0..vmax (1, 2, 2.5, 5 x 10^k steps)."""
    if vmax <= 0:
        return np.array([0.0])
    raw = vmax / n
    mag = 10 ** np.floor(np.log10(raw))
    step = mag * min((m for m in (1, 2, 2.5, 5, 10) if m * mag >= raw), default=10)
    return np.arange(0.0, vmax + 1e-9 * vmax, step)


def _tick_label(v: float) -> str:
    return f"{v:.0f}" if abs(v - round(v)) < 1e-9 else f"{v:g}"


class _Canvas:
    """A white RGB image with the histogram's text helper and plot box."""

    font = 0  # cv2.FONT_HERSHEY_SIMPLEX
    black, grey = (30, 30, 30), (200, 200, 200)
    fs = 0.45

    def __init__(self, width: int, height: int) -> None:
        self.img = np.full((height, width, 3), 255, np.uint8)
        self.box = (62, width - 16, 34, height - 48)  # x0, x1, y0, y1

    def text(self, t: str, org, scale: float | None = None, color=None, anchor: str = "left") -> None:
        import cv2

        scale = self.fs if scale is None else scale
        (tw, _), _ = cv2.getTextSize(t, self.font, scale, 1)
        x, y = org
        x -= {"center": tw // 2, "right": tw}.get(anchor, 0)
        cv2.putText(self.img, t, (int(x), int(y)), self.font, scale, color or self.black, 1, cv2.LINE_AA)


def _dashed(img, p0, p1, color, style: str) -> None:
    """A 2 px line from *p0* to *p1* (axis-parallel): solid ``"-"``, dashed ``"--"`` or dotted ``":"``."""
    import cv2

    if style == "-":
        cv2.line(img, p0, p1, color, 2)
        return
    dash, gap = (8, 5) if style == "--" else (2, 4)
    (xa, ya), (xb, yb) = p0, p1
    length = max(abs(xb - xa), abs(yb - ya))
    for t in range(0, length, dash + gap):
        e = min(t + dash, length)
        start = (xa + (xb - xa) * t // length, ya + (yb - ya) * t // length)
        cv2.line(img, start, (xa + (xb - xa) * e // length, ya + (yb - ya) * e // length), color, 2)


def _draw_bars(cv: _Canvas, edges, counts, top: float) -> tuple:
    """Grid, bars and tick labels; returns the data -> pixel maps ``(X, Y)``."""
    import cv2

    x0, x1, y0, y1 = cv.box
    ymax = max(1, int(counts.max())) * 1.05

    def X(v):
        return x0 + (x1 - x0) * v / top

    def Y(c):
        return y1 - (y1 - y0) * c / ymax

    for t in _nice_ticks(ymax):
        y = int(round(Y(t)))
        cv2.line(cv.img, (x0, y), (x1, y), (235, 235, 235), 1)
        cv.text(_tick_label(t), (x0 - 6, y + 4), anchor="right")
    for c, a, b in zip(counts, edges[:-1], edges[1:]):
        if c > 0:
            xa, xb = int(round(X(a))), int(round(X(b)))
            cv2.rectangle(cv.img, (xa, int(round(Y(c)))), (max(xb - 1, xa), y1), _BAR, -1)
    for t in _nice_ticks(top):
        x = int(round(X(t)))
        cv2.line(cv.img, (x, y1), (x, y1 + 4), cv.black, 1)
        cv.text(_tick_label(t), (x, y1 + 18), anchor="center")
    cv2.rectangle(cv.img, (x0, y0), (x1, y1), cv.black, 1)
    return X, Y


def _draw_legend(cv: _Canvas, entries: list[tuple[str, tuple | None, str | None]]) -> None:
    """Legend box at the top right: a heading line, then one line sample per marker."""
    import cv2

    _, x1, y0, _ = cv.box
    w_leg = max(cv2.getTextSize(t, cv.font, cv.fs, 1)[0][0] for t, _, _ in entries) + 44
    lx1, ly0 = x1 - 8, y0 + 8
    lx0, ly1 = lx1 - w_leg, ly0 + 20 * len(entries) + 6
    cv2.rectangle(cv.img, (lx0, ly0), (lx1, ly1), (255, 255, 255), -1)
    cv2.rectangle(cv.img, (lx0, ly0), (lx1, ly1), cv.grey, 1)
    for k, (t, c, style) in enumerate(entries):
        yy = ly0 + 18 + 20 * k
        if c is None or style is None:
            cv.text(t, ((lx0 + lx1) // 2, yy), anchor="center")
            continue
        _dashed(cv.img, (lx0 + 8, yy - 4), (lx0 + 32, yy - 4), c, style)
        cv.text(t, (lx0 + 38, yy))


def png_data_uri(png_bytes: bytes) -> str:
    """``data:image/png;base64,...`` URI of PNG bytes."""
    if not bytes(png_bytes[:8]) == b"\x89PNG\r\n\x1a\n":
        raise ValueError("png_data_uri: the bytes are not a PNG image")
    return "data:image/png;base64," + base64.b64encode(bytes(png_bytes)).decode("ascii")


def markdown_image(png_bytes: bytes, alt: str = "figure") -> str:
    """Markdown image with the PNG inlined (renders offline, e.g. in Prefect artifacts)."""
    alt = str(alt).replace("[", "(").replace("]", ")")
    return f"![{alt}]({png_data_uri(png_bytes)})"
