"""Register a case to a points file or to landmark pairs (``ralpmr register --points | --landmarks``).

The file side of :func:`ralpmr.register.fuzzy.register_surface` and
:func:`ralpmr.register.landmarks.register_landmarks`; both return the ``registration.json`` content.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from ..case import Case, open_case
from ..errors import InputDataError
from ..io.calibration import StereoCalibration, load_calibration
from ..io.json import read_json_object
from ..io.point_table import CAMERA_COLUMNS, PIXEL_COLUMNS, read_point_table
from ..log import get_logger
from ..register.fuzzy import CONTEXT_ORGANS, register_surface
from ..register.landmarks import MAX_REPROJECTION_PX, MRI_COLUMNS, LandmarkPairs, landmark_pairs, register_landmarks
from ..register.options import RegistrationOptions

log = get_logger("register")


def register_case_to_points(
    case,
    points_path,
    calib_path,
    similarity: bool = False,
    reconstruction_flags=None,
    options: RegistrationOptions | None = None,
    use_context: bool = False,
    nonrigid_ply: str | Path | None = None,
) -> dict:
    """Register the case's pre-op prostate (``preop/points/prostate.ply``) to a points PLY (camera mm).

    Parameters
    ----------
    similarity, options : as for :func:`ralpmr.register.fuzzy.register_surface`
    reconstruction_flags : default the ``warnings`` of a ``reconstruction.json`` beside the points
    use_context : also fit the other pre-op structures' points in a last local refinement
    nonrigid_ply : where to write the non-rigidly refined prostate (camera mm), when there is one

    Returns
    -------
    dict
        :meth:`RegistrationResult.to_dict` and the inputs used.
    """
    points_path = Path(points_path)
    case, model_path, model, data = _read_points(case, points_path)
    if reconstruction_flags is None:
        reconstruction_flags = _warnings_of(_sibling_reconstruction(points_path))
    calib = load_calibration(calib_path)
    ctx_p, ctx_n, ctx_used = _context_points(Path(case.preop_dir), use_context)
    result = register_surface(
        model["vertices"],
        model.get("normals"),
        data["vertices"],
        similarity=similarity,
        K=calib.left.K,
        image_size=calib.image_size,
        options=options,
        reconstruction_flags=reconstruction_flags,
        context_points=ctx_p,
        context_normals=ctx_n,
    )
    if result.ok:
        what = (result.seconds, result.mean_residual_mm, result.coverage)
        log.info("registered in %.2f s: mean residual %.2f mm, coverage %.2f", *what)
    inputs = {"model": str(model_path), "points": str(points_path), "calibration": str(calib_path)}
    return _registration_json(result, {**inputs, "context_organs": ctx_used}, nonrigid_ply)


def register_case_to_points_in_view(
    case,
    points_path,
    calib_path,
    left_path,
    options: RegistrationOptions | None = None,
    nonrigid_ply: str | Path | None = None,
) -> dict:
    """:func:`register_case_to_points` with the capture's scene understanding (``ralpmr register --left``).

    The points' left image *left_path* is segmented and each point is placed in it by the calibration, so that
    instruments, fat, specular highlights and the tissue an instrument may deform stay out of the fit, the other
    pre-op structures are context and the tumour is the predicted error's target: what ``ralpmr capture`` does
    (:func:`ralpmr.pipeline.capture.register_in_view`), so the status covers a surgical view as it does there.
    """
    from ..io.images import check_image_size, read_image_rgb
    from ..preop_cache import load_preop_fast
    from ..projection import project_points
    from .capture import register_in_view

    points_path, left_path = Path(points_path), Path(left_path)
    case, model_path, _, data = _read_points(case, points_path)
    calib = load_calibration(calib_path)
    if not left_path.is_file():
        raise InputDataError("no such image", path=left_path)
    left = read_image_rgb(left_path)
    check_image_size(left, calib, left_path)
    points = np.asarray(data["vertices"], dtype=float).reshape(-1, 3)
    sibling = _sibling_reconstruction(points_path)
    result, masks, _, _ = register_in_view(
        load_preop_fast(case.preop_dir, write_bundle=False), points,
        project_points(points, calib.left.K, calib.left.dist), left, calib, options,
        step_px=(sibling.get("counts") or {}).get("step_px"), reconstruction_flags=_warnings_of(sibling),
    )  # fmt: skip
    view = {"masked_fraction": masks.fractions(), **result.extras.get("view", {})}
    inputs: dict = {"model": str(model_path), "points": str(points_path), "calibration": str(calib_path)}
    inputs.update(left=str(left_path), context_organs=view.get("context_structures"))
    return _registration_json(result, inputs, nonrigid_ply, scene_understanding=view)


def _registration_json(result, inputs: dict, nonrigid_ply, **more) -> dict:
    """The ``registration.json`` content: *result*, *more* and the *inputs* used.

    The non-rigidly refined surface, when there is one, is written to *nonrigid_ply* (if given) and named in it.
    """
    from ..io.ply import write_ply

    if not result.ok:
        log.info("registration failed: %s", result.reason)  # the caller says it (the CLI: one line, exit 3)
    out = {**result.to_dict(), **more, "inputs": inputs}
    nonrigid = result.nonrigid
    if nonrigid_ply is not None and nonrigid is not None and nonrigid.surface_camera is not None:
        write_ply(
            nonrigid_ply,
            nonrigid.surface_camera,
            normals=nonrigid.normals_camera,
            comments=["ralpmr non-rigidly refined prostate surface, left camera frame, mm"],
        )
        out["nonrigid"]["surface"] = str(nonrigid_ply)
    return out


def _read_points(case, points_path: Path):
    """The case, its prostate points' path and PLY, and the data PLY; one clear error when one is missing."""
    from ..io.ply import read_ply

    if not isinstance(case, Case):
        case = open_case(case, need=("preop",))
    model_path = Path(case.preop_dir) / "points" / "prostate.ply"
    if not model_path.is_file():
        raise InputDataError(f"no pre-op prostate points: run `ralpmr preop {case.root}` first", path=model_path)
    if not points_path.is_file():
        raise InputDataError("no such points file", path=points_path)
    model = read_ply(model_path)
    data = read_ply(points_path)
    if len(model["vertices"]) == 0:
        raise InputDataError("the pre-op prostate point cloud is empty", path=model_path)
    return case, model_path, model, data


