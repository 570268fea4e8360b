"""The surgeon's correction of a capture: nudge and undo, each one new revision.

Only what depends on the transform is recomputed (residuals, scene, overlay, histogram,
report); the images, the stereo surface and the points are read from the capture folder.
A correction starts from the capture's current transform, from a given registration, or
(a failed capture's manual alignment) from the scene prior's pose, where the automatic
registration started: never from a pose the registration rejected unless asked to.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from ..case import Case, open_case
from ..errors import CaseError, InputDataError
from ..io.calibration import load_calibration
from ..transforms import (
    apply_transform,
    make_transform,
    rigid_transform_from_list,
    rotation_from_euler_deg,
    transform_from_list,
    transform_to_list,
)
from .capture import registration_from_file
from .record import CaptureRecord
from .records import Preop, Registration, history_entry
from .report import truth_errors_for
from .score import score_registration
from .write import revision_files


def _vector3(values, what: str) -> np.ndarray:
    try:
        v = np.asarray(values, dtype=float).reshape(3)
    except (TypeError, ValueError):
        raise InputDataError(f"{what} must be three numbers, got {values!r}") from None
    if not np.all(np.isfinite(v)):
        raise InputDataError(f"{what} must be finite numbers, got {v.tolist()}")
    return v


def _found_no_pose(reg: Registration) -> bool:
    """Whether *reg* still holds the identity a failed registration writes when it fitted nothing
    ("prostate not visible"): a nudge from it would place the MRI at its LPS coordinates as camera mm."""
    failed = (reg.get("status_auto") or reg.status) == "failed"
    return failed and bool(np.array_equal(np.asarray(reg.T_mri_to_camera, dtype=float), np.eye(4)))


def _current_registration(record: CaptureRecord, base_entry: int | None) -> Registration:
    """The capture's registration (call under its lock); refused when the change was made from an older state.

    *base_entry* is the history entry the caller corrected from (None: no check, as the CLI); a
    correction is applied to the *current* transform, so one made while another client saved
    would silently add to that client's."""
    reg = record.registration()
    current = len(reg.history) - 1
    if base_entry is None or base_entry == current:
        return reg
    last = reg.history[-1] if reg.history else {}
    by = " ".join(str(v) for v in (last.get("action"), last.get("user"), last.get("source")) if v)
    raise CaseError(
        f"the capture changed since this correction was started: entry {current} ({by}, "
        f"{last.get('time_utc', 'time unknown')}) is current, the correction was made from entry {base_entry}; "
        "reload it and correct again",
        path=record.registration_path,
    )


#: Fewest stereo points the scene prior is placed on (below them the pose would be a guess).
MIN_PRIOR_POINTS = 10
#: What a correction started from the scene prior records as its start (history ``started_from``).
SCENE_PRIOR = "scene prior"


def _tissue_points(record: CaptureRecord) -> np.ndarray:
    """The capture's stereo points (camera mm) the registration could fit: ``points.ply`` without the masked
    ones (instruments, fat, speculars: ``surface.npz``), finite and in front of the camera."""
    from scipy.spatial import cKDTree

    points = record.points(record.registration().get("points_sha256"))  # a garbled points.ply is named, not used
    points = points[np.all(np.isfinite(points), axis=1) & (points[:, 2] > 0)]
    _, masked = record.saved_surface()
    if masked is not None and len(masked) and len(points):
        # points.ply holds float32 copies of the masked points: matched to 1 µm
        far, _ = cKDTree(masked).query(points, distance_upper_bound=1e-3)
        points = points[~np.isfinite(far)]
    return points


