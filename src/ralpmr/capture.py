"""The intra-operative capture: reconstruct → register → scene, one folder per capture.

``run_capture`` is what ``ralpmr capture`` and the ``capture`` Prefect flow call.  It writes
``CASE/captures/<id>/`` atomically (built under a hidden ``.partial`` name, renamed when
complete) and never overwrites an existing capture.
"""

from __future__ import annotations

import getpass
import os
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from . import __version__
from .case import Case, open_case
from .case import check_name as check_name  # the one id/name check, re-exported for the viewer's HTTP API
from .case import resolve_case as resolve_case
from .errors import CaseError, InputDataError
from .io.atomic import atomic_directory, atomic_write_text, to_json
from .io.calibration import StereoCalibration, load_calibration
from .log import get_logger
from .pipeline.record import CaptureRecord as CaptureRecord
from .pipeline.record import writing
from .pipeline.score import score_registration
from .progress import Steps
from .register.result import INLIER_THRESHOLD_MM
from .transforms import apply_transform, transform_from_list, transform_to_list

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
                   surface=None, extras: dict | None = None, masks=None, masked_points=None):
    """Scene (GLB bytes) and overlay image for one transform; shared by capture and nudge.

    *masks* (:class:`ralpmr.stereo.segment.SceneMasks`) and *masked_points* (camera mm): what
    scene understanding kept out of the registration, shown tinted in the overlay and as a
    point cloud in the scene.
    """
    from .scene.gltf import build_capture_scene
    from .scene.masked import add_masked_points, draw_masked_regions
    from .scene.overlay import render_overlay

    t0 = time.perf_counter()
    # The `endoscope` camera lets a viewer show the scene exactly as overlay.png does.
    scene = build_capture_scene(meshes_mri, T_mri_to_camera, surface, extras or {}, camera_matrix=calib.left.K,
                                image_size=left_rgb.shape[1::-1])
    if masked_points is not None and len(masked_points):
        add_masked_points(scene, masked_points)
    glb = scene.to_glb()
    t1 = time.perf_counter()
    drawn = {k: v for k, v in meshes_mri.items() if k in OVERLAY_ORGANS or k.startswith("tumor_")}
    base = left_rgb if masks is None else draw_masked_regions(left_rgb, masks)
    overlay = render_overlay(base, _camera_meshes(drawn, T_mri_to_camera), calib.left.K, calib.left.dist,
                             status=status, reason=reason)
    t2 = time.perf_counter()
    return glb, overlay, {"scene": t1 - t0, "overlay": t2 - t1}


def report_markdown(case: Case, capture_id: str, registration: dict, reconstruction: dict, timings: dict,
                    truth_errors: dict | None = None, *, files: tuple[str, ...] | set[str] = (),
                    served: dict | None = None) -> str:
    """``report.md`` text: status, residuals, per-stage timings (no patient identifiers).

    *files* are the names the capture has; the report links only those (a histogram that
    was never written is not linked).
    """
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
                      ("inlier_fraction", ""), ("coverage", ""), ("confidence", ""), ("predicted_tre_mm", "mm"),
                      ("predicted_rotation_deg", "°")):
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
        lines += [f"| {k} | {v:.3f} |" for k, v in served.items() if k.endswith("_s") and v is not None]
    lines += [""]
    if "overlay.png" in files:
        lines += ["![overlay](overlay.png)", ""]
    if "error_histogram.png" in files:
        lines += ["![registration error](error_histogram.png)", ""]
    if "scene.glb" in files:
        lines += ["Scene: [scene.glb](scene.glb) (glTF 2.0, left camera frame).", ""]
    return "\n".join(lines)


def write_report(path: Path, case: Case, capture_id: str, registration: dict, reconstruction: dict,
                 timings: dict, truth_errors: dict | None = None) -> None:
    """Write :func:`report_markdown` to *path*, linking the files present beside it."""
    present = {p.name for p in Path(path).parent.iterdir()} if Path(path).parent.is_dir() else set()
    atomic_write_text(path, report_markdown(case, capture_id, registration, reconstruction, timings, truth_errors,
                                            files=present))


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
    if truth.get("tumor_centroid_camera") is not None and truth.get("tumor_centroid_mri") is not None:
        # a surgical phantom: the gland is deformed, the tumour is where the deformation moved it
        out["tumour_tre_displaced_mm"] = float(np.linalg.norm(
            apply_transform(T, np.asarray(truth["tumor_centroid_mri"], dtype=float))
            - np.asarray(truth["tumor_centroid_camera"], dtype=float)))
    return out


