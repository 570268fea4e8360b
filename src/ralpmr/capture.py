"""The intra-operative capture: reconstruct → register → scene, one folder per capture.

``run_capture`` is what ``ralpmr capture`` and the ``capture`` Prefect flow call.  It writes
``CASE/captures/<id>/`` atomically (built under a hidden ``.partial`` name, renamed when
complete) and never overwrites an existing capture.
"""

from __future__ import annotations

import getpass
import os
import shutil
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from . import __version__
from .case import Case, open_case
from .errors import CaseError, InputDataError, RalpmrError
from .io.atomic import atomic_directory, atomic_write_json, atomic_write_text, to_json
from .io.calibration import StereoCalibration, load_calibration
from .log import get_logger
from .progress import Steps
from .transforms import apply_transform, transform_from_list, transform_to_list
from .register.result import INLIER_THRESHOLD_MM, residual_summary

log = get_logger("capture")

#: structures drawn on the overlay (others are in the scene only)
OVERLAY_ORGANS = ("prostate", "urethra", "nvb_left", "nvb_right")
STAGES = ("load", "reconstruct", "register", "scene", "overlay", "write")


def new_capture_id(now: datetime | None = None) -> str:
    """A UTC timestamp id, e.g. ``20261213T071502.123Z`` (sorts by time)."""
    now = now or datetime.now(timezone.utc)
    return now.strftime("%Y%m%dT%H%M%S.") + f"{now.microsecond // 1000:03d}Z"


@dataclass
class CaptureResult:
    """What a capture produced; ``folder`` is the completed capture folder."""

    capture_id: str
    folder: Path
    registration: dict
    reconstruction: dict
    timings_s: dict
    residuals_mm: np.ndarray = field(repr=False, default_factory=lambda: np.empty(0))

    @property
    def status(self) -> str:
        return self.registration.get("status", "failed")


def _camera_meshes(meshes: dict, T_mri_to_camera: np.ndarray) -> dict:
    return {k: (apply_transform(T_mri_to_camera, v), f) for k, (v, f) in meshes.items()}


def render_outputs(left_rgb, meshes_mri: dict, T_mri_to_camera, calib: StereoCalibration, status: str, reason: str,
                   surface=None, extras: dict | None = None):
    """Scene (GLB bytes) and overlay image for one transform; shared by capture and nudge."""
    from .scene.gltf import build_capture_scene
    from .scene.overlay import render_overlay

    t0 = time.perf_counter()
    scene = build_capture_scene(meshes_mri, T_mri_to_camera, surface, extras or {})
    glb = scene.to_glb()
    t1 = time.perf_counter()
    drawn = {k: v for k, v in meshes_mri.items() if k in OVERLAY_ORGANS or k.startswith("tumor_")}
    overlay = render_overlay(left_rgb, _camera_meshes(drawn, T_mri_to_camera), calib.left.K, calib.left.dist,
                             status=status, reason=reason)
    t2 = time.perf_counter()
    return glb, overlay, {"scene": t1 - t0, "overlay": t2 - t1}


