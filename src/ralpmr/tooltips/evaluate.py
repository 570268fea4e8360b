"""Scoring projection models on a split's test frames: pixel errors and latency."""

from __future__ import annotations

import time

import numpy as np

from .data import CAMERAS, TOOLS, ToolTipRecording
from .models import ProjectionModel
from .splits import DEFAULT_SPLIT, split_frames

#: The seed paper's reported median errors (px) for comparison.
PAPER_MEDIAN_PX = {"network": 7.0, "calibration+kinematics": 50.0}


def error_summary(errors_px: np.ndarray) -> dict:
    """``{"median_px", "mean_px", "p95_px"}`` of a vector of Euclidean pixel errors."""
    e = np.asarray(errors_px, dtype=float)
    if e.size == 0:
        return {"median_px": None, "mean_px": None, "p95_px": None}
    return {"median_px": float(np.median(e)), "mean_px": float(e.mean()), "p95_px": float(np.percentile(e, 95))}


def projection_errors(model: ProjectionModel, rec: ToolTipRecording, frames):
    """Per-sample Euclidean errors ``(N, 2)`` (left, right) and the samples scored."""
    s, pred = model.predict_frames(rec, frames)
    return np.linalg.norm(pred - s.pixels, axis=-1), s


def single_sample_latency_ms(model: ProjectionModel, tool_xyz, camera_xyz, tool, repeats: int = 200) -> float:
    """Median wall time (ms) of one ``predict`` call for a single sample, as a live loop would make it."""
    n = len(tool_xyz)
    if n == 0:
        return float("nan")
    times = []
    for i in range(repeats):
        j = i % n
        t0 = time.perf_counter()
        model.predict(tool_xyz[j : j + 1], camera_xyz[j : j + 1], tool[j : j + 1])
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1000)


def evaluate(model: ProjectionModel, rec: ToolTipRecording, split: str = DEFAULT_SPLIT, test_frames=None) -> dict:
    """Score *model* on the test frames of *split* of *rec*.

    Returns
    -------
    dict
        ``{"method", "split", "n_test", "n_test_frames", "n_skipped", "left":
        {median_px, mean_px, p95_px}, "right": {...}, "per_tool": {...},
        "latency_ms", "batch_latency_ms"}``.  ``n_test`` counts (frame, tool)
        samples with labels in both images; ``latency_ms`` is the time of one
        single-sample projection, ``batch_latency_ms`` the time per sample when
        all test samples are projected at once.
    """
    if test_frames is None:
        _, test_frames = split_frames(rec.n_frames, split)
    errors, s = projection_errors(model, rec, test_frames)
    batch = []
    for _ in range(3):
        t0 = time.perf_counter()
        model.predict(s.tool_xyz, s.camera_xyz, s.tool)
        batch.append(time.perf_counter() - t0)
    batch_ms = min(batch) * 1000 / max(1, len(s))
    out = {
        "method": model.method,
        "split": split,
        "n_test": int(len(s)),
        "n_test_frames": int(len(test_frames)),
        "n_skipped": int(s.n_skipped),
    }
    for j, cam in enumerate(CAMERAS):
        out[cam] = error_summary(errors[:, j])
    out["per_tool"] = {
        t: {cam: error_summary(errors[s.tool == k, j]) for j, cam in enumerate(CAMERAS)} for k, t in enumerate(TOOLS)
    }
    out["latency_ms"] = single_sample_latency_ms(model, s.tool_xyz, s.camera_xyz, s.tool)
    out["batch_latency_ms"] = float(batch_ms)
    out["video_latency_frames"] = float(model.latency_frames)
    return out


def _summary_cell(summary: dict) -> str:
    if summary["median_px"] is None:
        return f"{'-':>22}"
    return f"{summary['median_px']:6.1f} /{summary['mean_px']:6.1f} /{summary['p95_px']:6.1f}"


def format_table(results: list[dict]) -> str:
    """A plain-text table of evaluation results (one row per method and split)."""
    head = (
        f"{'method':<13} {'split':<8} {'n_test':>6}  {'left med/mean/p95 px':>22}  "
        f"{'right med/mean/p95 px':>22}  {'ms':>6}"
    )
    lines = [head, "-" * len(head)]
    for r in results:
        lines.append(
            f"{r['method']:<13} {r['split']:<8} {r['n_test']:>6}  {_summary_cell(r['left']):>22}  "
            f"{_summary_cell(r['right']):>22}  {r['latency_ms']:6.3f}"
        )
    return "\n".join(lines)


def error_distribution_png(errors_by_label: dict, title: str = "tool-tip projection error") -> bytes:
    """Box plot (PNG bytes) of pixel errors per method, like the seed paper's Fig. 7.

    Parameters
    ----------
    errors_by_label : dict
        ``{label: 1-D array of Euclidean pixel errors}`` (left and right pooled, say).
    """
    import io
    import textwrap

    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    labels = list(errors_by_label)
    width_in = 1.2 + 1.1 * len(labels)
    fig = Figure(figsize=(width_in, 3.6), dpi=100)
    ax = fig.add_subplot(1, 1, 1)
    ax.boxplot([np.asarray(errors_by_label[k], float) for k in labels], sym="+", whis=1.5)
    ax.set_xticks(range(1, len(labels) + 1), labels, rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("error (px)")
    ax.set_yscale("log")
    # wrapped to the figure: one method's 2.3-inch figure cut "blocked split: Euclidean error, …" at both sides
    ax.set_title(textwrap.fill(title, width=max(16, int(11 * width_in))), fontsize=9)
    ax.grid(True, axis="y", alpha=0.3)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()
