"""The capture report (``report.md`` and the flow's markdown artifact: one renderer) and its numbers."""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Collection
from pathlib import Path

import numpy as np

from .. import __version__
from ..transforms import apply_transform, rotation_angle_deg
from .records import Registration

#: the registration's numbers the report shows: key -> unit
REPORT_QUANTITIES = (
    ("mean_residual_mm", "mm"),
    ("median_residual_mm", "mm"),
    ("p95_residual_mm", "mm"),
    ("inlier_fraction", ""),
    ("inlier_fraction_with_context", ""),
    ("coverage", ""),
    ("confidence", ""),
    ("predicted_tre_mm", "mm"),
    ("predicted_rotation_deg", "°"),
)
#: quantities kept under ``diagnostics`` in ``registration.json``
_DIAGNOSTIC_QUANTITIES = frozenset({"inlier_fraction_with_context"})
#: the two inlier figures count different points (docs/reliability.md): said under the table that shows both
INLIER_NOTE = (
    "inlier_fraction: every stereo point within 3 mm of the registered prostate; "
    "inlier_fraction_with_context: the points the fit used within 3 mm of the prostate or a fitted "
    "context structure, the count the failure gate (≥ 0.3) read."
)
#: the images a report shows, with their alt text
REPORT_IMAGES = (("overlay.png", "overlay"), ("error_histogram.png", "registration error"))


def _quantity(reg: Registration, key: str):
    """A reported number: top level, or (the gate's context count) under ``diagnostics``."""
    if key in _DIAGNOSTIC_QUANTITIES:
        return (reg.get("diagnostics") or {}).get(key)
    return reg.get(key)


def _table_lines(reg: Registration, reconstruction: dict) -> list[str]:
    lines = [f"**Registration: {reg.status}**" + (f" — {reg.reason}" if reg.reason else ""), ""]
    if reg.status == "ok" and reg.get("status_auto") == "failed":
        # a manual alignment of a failed capture: the report must not read as a verified registration
        why = reg.get("reason_auto")
        lines += [
            "The automatic registration **failed**" + (f" ({why})" if why else "") + ": this pose is a manual "
            "correction, not a verified registration (history in `registration.json`).",
            "",
        ]
    lines += ["| quantity | value |", "|---|---|"]
    values = [(key, unit, _quantity(reg, key)) for key, unit in REPORT_QUANTITIES]
    lines += [f"| {key} | {value:.3f} {unit} |" for key, unit, value in values if value is not None]
    n_points = reconstruction.get("n_points", reconstruction.get("counts", {}).get("points", "?"))
    lines += [
        f"| stereo points | {n_points} |",
        f"| valid fraction | {reconstruction.get('valid_fraction', float('nan')):.3f} |",
    ]
    if reconstruction.get("warnings"):
        lines.append(f"| reconstruction warnings | {', '.join(reconstruction['warnings'])} |")
    if _quantity(reg, "inlier_fraction_with_context") is not None:
        lines += ["", INLIER_NOTE]
    return lines


def _timing_lines(reg: Registration) -> list[str]:
    lines = []
    if reg.truth_errors:
        lines += ["", "Against the phantom's ground truth (truth/truth.json):", "", "| error | value |", "|---|---|"]
        lines += [f"| {k} | {v:.3f} |" for k, v in reg.truth_errors.items()]
    lines += ["", "| stage | seconds |", "|---|---|"]
    lines += [f"| {k} | {v:.3f} |" for k, v in reg.timings_s.items()]
    served = reg.get("served")
    if served:
        lines += ["", f"Served by `ralpmr serve` (flow run `{served.get('flow_run_id')}`):", ""]
        lines += ["| served | seconds |", "|---|---|"]
        lines += [f"| {k} | {v:.3f} |" for k, v in served.items() if k.endswith("_s") and v is not None]
    return lines


def report_markdown(
    display_name: str,
    registration: Registration,
    reconstruction: dict,
    *,
    files: Collection[str] = (),
    image: Callable[[str, str], str] = lambda name, alt: f"![{alt}]({name})",
) -> str:
    """The capture report: status, residuals, ground-truth errors, per-stage timings, images.

    No patient identifiers: *display_name* is the case's display name; *reconstruction* is
    ``reconstruction.json``'s content.  Only the images among *files* are shown, each as
    ``image(name, alt)``: a relative link for ``report.md``, a data URI for the flow's artifact.
    """
    lines = [f"# Capture {registration.capture_id}", "", f"Case: {display_name} · ralpmr {__version__}", ""]
    lines += _table_lines(registration, reconstruction)
    lines += _timing_lines(registration)
    lines += [""]
    for name, alt in REPORT_IMAGES:
        if name in files:
            lines += [image(name, alt), ""]
    if "scene.glb" in files:
        lines += ["Scene: [scene.glb](scene.glb) (glTF 2.0, left camera frame).", ""]
    return "\n".join(lines)


def truth_errors_for(case_root: Path, T_mri_to_camera) -> dict | None:
    """Errors against ``CASE/truth/truth.json`` when the case holds a phantom's truth (the demo does), else None."""
    tj = Path(case_root) / "truth" / "truth.json"
    if not tj.is_file():
        return None
    truth = json.loads(tj.read_text())
    T_true = np.asarray(truth["T_mri_to_camera"], dtype=float)
    T = np.asarray(T_mri_to_camera, dtype=float)
    out = {"rotation_error_deg": rotation_angle_deg(T[:3, :3], T_true[:3, :3])}
    for name, key in (("prostate_centre_error_mm", "prostate_center_mri"), ("tumour_tre_mm", "tumor_centroid_mri")):
        if truth.get(key) is not None:
            p = np.asarray(truth[key], dtype=float)
            out[name] = float(np.linalg.norm(apply_transform(T, p) - apply_transform(T_true, p)))
    if truth.get("tumor_centroid_camera") is not None and truth.get("tumor_centroid_mri") is not None:
        # a surgical phantom: the gland is deformed, the tumour is where the deformation moved it
        moved = apply_transform(T, np.asarray(truth["tumor_centroid_mri"], dtype=float))
        out["tumour_tre_displaced_mm"] = float(
            np.linalg.norm(moved - np.asarray(truth["tumor_centroid_camera"], dtype=float))
        )
    return out


def served_timings(served: dict) -> dict:
    """A served capture's ``flow_run_id``, its marks (seconds from the request), ``round_trip_s`` (request → now)."""
    out = {"flow_run_id": served.get("flow_run_id")}
    for key in ("claimed_s", "queue_s", "pipeline_start_s"):
        if served.get(key) is not None:
            out[key] = round(float(served[key]), 4)
    if served.get("requested_at") is not None:
        out["round_trip_s"] = round(time.time() - float(served["requested_at"]), 4)
    return out