def write_report(path: Path, case: Case, capture_id: str, registration: dict, reconstruction: dict,
                 timings: dict, truth_errors: dict | None = None, served: dict | None = None) -> None:
    """``report.md``: status, residuals, per-stage timings (no patient identifiers)."""
    reg = registration
    lines = [
        f"# Capture {capture_id}",
        "",
        f"Case: {case.display_name} · ralpmr {__version__}",
        "",
        f"**Registration: {reg.get('status', '?')}**" + (f" — {reg['reason']}" if reg.get("reason") else ""),
        "",
        "| quantity | value |",
        "|---|---|",
    ]
    for key, unit in (("mean_residual_mm", "mm"), ("median_residual_mm", "mm"), ("p95_residual_mm", "mm"),
                      ("inlier_fraction", ""), ("coverage", "")):
        if reg.get(key) is not None:
            lines.append(f"| {key} | {reg[key]:.3f} {unit} |")
    rec_counts = reconstruction.get("counts", {})
    lines += [f"| stereo points | {rec_counts.get('points', '?')} |",
              f"| valid fraction | {reconstruction.get('valid_fraction', float('nan')):.3f} |"]
    if reconstruction.get("warnings"):
        lines.append(f"| reconstruction warnings | {', '.join(reconstruction['warnings'])} |")
    if truth_errors:
        lines += ["", "Against the phantom's ground truth (demo cases only):", "", "| error | value |", "|---|---|"]
        lines += [f"| {k} | {v:.3f} |" for k, v in truth_errors.items()]
    lines += ["", "| stage | seconds |", "|---|---|"]
    lines += [f"| {k} | {v:.3f} |" for k, v in timings.items()]
    if served:
        lines += ["", f"Served by `ralpmr serve` (flow run `{served.get('flow_run_id')}`):", "",
                  "| served | seconds |", "|---|---|"]
        lines += [f"| {k} | {served[k]:.3f} |" for k in ("queue_s", "round_trip_s") if served.get(k) is not None]
    lines += ["", "![overlay](overlay.png)", "", "![registration error](error_histogram.png)", "",
              "Scene: [scene.glb](scene.glb) (glTF 2.0, left camera frame).", ""]
    atomic_write_text(path, "\n".join(lines))


def truth_errors_for(case: Case, T_mri_to_camera) -> dict | None:
    """Errors against ``truth/truth.json`` when the case is a phantom (demo), else None."""
    tj = case.root / "truth" / "truth.json"
    if not tj.is_file():
        return None
    import json

    from .transforms import rotation_angle_deg

    truth = json.loads(tj.read_text())
    T_true = np.asarray(truth["T_mri_to_camera"], dtype=float)
    T = np.asarray(T_mri_to_camera, dtype=float)
    out = {"rotation_error_deg": rotation_angle_deg(T[:3, :3], T_true[:3, :3])}
    for name, key in (("prostate_centre_error_mm", "prostate_center_mri"), ("tumour_tre_mm", "tumor_centroid_mri")):
        if truth.get(key) is not None:
            p = np.asarray(truth[key], dtype=float)
            out[name] = float(np.linalg.norm(apply_transform(T, p) - apply_transform(T_true, p)))
    return out