def run_capture(case_path, left_path, right_path, calibration_path=None, capture_id: str | None = None, *,
                registration_path=None, reconstruction_params=None, registration_options=None,
                progress_callback=None, source: str = "cli", preop_loader=None,
                served: dict | None = None) -> CaptureResult:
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
    source
        Who asked (``"cli"``, ``"flow"``, ``"viewer"``), for the history entry.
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
    capture_id = new_capture_id() if capture_id is None else capture_id  # "" is a bad id, not "none given"
    if case.capture_dir(capture_id).exists():  # capture_dir checks the id (one check for every command)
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
        masks, masked_points = None, None
        if registration_path is not None:
            registration, residuals = _registration_from_file(Path(registration_path), preop, rec)
        else:
            result, masks, masked_points, seg_s = register_capture(preop, rec, left_rgb, calib, registration_options)
            timings["segment"] = seg_s
            registration = result.to_dict()
            residuals = np.asarray(getattr(result, "residuals_mm", np.empty(0)))
            registration.setdefault("method", "fuzzy")
            if masks is not None:
                registration["scene_understanding"] = {"masked_fraction": masks.fractions(),
                                                       **result.extras.get("view", {})}
        timings["register"] = time.perf_counter() - t
        steps.next("register")

        status = registration.get("status", "failed")
        T = np.asarray(registration["T_mri_to_camera"], dtype=float) if registration.get("T_mri_to_camera") else np.eye(4)
        if registration.get("T_mri_to_camera"):
            # every path reports the same scorer's numbers (a zero nudge changes none); the
            # fit's own figures (its objective's residuals) stay under "fit"
            registration["fit"] = {k: registration.get(k) for k in
                                   ("mean_residual_mm", "median_residual_mm", "p95_residual_mm", "inlier_fraction")}
            summary, residuals = score_registration(preop, T, rec.points)
            registration.update(summary)
        extras = {"case_id": case.case_id, "capture_id": capture_id,
                  "time_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                  "software": f"ralpmr {__version__}", "registration_status": status}
        # the file's own PNG/JPEG bytes are embedded as they are: no re-encoding of a 1.3 MP texture
        texture = Path(left_path).read_bytes() if Path(left_path).suffix.lower() in (".png", ".jpg", ".jpeg") else left_rgb
        surface = (rec.points, rec.faces, rec.uv, texture) if len(rec.faces) else None
        meshes = preop["meshes"] if status == "ok" else {}
        glb, overlay, t_render = render_outputs(left_rgb, meshes, T, calib, status, registration.get("reason", ""),
                                                surface, extras, masks=masks, masked_points=masked_points)
        timings["scene"] = t_render["scene"]
        steps.next("scene")
        timings["overlay"] = t_render["overlay"]
        steps.next("overlay")

        t = time.perf_counter()
        final = case.capture_dir(capture_id)
        for attempt in range(100):
            try:
                with writing(final), atomic_directory(final) as tmp:
                    _write_capture(tmp, case, capture_id, left_path, right_path, rec, left_rgb, registration,
                                   residuals, glb, overlay, timings, t_start, calib, source, served)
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


def register_capture(preop: dict, rec, left_rgb, calib: StereoCalibration, options=None, *, scene_understanding=True):
    """Scene understanding + registration of one capture (:func:`ralpmr.register.visible.register_view`).

    The left image is segmented (:func:`ralpmr.stereo.segment.segment_scene`); instrument, fat,
    specular, blood and smoke points stay out of the fit; the bladder, seminal vesicles,
    urethra and bundles of the pre-op models are context; the tumour is the target of the
    predicted error.

    Returns
    -------
    (RegistrationResult, SceneMasks or None, masked points (K, 3), segmentation seconds)
    """
    from .geometry import mesh_centroid
    from .register.visible import VISIBLE_STRUCTURES, register_view
    from .stereo.segment import segment_scene

    t = time.perf_counter()
    masks = segment_scene(left_rgb) if scene_understanding else None
    seg_s = time.perf_counter() - t
    ctx = [o for o in VISIBLE_STRUCTURES if o in preop["points"] and preop["normals"].get(o) is not None]
    tumours = sorted(k for k in preop["meshes"] if k.startswith("tumor_"))
    target = mesh_centroid(*preop["meshes"][tumours[0]]) if tumours else None
    result, info = register_view(
        preop["points"]["prostate"], preop["normals"]["prostate"], rec.points, rec.pixels, calib.image_size,
        calib.left.K, excluded=None if masks is None else masks.excluded,
        instrument=None if masks is None else masks.instrument,
        context_points=np.concatenate([preop["points"][o] for o in ctx]) if ctx else None,
        context_normals=np.concatenate([preop["normals"][o] for o in ctx]) if ctx else None,
        target_mri=target, step_px=rec.counts.get("step_px"), reconstruction_flags=list(rec.warnings),
        options=options)
    result.extras.setdefault("view", {})["context_structures"] = ctx
    return result, masks, rec.points[~info["keep"]], seg_s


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
        transform_from_list(doc["T_mri_to_camera"], "T_mri_to_camera")  # checked here, scored by run_capture
    except (KeyError, ValueError) as exc:
        raise InputDataError(f"registration has no valid T_mri_to_camera ({exc})", path=path) from None
    out = dict(doc)
    out.setdefault("status", "ok")
    out.setdefault("reason", "")
    out["source"] = str(path)
    return out, np.empty(0)  # scored by run_capture with score_registration, like the automatic result


def _histogram_png(capture_id: str, residuals) -> bytes | None:
    """The error histogram of the points on the gland, or None when there are no residuals."""
    from .scene.plots import error_histogram_png

    residuals = np.asarray(residuals, dtype=float)
    if not len(residuals):
        return None
    # The points on the gland (as the table's residuals): the tissue around it would
    # otherwise fill the histogram with a long tail that says nothing about the fit.
    near = np.abs(residuals[np.isfinite(residuals)])
    near = near[near < INLIER_THRESHOLD_MM]
    title = (f"Capture {capture_id}: points within {INLIER_THRESHOLD_MM:g} mm of the prostate "
             f"({len(near)} of {len(residuals)})")
    return error_histogram_png(near, title=title, max_mm=INLIER_THRESHOLD_MM,
                               renderer="opencv")  # matplotlib's first figure costs ~1 s


def _history_entry(action: str, T, *, user: str | None, source: str, **more) -> dict:
    return {"time_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"), "user": user or _user(),
            "action": action, "source": source, **more,
            "T_mri_to_camera": None if T is None else transform_to_list(np.asarray(T, dtype=float))}