def _scene_prior_pose(case: Case, record: CaptureRecord, preop: Preop) -> np.ndarray:
    """The registration's start: the RALP view prior's rotation, the translation from the capture's tissue points in
    the central region of the left image, as :func:`ralpmr.register.fuzzy.start_poses` places it."""
    from ..register.prior import initial_transform, select_central_region

    calib = _calibration(case, record)
    d = _tissue_points(record)
    central = d[select_central_region(d, K=calib.left.K, image_size=calib.image_size)]
    d = central if len(central) >= MIN_PRIOR_POINTS else d
    if len(d) < MIN_PRIOR_POINTS:
        raise CaseError(
            f"the capture has only {len(d)} stereo point{'' if len(d) == 1 else 's'} of tissue: there is nothing to "
            "place the scene prior on; "
            "give it a pose with `ralpmr nudge --use-registration`",
            path=record.folder / "points.ply",
        )
    m, n = np.asarray(preop.prostate_points, dtype=float), np.asarray(preop.prostate_normals, dtype=float)
    sm, sd = max(1, len(m) // 4000), max(1, len(d) // 4000)
    return initial_transform(m[::sm], n[::sm], d[::sd])


def scene_prior_pose(case_path, capture_id: str, *, preop_loader=None) -> np.ndarray:
    """``T_mri_to_camera`` of the scene prior for a capture: where a manual alignment with ``from_prior`` starts.

    The RALP view prior's rotation (``docs/coordinates.md``) with the translation the registration derives
    from the capture's tissue points (:func:`ralpmr.register.prior.initial_transform`): the pose the automatic
    registration started from, not one it found.  CaseError when the capture has too few tissue points.
    """
    case = open_case(case_path, need=("preop",))
    record = case.open_capture(capture_id)
    return _scene_prior_pose(case, record, _load_preop(case, preop_loader))


def _calibration(case: Case, record: CaptureRecord):
    """The calibration the capture used: its copy, else (a capture made before copies were kept) the case's."""
    return load_calibration(record.calibration_path() or case.require_calibration())


def _load_preop(case: Case, preop_loader=None) -> Preop:
    """The case's pre-op: from the process's cache (a server's saves re-read nothing) unless given a loader."""
    from ..preop_cache import PREOP_CACHE

    return (preop_loader or PREOP_CACHE.get)(case.preop_dir)


def _nudged(reg: Registration, T_new: np.ndarray, entry: dict, reason: str, summary: dict, case: Case) -> Registration:
    """The registration after the change: the automatic result kept, one more history entry, new numbers."""
    reg = reg.updated(
        T_mri_to_camera_auto=reg.get("T_mri_to_camera_auto", reg.get("T_mri_to_camera")),
        status_auto=reg.get("status_auto", reg.status),
        reason_auto=reg.get("reason_auto", reg.reason),  # why a failed one failed: the page and the report say it
    )
    reg = reg.updated(history=reg.history + [entry], T_mri_to_camera=T_new, status="ok", reason=reason, **summary)
    truth = truth_errors_for(case.root, T_new)
    return reg.updated(truth_errors=truth) if truth else reg


def _new_revision(
    case: Case, record, preop: Preop, reg: Registration, T_new: np.ndarray, entry: dict, reason: str
) -> Registration:
    """Build and swap in the capture's next revision for *T_new* (call under the record's lock)."""
    from ..io.images import read_image_rgb
    from ..scene.images import encode_png
    from .render import histogram_png, overlay_image, scene_glb, texture_of

    left_path = record.left_image()
    calib = _calibration(case, record)
    with ThreadPoolExecutor(3, thread_name_prefix="nudge") as pool:
        left_f = pool.submit(read_image_rgb, left_path)
        # the automatic overlay's masks (instruments, fat, deformed tissue): a zero nudge redraws it pixel for pixel
        masks = record.saved_overlay_masks()
        tinted = SimpleNamespace(**masks) if masks else None
        overlay_f = pool.submit(
            lambda: encode_png(overlay_image(left_f.result(), preop, T_new, calib, "ok", "", tinted))
        )
        summary, residuals = score_registration(preop, T_new, record.points(reg.get("points_sha256")))
        hist_f = pool.submit(histogram_png, record.capture_id, residuals)
        reg = _nudged(reg, T_new, entry, reason, summary, case)
        saved, masked_points = record.saved_surface()
        surface = None if saved is None else (*saved, texture_of(left_path, left_f))
        extras = {
            "case_id": case.case_id,
            "capture_id": record.capture_id,
            "time_utc": entry["time_utc"],
            "registration_status": f"ok ({reason})",
        }
        glb = scene_glb(preop, T_new, calib, surface, extras, masked_points)
        files = revision_files(
            case.display_name, reg, record.reconstruction_summary(), glb, overlay_f.result(), hist_f.result()
        )
    record.add_revision(files)
    return reg


def _start_pose(case: Case, record: CaptureRecord, reg: Registration, preop: Preop, given_T, from_prior: bool):
    """The transform a correction is applied to: the scene prior's, the given one or the current one."""
    if from_prior:
        return _scene_prior_pose(case, record, preop)
    T_current = given_T if given_T is not None else reg.T_mri_to_camera
    if T_current is None or (given_T is None and _found_no_pose(reg)):
        raise CaseError(
            "capture has no transform to correct (its registration found no pose); start it from the scene "
            "prior with `ralpmr nudge --from-prior` or give it one with `ralpmr nudge --use-registration`",
            path=record.registration_path,
        )
    if given_T is None and reg.status == "failed":
        # Its pose is the one the registration rejected (nothing drew it): a small turn of it was saved as "ok".
        raise CaseError(
            f"capture's registration failed ({reg.reason or 'no reason given'}): its pose was rejected, so there is "
            "nothing aligned to correct; start from the scene prior with `ralpmr nudge --from-prior` or give it a "
            "pose with `ralpmr nudge --use-registration`",
            path=record.registration_path,
        )
    return T_current


def _correction(T_current: np.ndarray, preop: Preop, rotate_deg, translate_mm, T_correction):
    """``(T_correction applied on the left, rotation centre in camera mm)``."""
    centre = apply_transform(T_current, np.asarray(preop.prostate_points).mean(axis=0))
    if T_correction is not None:
        return T_correction, centre
    R = rotation_from_euler_deg(*rotate_deg)
    T = (
        make_transform(np.eye(3), centre + translate_mm)
        @ make_transform(R, np.zeros(3))
        @ make_transform(np.eye(3), -centre)
    )
    return T, centre


def nudge_capture(
    case_path,
    capture_id: str,
    rotate_deg=(0.0, 0.0, 0.0),
    translate_mm=(0.0, 0.0, 0.0),
    *,
    T_correction=None,
    registration_path=None,
    user: str | None = None,
    source: str = "cli",
    preop_loader=None,
    base_entry: int | None = None,
    from_prior: bool = False,
) -> Registration:
    """Apply the surgeon's manual correction to a capture's registration, as one atomic change.

    The correction is in the left camera frame, about the registered prostate centre:
    ``T_new = Tr(c + t) · R(rx, ry, rz) · Tr(−c) · T_current`` with ``c`` the prostate centre in
    camera mm, so a rotation turns the model in place and a translation slides it in camera
    axes (x right, y down, z away from the camera).  With *T_correction* (4x4, left camera
    frame, mm) ``T_new = T_correction · T_current`` instead.  With *registration_path*, that
    file's transform (e.g. from landmarks) replaces the current one first; with *from_prior*, the
    scene prior's pose (:func:`scene_prior_pose`, where the automatic registration started) does:
    the manual alignment of a failed capture, whose rejected pose is no start.  The entry then
    records ``started_from: "scene prior"`` and that pose (``T_start_mri_to_camera``).

    The result is a new revision of the capture (the automatic result stays), one more
    ``history`` entry; concurrent nudges of one capture run one after the other.
    *preop_loader* (``loader(preop_dir) -> Preop``) lets a server pass its in-memory cache.
    *base_entry*, if given, is the history entry the correction was made from: CaseError when
    another entry has become current since (the viewer's stale page).
    Returns the new ``registration.json`` content.
    """
    case = open_case(case_path, need=("preop",))
    record = case.open_capture(capture_id)
    rotate_deg = _vector3(rotate_deg, "rotate_deg")
    translate_mm = _vector3(translate_mm, "translate_mm")
    if T_correction is not None:
        try:
            T_correction = rigid_transform_from_list(T_correction, "T_correction")
        except ValueError as exc:
            raise InputDataError(str(exc)) from None
    if from_prior and registration_path is not None:
        raise InputDataError("a correction starts from the scene prior or from a given registration, not both")
    given_T = None if registration_path is None else registration_from_file(Path(registration_path)).T_mri_to_camera
    preop = _load_preop(case, preop_loader)
    with record.lock():
        reg = _current_registration(record, base_entry)
        T_current = _start_pose(case, record, reg, preop, given_T, from_prior)
        T_corr, centre = _correction(T_current, preop, rotate_deg, translate_mm, T_correction)
        T_new = T_corr @ T_current
        more: dict[str, object] = (
            {"rotate_deg": rotate_deg.tolist(), "translate_mm": translate_mm.tolist()}
            if T_correction is None
            else {"T_correction": transform_to_list(T_correction)}
        )
        if from_prior:
            more.update(started_from=SCENE_PRIOR, T_start_mri_to_camera=transform_to_list(T_current))
        entry = history_entry(
            "nudge",
            T_new,
            user=user,
            source=source,
            **more,
            about_point_camera_mm=centre.tolist(),
            from_registration=None if registration_path is None else str(registration_path),
        )
        return _new_revision(case, record, preop, reg, T_new, entry, "manually corrected")


def revert_capture(
    case_path,
    capture_id: str,
    to_entry: int,
    *,
    user: str | None = None,
    source: str = "cli",
    preop_loader=None,
    base_entry: int | None = None,
) -> Registration:
    """Undo: a *new* history entry (and revision) restoring the transform of history entry *to_entry*.

    *to_entry* indexes the registration's ``history`` (0 is the automatic result); nothing is
    deleted.  *base_entry* as for :func:`nudge_capture`.  Returns the new ``registration.json`` content.
    """
    case = open_case(case_path, need=("preop",))
    record = case.open_capture(capture_id)
    preop = _load_preop(case, preop_loader)
    with record.lock():
        reg = _current_registration(record, base_entry)
        history = reg.history
        is_index = isinstance(to_entry, (int, np.integer)) and not isinstance(to_entry, bool)
        if not is_index or not 0 <= to_entry < len(history):
            raise InputDataError(
                f"history entry {to_entry!r} does not exist (the capture has entries 0 to {len(history) - 1})",
                path=record.registration_path,
            )
        if history[int(to_entry)].get("action") == "automatic" and (reg.get("status_auto") or reg.status) == "failed":
            # its pose was rejected (or is the identity of "no pose"): a revert is recorded as ok and drawn as aligned
            raise CaseError(
                f"history entry {to_entry} is the automatic registration, which failed: restoring its pose would "
                "show the models as if aligned; undo to one of the corrections instead",
                path=record.registration_path,
            )
        T_old = history[int(to_entry)].get("T_mri_to_camera")
        if T_old is None:
            raise InputDataError(f"history entry {to_entry} has no transform to restore", path=record.registration_path)
        T_new = transform_from_list(T_old, "T_mri_to_camera")
        entry = history_entry("revert", T_new, user=user, source=source, reverted_to_entry=int(to_entry))
        return _new_revision(case, record, preop, reg, T_new, entry, f"reverted to history entry {int(to_entry)}")