def run_capture(case_path, left_path, right_path, calibration_path=None, capture_id: str | None = None, *,
                registration_path=None, reconstruction_params=None, registration_options=None,
                progress_callback=None, preop_loader=None, served: dict | None = None) -> CaptureResult:
    """Reconstruct, register and build the scene for one stereo pair.

    Parameters
    ----------
    case_path
        Case folder with ``preop/`` (run ``ralpmr preop`` first).
    left_path, right_path
        The stereo pair (any format OpenCV reads).
    calibration_path
        Stereo calibration; default the case's ``calibration.json``.
    capture_id
        Folder name under ``captures/``; default a UTC timestamp.  An existing id is an error.
    progress_callback
        Called as ``callback(stage, fraction_done)`` after each stage (the flow's progress artifact).
    registration_path
        A ``registration.json`` (e.g. from ``ralpmr register --landmarks``) whose
        ``T_mri_to_camera`` is used instead of the automatic registration.
    preop_loader
        ``loader(preop_dir) -> preop`` (default :func:`ralpmr.preop_cache.load_preop_fast`, the
        compact bundle); ``ralpmr serve`` passes its in-memory cache.
    served
        For a capture run by the server: ``flow_run_id``, ``queue_s`` (request → work starts) and
        ``requested_at`` (epoch seconds of the request); ``registration.json`` and the report then
        carry them and ``round_trip_s`` (request → capture folder complete).

    Returns
    -------
    CaptureResult
    """
    t_start = time.perf_counter()
    timings: dict[str, float] = {}
    case = open_case(case_path, need=("preop",))
    calib_path = Path(calibration_path) if calibration_path else case.require_calibration()
    calib = load_calibration(calib_path)
    explicit_id = capture_id is not None
    capture_id = capture_id or new_capture_id()
    if "/" in capture_id or capture_id.startswith("."):
        raise InputDataError(f"capture id {capture_id!r} must be a plain folder name")
    if case.capture_dir(capture_id).exists():
        raise CaseError(f"capture {capture_id} already exists (captures are never overwritten)",
                        path=case.capture_dir(capture_id))

    from .preop_cache import load_preop_fast
    from .stereo.reconstruct import load_stereo_pair, reconstruct_stereo

    with Steps(list(STAGES), desc="capture", callback=progress_callback) as steps:
        left_rgb, right_rgb = load_stereo_pair(left_path, right_path, calib)  # size check before any work
        preop = (preop_loader or load_preop_fast)(case.preop_dir)
        timings["load"] = time.perf_counter() - t_start
        steps.next("load")

        t = time.perf_counter()
        rec = reconstruct_stereo(left_rgb, right_rgb, calib, reconstruction_params)
        timings["reconstruct"] = time.perf_counter() - t
        steps.next("reconstruct")

        t = time.perf_counter()
        if registration_path is not None:
            registration, residuals = _registration_from_file(Path(registration_path), preop, rec)
        else:
            from .register.fuzzy import register_surface

            result = register_surface(
                preop["points"]["prostate"], preop["normals"]["prostate"], rec.points,
                data_pixels=rec.pixels, image_size=calib.image_size, K=calib.left.K,
                reconstruction_flags=list(rec.warnings), options=registration_options,
            )
            registration = result.to_dict()
            residuals = np.asarray(getattr(result, "residuals_mm", np.empty(0)))
            registration.setdefault("method", "fuzzy")
        timings["register"] = time.perf_counter() - t
        steps.next("register")

        status = registration.get("status", "failed")
        T = np.asarray(registration["T_mri_to_camera"], dtype=float) if registration.get("T_mri_to_camera") else np.eye(4)
        extras = {"case_id": case.case_id, "capture_id": capture_id,
                  "time_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                  "software": f"ralpmr {__version__}", "registration_status": status}
        # the file's own PNG/JPEG bytes are embedded as they are: no re-encoding of a 1.3 MP texture
        texture = Path(left_path).read_bytes() if Path(left_path).suffix.lower() in (".png", ".jpg", ".jpeg") else left_rgb
        surface = (rec.points, rec.faces, rec.uv, texture) if len(rec.faces) else None
        meshes = preop["meshes"] if status == "ok" else {}
        glb, overlay, t_render = render_outputs(left_rgb, meshes, T, calib, status, registration.get("reason", ""),
                                                surface, extras)
        timings["scene"] = t_render["scene"]
        steps.next("scene")
        timings["overlay"] = t_render["overlay"]
        steps.next("overlay")

        t = time.perf_counter()
        final = case.capture_dir(capture_id)
        for attempt in range(100):
            try:
                with atomic_directory(final) as tmp:
                    _write_capture(tmp, case, capture_id, left_path, right_path, rec, left_rgb, registration,
                                   residuals, glb, overlay, timings, t_start, served)
                break
            except FileExistsError:
                if explicit_id:
                    raise CaseError(f"capture {capture_id} already exists (captures are never overwritten)",
                                    path=final) from None
                capture_id = f"{capture_id.split('-')[0]}-{attempt + 2}"
                final = case.capture_dir(capture_id)
        steps.next("write")

    reg_doc = _read_json(final / "registration.json")
    return CaptureResult(capture_id, final, reg_doc, rec_summary(rec), reg_doc["timings_s"], residuals)


def rec_summary(rec) -> dict:
    return {"counts": {**dict(rec.counts), "points": int(len(rec.points)), "faces": int(len(rec.faces))},
            "valid_fraction": float(rec.valid_fraction), "warnings": list(rec.warnings),
            "timings_s": dict(rec.timings_s)}


def _read_json(path: Path) -> dict:
    import json

    return json.loads(path.read_text())


def _registration_from_file(path: Path, preop: dict, rec) -> tuple[dict, np.ndarray]:
    """Use a given registration (landmarks or a colleague's) and score it on this capture's points."""
    doc = _read_json(path) if path.is_file() else None
    if doc is None:
        raise InputDataError("registration file not found", path=path)
    try:
        T = transform_from_list(doc["T_mri_to_camera"], "T_mri_to_camera")
    except (KeyError, ValueError) as exc:
        raise InputDataError(f"registration has no valid T_mri_to_camera ({exc})", path=path) from None
    residuals = surface_distances(preop["meshes"]["prostate"], T, rec.points)
    out = dict(doc)
    out.setdefault("status", "ok")
    out.setdefault("reason", "")
    out["source"] = str(path)
    return out, residuals


def surface_distances(mesh_mri, T_mri_to_camera, points_cam, max_points: int = 20000) -> np.ndarray:
    """Unsigned distance (mm) of camera-frame points to a transformed pre-op mesh."""
    from .shape.metrics import point_to_mesh_distance

    V, F = mesh_mri
    return point_to_mesh_distance(np.asarray(points_cam)[:max_points], apply_transform(T_mri_to_camera, V), F)


def _write_capture(tmp: Path, case, capture_id, left_path, right_path, rec, left_rgb, registration, residuals,
                   glb, overlay, timings, t_start, served: dict | None = None) -> None:
    from .io.atomic import atomic_write_bytes
    from .scene.overlay import write_png
    from .scene.plots import error_histogram_png
    from .stereo.reconstruct import write_reconstruction

    t_write = time.perf_counter()
    shutil.copyfile(left_path, tmp / ("left" + (Path(left_path).suffix.lower() or ".png")))
    shutil.copyfile(right_path, tmp / ("right" + (Path(right_path).suffix.lower() or ".png")))
    write_reconstruction(tmp, rec, left_rgb, write_surface=False)
    atomic_write_bytes(tmp / "scene.glb", glb)
    write_png(tmp / "overlay.png", overlay)
    if len(residuals):
        # The points on the gland (as the table's residuals): the tissue around it would
        # otherwise fill the histogram with a long tail that says nothing about the fit.
        near = np.abs(residuals[np.isfinite(residuals)])
        near = near[near < INLIER_THRESHOLD_MM]
        title = (f"Capture {capture_id}: points within {INLIER_THRESHOLD_MM:g} mm of the prostate "
                 f"({len(near)} of {len(residuals)})")
        atomic_write_bytes(tmp / "error_histogram.png",
                           error_histogram_png(near, title=title, max_mm=INLIER_THRESHOLD_MM,
                                               renderer="opencv"))  # matplotlib's first figure costs ~1 s
    # registration.json and report.md follow within milliseconds; their time is not counted
    timings["write"] = time.perf_counter() - t_write
    timings["total"] = time.perf_counter() - t_start
    registration = dict(registration)
    registration["timings_s"] = {k: round(float(v), 4) for k, v in timings.items()}
    registration["capture_id"] = capture_id
    registration.setdefault("history", [{
        "time_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "user": _user(), "action": "automatic" if registration.get("method", "fuzzy") != "landmarks" else "landmarks",
        "T_mri_to_camera": registration.get("T_mri_to_camera"),
    }])
    truth = truth_errors_for(case, registration["T_mri_to_camera"]) if registration.get("T_mri_to_camera") else None
    if truth:
        registration["truth_errors"] = truth
    if served:
        registration["served"] = served_timings(served)
    atomic_write_json(tmp / "registration.json", registration)
    write_report(tmp / "report.md", case, capture_id, registration, rec_summary(rec), registration["timings_s"], truth,
                 registration.get("served"))


def served_timings(served: dict) -> dict:
    """``flow_run_id``, ``queue_s`` and ``round_trip_s`` (request → capture complete, now) of a served capture."""
    out = {"flow_run_id": served.get("flow_run_id")}
    if served.get("queue_s") is not None:
        out["queue_s"] = round(float(served["queue_s"]), 4)
    if served.get("requested_at") is not None:
        out["round_trip_s"] = round(time.time() - float(served["requested_at"]), 4)
    return out


def _user() -> str:
    try:
        return getpass.getuser()
    except Exception:  # no passwd entry in some containers
        return os.environ.get("USER", "unknown")


def nudge_capture(case_path, capture_id: str, rotate_deg=(0.0, 0.0, 0.0), translate_mm=(0.0, 0.0, 0.0), *,
                  registration_path=None, user: str | None = None) -> dict:
    """Apply the surgeon's manual correction to a capture's registration.

    The correction is in the left camera frame, about the registered prostate centre:
    ``T_new = Tr(c + t) · R(rx, ry, rz) · Tr(−c) · T_current`` with ``c`` the prostate centre in
    camera mm, so a rotation turns the model in place and a translation slides it in camera
    axes (x right, y down, z away from the camera).  With *registration_path*, that file's
    transform (e.g. from landmarks) replaces the current one first.

    ``scene.glb`` and ``overlay.png`` are rewritten for the corrected transform; the automatic
    ones are kept once as ``scene_auto.glb`` / ``overlay_auto.png``; ``registration.json`` keeps
    ``T_mri_to_camera_auto`` and a ``history`` entry (who, when, what).
    """
    from .io.atomic import atomic_write_bytes
    from .scene.overlay import write_png
    from .shape.preop import load_preop
    from .transforms import make_transform, rotation_from_euler_deg

    case = open_case(case_path, need=("preop",))
    folder = case.capture_dir(capture_id)
    reg_path = folder / "registration.json"
    if not reg_path.is_file():
        raise CaseError(f"no capture {capture_id} (expected {reg_path})", path=case.root)
    reg = _read_json(reg_path)
    preop = load_preop(case.preop_dir)
    if registration_path is not None:
        given = _read_json(Path(registration_path)) if Path(registration_path).is_file() else None
        if given is None:
            raise InputDataError("registration file not found", path=registration_path)
        T_current = transform_from_list(given["T_mri_to_camera"], "T_mri_to_camera")
        action_source = str(registration_path)
    elif reg.get("T_mri_to_camera") is not None:
        T_current = transform_from_list(reg["T_mri_to_camera"], "T_mri_to_camera")
        action_source = None
    else:
        raise CaseError("capture has no transform to correct; give --use-registration", path=reg_path)
    centre = apply_transform(T_current, np.asarray(preop["points"]["prostate"]).mean(axis=0))
    R = rotation_from_euler_deg(*rotate_deg)
    T_corr = make_transform(np.eye(3), centre + np.asarray(translate_mm, float)) @ make_transform(R, np.zeros(3)) \
        @ make_transform(np.eye(3), -centre)
    T_new = T_corr @ T_current

    left = next((p for p in folder.glob("left.*")), None)
    if left is None:
        raise CaseError("capture folder has no left image", path=folder)
    import cv2

    left_rgb = cv2.cvtColor(cv2.imread(str(left), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    calib = load_calibration(case.require_calibration())
    from .io.ply import read_ply

    pts = read_ply(folder / "points.ply")["vertices"]
    extras = {"case_id": case.case_id, "capture_id": capture_id,
              "time_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
              "software": f"ralpmr {__version__}", "registration_status": "ok (manually corrected)"}
    glb, overlay, _ = render_outputs(left_rgb, preop["meshes"], T_new, calib, "ok", "", None, extras)
    if not (folder / "scene_auto.glb").exists():
        shutil.copyfile(folder / "scene.glb", folder / "scene_auto.glb")
        shutil.copyfile(folder / "overlay.png", folder / "overlay_auto.png")
    atomic_write_bytes(folder / "scene.glb", glb)
    write_png(folder / "overlay.png", overlay)
    residuals = surface_distances(preop["meshes"]["prostate"], T_new, pts)
    reg.setdefault("T_mri_to_camera_auto", reg.get("T_mri_to_camera"))
    reg.setdefault("status_auto", reg.get("status"))
    reg.setdefault("history", [])
    reg["history"].append({
        "time_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"), "user": user or _user(),
        "action": "nudge", "rotate_deg": [float(v) for v in rotate_deg], "translate_mm": [float(v) for v in translate_mm],
        "about_point_camera_mm": centre.tolist(), "from_registration": action_source,
        "T_mri_to_camera": transform_to_list(T_new),
    })
    reg["T_mri_to_camera"] = transform_to_list(T_new)
    reg["status"] = "ok"
    reg["reason"] = "manually corrected"
    reg.update({k: (v if np.isfinite(v) else None) for k, v in residual_summary(residuals).items()})
    truth = truth_errors_for(case, T_new)
    if truth:
        reg["truth_errors"] = truth
    atomic_write_json(reg_path, reg)
    return reg