def _write_capture(tmp: Path, case, capture_id, left_path, right_path, rec, left_rgb, registration, residuals,
                   glb, overlay, timings, t_start, calib, source="cli", served: dict | None = None) -> None:
    from .pipeline.record import surface_npz, write_new_capture
    from .scene.overlay import encode_png
    from .stereo.reconstruct import write_reconstruction

    t_write = time.perf_counter()
    write_reconstruction(tmp, rec, left_rgb, write_surface=False)
    capture_files = {
        "left" + (Path(left_path).suffix.lower() or ".png"): Path(left_path),
        "right" + (Path(right_path).suffix.lower() or ".png"): Path(right_path),
        "calibration.json": to_json(calib.to_dict()).encode(),
    }
    if len(rec.faces):
        capture_files["surface.npz"] = surface_npz(rec.points, rec.faces, rec.uv)
    revision = {"scene.glb": glb, "overlay.png": encode_png(overlay)}
    hist = _histogram_png(capture_id, residuals)
    if hist is not None:
        revision["error_histogram.png"] = hist
    # registration.json and report.md follow within milliseconds; their time is not counted
    timings["write"] = time.perf_counter() - t_write
    timings["total"] = time.perf_counter() - t_start
    registration = dict(registration)
    registration["timings_s"] = {k: round(float(v), 4) for k, v in timings.items()}
    registration["capture_id"] = capture_id
    registration.setdefault("history", [_history_entry(
        "automatic" if registration.get("method", "fuzzy") != "landmarks" else "landmarks",
        registration.get("T_mri_to_camera"), user=None, source=source)])
    truth = truth_errors_for(case, registration["T_mri_to_camera"]) if registration.get("T_mri_to_camera") else None
    if truth:
        registration["truth_errors"] = truth
    if served:
        registration["served"] = served_timings(served)
    revision["registration.json"] = to_json(registration).encode()
    revision["report.md"] = report_markdown(case, capture_id, registration, rec_summary(rec),
                                            registration["timings_s"], truth,
                                            files=set(revision) | {"report.md"},
                                            served=registration.get("served")).encode()
    write_new_capture(tmp, capture_files, revision)