def _context_points(preop_dir: Path, use_context: bool):
    """The context structures' points and normals in ``preop/points/`` (None when none), and their names."""
    from ..io.ply import read_ply

    ctx_p, ctx_n, ctx_used = [], [], []
    for organ in CONTEXT_ORGANS if use_context else ():
        f = preop_dir / "points" / f"{organ}.ply"
        if not f.is_file():
            continue
        c = read_ply(f)
        if len(c["vertices"]) and c.get("normals") is not None:
            ctx_p.append(c["vertices"])
            ctx_n.append(c["normals"])
            ctx_used.append(organ)
    if not ctx_p:
        return None, None, ctx_used
    return np.concatenate(ctx_p), np.concatenate(ctx_n), ctx_used


def _sibling_reconstruction(points_path: Path) -> dict:
    """The ``reconstruction.json`` that ``ralpmr reconstruct`` writes beside ``points.ply`` ({} when absent)."""
    f = Path(points_path).with_name("reconstruction.json")
    if not f.is_file():
        return {}
    try:
        return read_json_object(f)
    except InputDataError:
        log.warning("%s: unreadable; ignoring its quality flags", f)
        return {}


def recorded_left_image(points_path) -> Path | None:
    """The left image ``ralpmr reconstruct`` recorded beside *points_path* (its ``reconstruction.json`` ``inputs``),
    when that file still exists; None otherwise."""
    left = (_sibling_reconstruction(Path(points_path)).get("inputs") or {}).get("left")
    return Path(left) if isinstance(left, str) and Path(left).is_file() else None


def _warnings_of(reconstruction: dict) -> list[str]:
    """A ``reconstruction.json``'s quality flags."""
    return [str(w) for w in (reconstruction.get("warnings") or [])]


def read_landmarks(
    csv_path: str | os.PathLike,
    calib: StereoCalibration | str | os.PathLike | None = None,
    *,
    max_reprojection_px: float = MAX_REPROJECTION_PX,
) -> LandmarkPairs:
    """Read a landmark CSV (``docs/landmarks.md``) into :func:`~ralpmr.register.landmarks.landmark_pairs`.

    *calib* (object or file) is read only when rows give pixels.  Raises :class:`InputDataError`
    for an unreadable file or bad CSV content, as :func:`~ralpmr.register.landmarks.landmark_pairs`.
    """
    table = read_point_table(csv_path, required=MRI_COLUMNS, optional=CAMERA_COLUMNS + PIXEL_COLUMNS)
    if calib is None or isinstance(calib, StereoCalibration):
        stereo = calib
    else:
        stereo = load_calibration(calib) if table.filled(PIXEL_COLUMNS).any() else None
    return landmark_pairs(table, stereo, max_reprojection_px=max_reprojection_px)


def read_tumor_centroid(preop_dir: Path) -> np.ndarray | None:
    """``tumor_centroid_mri`` of ``preop/preop.json``: 3 finite numbers, None when the file or key is absent."""
    pj = Path(preop_dir) / "preop.json"
    if not pj.is_file():
        return None
    c = read_json_object(pj).get("tumor_centroid_mri")
    if c is None:
        return None
    arr = np.asarray(c, dtype=float).ravel()
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise InputDataError(f"tumor_centroid_mri must be 3 finite numbers, got {c!r}", path=pj)
    return arr


def register_case_from_landmarks(
    case,
    csv_path,
    calib_path,
    similarity: bool = False,
    *,
    outliers: str = "ransac",
    max_reprojection_px: float = MAX_REPROJECTION_PX,
) -> dict:
    """Landmark registration of a *case* (or its folder): the ``registration.json`` content.

    Its ``preop/preop.json`` gives the tumour for the expected TRE; *calib_path* serves pixel rows;
    *outliers* and *max_reprojection_px* as for :func:`ralpmr.register.points.register_points` and
    :func:`ralpmr.register.landmarks.pixel_pairs_to_camera`.
    """
    t0 = time.perf_counter()
    if not isinstance(case, Case):
        case = open_case(case)
    pairs = read_landmarks(csv_path, calib_path, max_reprojection_px=max_reprojection_px)
    result = register_landmarks(
        pairs, similarity=similarity, tumor_centroid_mri=read_tumor_centroid(case.preop_dir), outliers=outliers
    )
    result["landmarks_csv"] = Path(csv_path).name
    result["seconds"] = time.perf_counter() - t0
    return result