def served_timings(served: dict) -> dict:
    """``flow_run_id``, the flow's ``*_s`` marks and ``round_trip_s`` (request → capture complete, now) of a served capture.

    The marks are seconds from the request: ``claimed_s`` (the warm service claimed the run),
    ``queue_s`` (the flow started), ``pipeline_start_s`` (this capture started).
    """
    out = {"flow_run_id": served.get("flow_run_id")}
    for key in ("claimed_s", "queue_s", "pipeline_start_s"):
        if served.get(key) is not None:
            out[key] = round(float(served[key]), 4)
    if served.get("requested_at") is not None:
        out["round_trip_s"] = round(time.time() - float(served["requested_at"]), 4)
    return out


def _user() -> str:
    try:
        return getpass.getuser()
    except Exception:  # no passwd entry in some containers
        return os.environ.get("USER", "unknown")


def _vector3(values, what: str) -> np.ndarray:
    try:
        v = np.asarray(values, dtype=float).reshape(3)
    except (TypeError, ValueError):
        raise InputDataError(f"{what} must be three numbers, got {values!r}") from None
    if not np.all(np.isfinite(v)):
        raise InputDataError(f"{what} must be finite numbers, got {list(v)}")
    return v


def _rigid(T, what: str) -> np.ndarray:
    """A 4x4 rigid transform (orthonormal rotation within 1e-6), or InputDataError."""
    try:
        T = np.asarray(T, dtype=float).reshape(4, 4)
    except (TypeError, ValueError):
        raise InputDataError(f"{what} must be a 4x4 matrix") from None
    R = T[:3, :3]
    if not np.all(np.isfinite(T)) or np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-9 \
            or np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
        raise InputDataError(f"{what} is not a rigid transform (rotation not orthonormal, or last row not 0 0 0 1)")
    return T


def _new_revision(case: Case, record, preop: dict, reg: dict, T_new: np.ndarray, entry: dict, reason: str) -> dict:
    """Build and swap in the capture's next revision for *T_new* (call under the record's lock)."""
    from .scene.overlay import encode_png
    from .stereo.reconstruct import read_image_rgb

    left_path = record.left_image()
    left_rgb = read_image_rgb(left_path)
    calib_path = record.calibration_path() or case.require_calibration()
    calib = load_calibration(calib_path)
    summary, residuals = score_registration(preop, T_new, record.points())
    reg = dict(reg)
    reg.setdefault("T_mri_to_camera_auto", reg.get("T_mri_to_camera"))
    reg.setdefault("status_auto", reg.get("status"))
    reg["history"] = list(reg.get("history") or []) + [entry]
    reg["T_mri_to_camera"] = transform_to_list(T_new)
    reg["status"] = "ok"
    reg["reason"] = reason
    reg.update(summary)
    truth = truth_errors_for(case, T_new)
    if truth:
        reg["truth_errors"] = truth
    saved = record.surface()
    surface = None
    if saved is not None:
        texture = left_path.read_bytes() if left_path.suffix.lower() in (".png", ".jpg", ".jpeg") else left_rgb
        surface = (*saved, texture)
    extras = {"case_id": case.case_id, "capture_id": record.capture_id,
              "time_utc": entry["time_utc"], "software": f"ralpmr {__version__}",
              "registration_status": f"ok ({reason})"}
    glb, overlay, _ = render_outputs(left_rgb, preop["meshes"], T_new, calib, "ok", "", surface, extras)
    files = {"scene.glb": glb, "overlay.png": encode_png(overlay)}
    hist = _histogram_png(record.capture_id, residuals)
    if hist is not None:
        files["error_histogram.png"] = hist
    files["registration.json"] = to_json(reg).encode()
    files["report.md"] = report_markdown(case, record.capture_id, reg, record.reconstruction_summary(),
                                         reg.get("timings_s", {}), truth, files=set(files) | {"report.md"}).encode()
    record.add_revision(files)
    return reg


def nudge_capture(case_path, capture_id: str, rotate_deg=(0.0, 0.0, 0.0), translate_mm=(0.0, 0.0, 0.0), *,
                  T_correction=None, registration_path=None, user: str | None = None, source: str = "cli") -> dict:
    """Apply the surgeon's manual correction to a capture's registration, as one atomic change.

    The correction is in the left camera frame, about the registered prostate centre:
    ``T_new = Tr(c + t) · R(rx, ry, rz) · Tr(−c) · T_current`` with ``c`` the prostate centre in
    camera mm, so a rotation turns the model in place and a translation slides it in camera
    axes (x right, y down, z away from the camera).  With *T_correction* (4x4, left camera
    frame, mm) ``T_new = T_correction · T_current`` instead.  With *registration_path*, that
    file's transform (e.g. from landmarks) replaces the current one first.

    The result is a new revision of the capture (see :mod:`ralpmr.pipeline.record`):
    ``scene.glb`` (with the saved stereo surface), ``overlay.png``, ``error_histogram.png``,
    ``report.md`` and ``registration.json`` for the corrected transform, swapped in with one
    rename.  The automatic result stays as ``scene_auto.glb`` / ``overlay_auto.png`` and
    ``T_mri_to_camera_auto``; ``history`` gains one entry (who, when, what, from where).
    Concurrent nudges of one capture run one after the other and both land in the history.

    Returns
    -------
    dict
        The new ``registration.json`` content.
    """
    from .shape.preop import load_preop
    from .transforms import make_transform, rotation_from_euler_deg

    case = open_case(case_path, need=("preop",))
    record = case.open_capture(capture_id)
    rotate_deg = _vector3(rotate_deg, "rotate_deg")
    translate_mm = _vector3(translate_mm, "translate_mm")
    if T_correction is not None:
        T_correction = _rigid(T_correction, "T_correction")
    given_T = None
    if registration_path is not None:
        rp = Path(registration_path)
        given = _read_json(rp) if rp.is_file() else None
        if given is None:
            raise InputDataError("registration file not found", path=rp)
        try:
            given_T = transform_from_list(given["T_mri_to_camera"], "T_mri_to_camera")
        except (KeyError, TypeError, ValueError) as exc:
            raise InputDataError(f"registration has no valid T_mri_to_camera ({exc})", path=rp) from None
    preop = load_preop(case.preop_dir)
    with record.lock():
        reg = record.registration()
        if given_T is not None:
            T_current = given_T
        elif reg.get("T_mri_to_camera") is not None:
            T_current = transform_from_list(reg["T_mri_to_camera"], "T_mri_to_camera")
        else:
            raise CaseError("capture has no transform to correct; give --use-registration",
                            path=record.registration_path)
        centre = apply_transform(T_current, np.asarray(preop["points"]["prostate"]).mean(axis=0))
        if T_correction is None:
            R = rotation_from_euler_deg(*rotate_deg)
            T_corr = make_transform(np.eye(3), centre + translate_mm) @ make_transform(R, np.zeros(3)) \
                @ make_transform(np.eye(3), -centre)
        else:
            T_corr = T_correction
        T_new = T_corr @ T_current
        more = {"rotate_deg": rotate_deg.tolist(), "translate_mm": translate_mm.tolist()} if T_correction is None \
            else {"T_correction": transform_to_list(T_correction)}
        entry = _history_entry("nudge", T_new, user=user, source=source, **more,
                               about_point_camera_mm=centre.tolist(),
                               from_registration=None if registration_path is None else str(registration_path))
        return _new_revision(case, record, preop, reg, T_new, entry, "manually corrected")


def revert_capture(case_path, capture_id: str, to_entry: int, *, user: str | None = None, source: str = "cli") -> dict:
    """Undo: a *new* history entry (and revision) restoring the transform of history entry *to_entry*.

    Nothing is deleted: the history keeps every entry, and the revert is one more.

    Parameters
    ----------
    to_entry
        Index into :func:`capture_history` (0 is the automatic result).

    Returns
    -------
    dict
        The new ``registration.json`` content.
    """
    from .shape.preop import load_preop

    case = open_case(case_path, need=("preop",))
    record = case.open_capture(capture_id)
    preop = load_preop(case.preop_dir)
    with record.lock():
        reg = record.registration()
        history = list(reg.get("history") or [])
        is_index = isinstance(to_entry, (int, np.integer)) and not isinstance(to_entry, bool)
        if not is_index or not 0 <= to_entry < len(history):
            raise InputDataError(f"history entry {to_entry!r} does not exist (the capture has entries 0 to "
                                 f"{len(history) - 1})", path=record.registration_path)
        T_old = history[int(to_entry)].get("T_mri_to_camera")
        if T_old is None:
            raise InputDataError(f"history entry {to_entry} has no transform to restore", path=record.registration_path)
        T_new = transform_from_list(T_old, "T_mri_to_camera")
        entry = _history_entry("revert", T_new, user=user, source=source, reverted_to_entry=int(to_entry))
        return _new_revision(case, record, preop, reg, T_new, entry, f"reverted to history entry {int(to_entry)}")


def capture_history(case_path, capture_id: str) -> list[dict]:
    """The capture's history entries, oldest first.

    Each has ``time_utc``, ``user``, ``action`` (``automatic``, ``landmarks``, ``nudge`` or
    ``revert``), ``source`` and ``T_mri_to_camera``.
    """
    case = open_case(case_path)
    return [{"source": "cli", **e} for e in case.open_capture(capture_id).history()]
