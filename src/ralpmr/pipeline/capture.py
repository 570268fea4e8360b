"""The intra-operative capture job: load → reconstruct → understand scene → register → render → write.

Independent stages run side by side in threads (OpenCV, numpy and file I/O release the GIL), so
their own seconds do not add up to ``timings_s["total"]`` (what overlaps what: ``docs/benchmarks.md``).
"""

from __future__ import annotations

import hashlib
import importlib
import time
from concurrent.futures import Executor, ThreadPoolExecutor
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from ..case import Case, open_case
from ..errors import InputDataError
from ..io.calibration import StereoCalibration, load_calibration
from ..io.json import read_json_object
from ..log import get_logger
from ..progress import Steps
from ..scene.images import encode_png
from ..transforms import similarity_transform_from_list
from .record import SURFACE, surface_npz
from .records import RESIDUAL_KEYS, Preop, Reconstruction, Registration, history_entry
from .report import truth_errors_for
from .score import score_registration
from .write import NewCapture, capture_files, finishing_files, reconstruction_json, revision_images

log = get_logger("capture")

STAGES = ("load", "reconstruct", "register", "scene", "overlay", "write")


def new_capture_id(now: datetime | None = None) -> str:
    """A UTC timestamp id, e.g. ``20261213T071502.123Z`` (sorts by time)."""
    now = now or datetime.now(timezone.utc)
    return now.strftime("%Y%m%dT%H%M%S.") + f"{now.microsecond // 1000:03d}Z"


@dataclass(frozen=True)
class CaptureResult:
    """What a capture produced; ``folder`` is the completed capture folder."""

    capture_id: str
    folder: Path
    registration: Registration
    reconstruction: Reconstruction

    @property
    def status(self) -> str:
        return self.registration.status

    @property
    def timings_s(self) -> dict:
        """Seconds per stage, as ``registration.json`` records them."""
        return self.registration.timings_s


@dataclass(frozen=True)
class CaptureInputs:
    """What the load stage read: the case, its calibration and pre-op, the decoded pair."""

    case: Case
    calib: StereoCalibration
    preop: Preop
    left_path: Path
    right_path: Path
    left_rgb: np.ndarray = field(repr=False)
    #: the pair's file bytes as decoded (stored and embedded as they were: the files may be replaced meanwhile)
    pair_bytes: tuple[bytes, bytes] | None = field(default=None, repr=False)


# ---- stages ---------------------------------------------------------------------------------
def register_capture(
    preop: Preop, rec: Reconstruction, left_rgb, calib: StereoCalibration, options=None, *, masks=None
):
    """Scene understanding + registration of one capture (:func:`register_in_view` on its reconstruction)."""
    return register_in_view(
        preop, rec.points, rec.pixels, left_rgb, calib, options, masks=masks,
        step_px=rec.counts.get("step_px"), reconstruction_flags=list(rec.warnings),
    )  # fmt: skip


def register_in_view(
    preop: Preop, points, pixels, left_rgb, calib: StereoCalibration, options=None, *, masks=None, step_px=None,
    reconstruction_flags=(),
):  # fmt: skip
    """Scene understanding + registration of stereo *points* (left camera mm) seen at left-image *pixels*
    (:func:`ralpmr.register.visible.register_view`).

    The left image is segmented unless *masks* are given; masked points stay out of the fit, the
    other pre-op structures are context, and the tumour is the target of the predicted error.
    Returns ``(RegistrationResult, SceneMasks, masked points (K, 3), segmentation seconds)``.
    """
    from ..register.visible import register_view
    from ..stereo.segment import segment_scene

    t = time.perf_counter()
    if masks is None:
        masks = segment_scene(left_rgb)
    seg_s = time.perf_counter() - t
    ctx, context_points, context_normals, target = _registration_models(preop)
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    result, info = register_view(
        preop.prostate_points,
        preop.prostate_normals,
        points,
        pixels,
        calib.image_size,
        calib.left.K,
        excluded=masks.excluded,
        instrument=masks.instrument,
        context_points=context_points,
        context_normals=context_normals,
        target_mri=target,
        step_px=step_px,
        reconstruction_flags=list(reconstruction_flags),
        options=options,
        memo=preop.registration_memo,
    )
    result.extras.setdefault("view", {})["context_structures"] = ctx
    if info.get("deformed") is not None and info["deformed"].any():
        from ..stereo.segment import pixels_mask

        deformed_px = np.asarray(pixels)[info["deformed"]]
        masks.deformed = pixels_mask(deformed_px, masks.excluded.shape, step_px or 2)
    return result, masks, points[~info["keep"]], seg_s


def _registration_models(preop: Preop):
    """What the capture registers besides the prostate: ``(context organs, their points, normals, tumour centroid)``."""
    from ..geometry import mesh_centroid
    from ..register.visible import VISIBLE_STRUCTURES

    ctx = [o for o in VISIBLE_STRUCTURES if o in preop.points and preop.normals.get(o) is not None]
    tumour = preop.meshes[preop.tumours[0]] if preop.tumours else None
    target = None
    if tumour is not None:
        target = preop.registration_memo.get(("target",), tumour, lambda: mesh_centroid(*tumour))
    if not ctx:
        return ctx, None, None, target
    return ctx, np.concatenate([preop.points[o] for o in ctx]), np.concatenate([preop.normals[o] for o in ctx]), target


def warm_registration(preop: Preop, options=None) -> Preop:
    """*preop*, with what its registrations derive from the models alone built (beside the reconstruction).

    Only a head start: a model it cannot prepare is left to the registration, which reports it.
    """
    from ..register.visible import warm_view

    try:
        _, context_points, context_normals, _ = _registration_models(preop)
        model = (preop.prostate_points, preop.prostate_normals)
        warm_view(preop.registration_memo, *model, context_points, context_normals, options)
    except (KeyError, ValueError, IndexError) as exc:
        log.debug("registration memo not warmed (%s); the registration builds it", exc)
    return preop


def registration_from_file(path: Path) -> Registration:
    """A given registration (landmarks or a colleague's), to be scored on this capture's points."""
    doc = read_json_object(path, missing="registration file not found")
    try:
        similarity_transform_from_list(doc["T_mri_to_camera"], "T_mri_to_camera")
    except (KeyError, TypeError, ValueError) as exc:
        raise InputDataError(f"registration has no valid T_mri_to_camera ({exc})", path=path) from None
    doc = {"status": "ok", "reason": "", **doc, "source": str(path)}
    return Registration.from_json(doc)


def register_stage(
    inputs: CaptureInputs, rec: Reconstruction, registration_path=None, options=None, masks=None
) -> tuple[Registration, object, np.ndarray | None]:
    """The automatic registration (or the given one): ``(registration, masks, masked points)``."""
    if registration_path is not None:
        return registration_from_file(Path(registration_path)), None, None
    blank = blank_pair_reason(rec.quality, {"left": inputs.left_path.name, "right": inputs.right_path.name})
    if blank is not None:
        from ..register.result import failed_result
        from ..stereo.segment import segment_scene

        # SGBM still matches a few pixels of a blank image's sensor noise: a fit to them is a pose from nothing
        result, masked_points = failed_result(blank, np.eye(4)), None
        masks = segment_scene(inputs.left_rgb) if masks is None else masks
    else:
        result, masks, masked_points, _ = register_capture(
            inputs.preop, rec, inputs.left_rgb, inputs.calib, options, masks=masks
        )
    reg = Registration.from_json({"method": "fuzzy", **result.to_dict()})
    reg = reg.updated(scene_understanding={"masked_fraction": masks.fractions(), **result.extras.get("view", {})})
    return reg, masks, masked_points


def blank_pair_reason(quality: dict, names: dict) -> str | None:
    """Why a pair with a blank image is not registered, naming each blank image; None when neither is.

    *quality* is :attr:`~ralpmr.stereo.reconstruct.Reconstruction.quality`, *names* each side's file
    name (no folders: the reason is drawn on the overlay and shown by the viewer).
    """
    sides = [side for side in ("left", "right") if (quality.get(side) or {}).get("blank")]
    if not sides:
        return None
    which = " and ".join(f"{names[side]} ({side} image)" for side in sides)
    stds = ", ".join(f"{quality[side]['std']:.1f}" for side in sides)
    # the question first: the overlay's banner has room for three lines of it
    return (
        f"{which} {'are' if len(sides) > 1 else 'is'} blank (grey std {stds}): is the lens covered (blood, "
        "tissue) or the camera dark? No texture to match, so nothing was registered"
    )


def score_stage(reg: Registration, inputs: CaptureInputs, rec: Reconstruction, capture_id: str):
    """``(registration, histogram PNG or None)``: the one scorer's numbers, the fit's own under ``fit``.

    Every path scores so (a zero nudge changes no number); a phantom's errors are added.
    """
    from .render import histogram_png

    if reg.T_mri_to_camera is None:
        return reg, None
    fit = {k: reg.get(k) for k in RESIDUAL_KEYS}
    summary, residuals = score_registration(inputs.preop, reg.T_mri_to_camera, rec.points)
    reg = reg.updated(fit=fit, **summary)
    truth = truth_errors_for(inputs.case.root, reg.T_mri_to_camera)
    return (reg.updated(truth_errors=truth) if truth else reg), histogram_png(capture_id, residuals)


def overlay_stage(inputs: CaptureInputs, reg: Registration, masks, base, pool: Executor) -> bytes:
    """``overlay.png``: the registration on the left image (no structures when it failed).

    *base* is :func:`ralpmr.pipeline.render.overlay_base`, made while the registration ran.
    """
    from .render import overlay_image

    preop = inputs.preop if reg.ok else None
    image = overlay_image(inputs.left_rgb, preop, reg.T, inputs.calib, reg.status, reg.reason, masks, base, pool)
    return encode_png(image, pool=pool)


def _unposed_scene(inputs: CaptureInputs, rec: Reconstruction, preop: Preop | None, capture_id: str):
    from .render import texture_of, unposed_scene

    extras = {"case_id": inputs.case.case_id, "capture_id": capture_id}
    left_bytes = inputs.pair_bytes[0] if inputs.pair_bytes else None
    texture = texture_of(inputs.left_path, inputs.left_rgb, left_bytes)
    surface = (rec.points, rec.faces, rec.uv, texture) if len(rec.faces) else None
    return unposed_scene(preop, inputs.calib, surface, extras)


def scene_stage(inputs: CaptureInputs, rec: Reconstruction, reg: Registration, capture_id: str, masked_points, unposed):
    """The capture scene (GLB bytes): display meshes where registered, the textured stereo surface.

    *unposed* is the scene built while the registration ran (:func:`before_pose`); a failed
    registration's scene is built here, without the pre-op structures.
    """
    from .render import posed_glb

    if not reg.ok:
        unposed = _unposed_scene(inputs, rec, None, capture_id)
    extras = {"registration_status": reg.status, "time_utc": datetime.now(timezone.utc).isoformat(timespec="seconds")}
    return posed_glb(unposed, reg.T, masked_points, extras)


def before_pose(inputs: CaptureInputs, rec: Reconstruction, masks, capture_id: str, params=None):
    """What scene and overlay need that the pose doesn't change, made while the registration runs.

    Returns ``(meshed reconstruction, encoded unposed scene, overlay base)``; the pre-op's
    :attr:`~ralpmr.pipeline.records.Preop.outline_topology` is computed on the way.
    """
    from ..stereo.reconstruct import mesh_surface
    from .render import overlay_base

    rec = mesh_surface(rec, params)
    base = overlay_base(inputs.left_rgb, masks)
    _ = inputs.preop.outline_topology
    return rec, _unposed_scene(inputs, rec, inputs.preop, capture_id), base


def _with_history(reg: Registration, source: str) -> Registration:
    if reg.get("history"):
        return reg
    action = "landmarks" if reg.get("method") == "landmarks" else "automatic"
    return reg.updated(history=[history_entry(action, reg.T_mri_to_camera, user=None, source=source)])


# ---- the job --------------------------------------------------------------------------------
def _new_id(case: Case, capture_id: str | None) -> str:
    capture_id = new_capture_id() if capture_id is None else capture_id  # "" is a bad id, not "none given"
    if case.capture_dir(capture_id).exists():  # capture_dir checks the id (one check for every command)
        raise NewCapture(case, capture_id).taken()
    return capture_id


def _timed(fn, *args):
    """``(fn(*args), seconds)``: a stage's own time when it runs beside others."""
    t = time.perf_counter()
    out = fn(*args)
    return out, time.perf_counter() - t


def _draw(pool: Executor, new: NewCapture, inputs, reg, masks, masked_points, timings, before_f):
    """Overlay ∥ score + histogram ∥ scene after the registration: ``(rec, registration, revision)``.

    *before_f* is the Future of :func:`before_pose` (timed); each file is written in the
    background as soon as it is ready.
    """
    from .render import overlay_masks

    (rec, unposed, base), timings["before_pose"] = before_f.result()
    new.write_soon({"reconstruction.json": reconstruction_json(rec)})
    score_f = pool.submit(score_stage, reg, inputs, rec, new.capture_id)
    npz_f = (
        pool.submit(surface_npz, rec.points, rec.faces, rec.uv, masked_points, overlay_masks(masks))
        if len(rec.faces)
        else None
    )
    glb, timings["scene"] = _timed(scene_stage, inputs, rec, reg, new.capture_id, masked_points, unposed)
    new.write_soon({"scene.glb": glb}, revision=True)  # on disk while the overlay is drawn
    overlay, timings["overlay"] = _timed(overlay_stage, inputs, reg, masks, base, pool)
    new.write_soon({"overlay.png": overlay}, revision=True)
    if npz_f is not None:
        new.write_soon({SURFACE: npz_f.result()})
    reg, histogram = score_f.result()
    return rec, reg, revision_images(glb, overlay, histogram)


def run_capture(
    case_path,
    left_path,
    right_path,
    calibration_path=None,
    capture_id: str | None = None,
    *,
    registration_path=None,
    reconstruction_params=None,
    registration_options=None,
    progress_callback=None,
    source: str = "cli",
    preop_loader=None,
    served: dict | None = None,
) -> CaptureResult:
    """Reconstruct, register and build the scene for one stereo pair of the case at *case_path*.

    Parameters
    ----------
    calibration_path : default the case's ``calibration.json``
    capture_id : folder name under ``captures/``, default a UTC timestamp (an existing one is an error)
    registration_path : a ``registration.json`` (e.g. from landmarks) used instead of the automatic one
    progress_callback : ``callback(stage, fraction_done)`` after each stage
    source : who asked (``"cli"``, ``"flow"``, ``"viewer"``), for the history entry
    preop_loader : ``loader(preop_dir) -> Preop``, default :func:`ralpmr.preop_cache.load_preop_fast`
    served : a served capture's ``flow_run_id``, marks and ``requested_at`` (epoch s), for the report
    """
    t_start = time.perf_counter()
    timings: dict[str, float] = {}
    case = open_case(case_path, need=("preop",))
    calib = load_calibration(Path(calibration_path) if calibration_path else case.require_calibration())
    explicit_id, capture_id = capture_id is not None, _new_id(case, capture_id)
    last_lap, segment = [t_start], registration_path is None
    with (
        Steps(list(STAGES), desc="capture", callback=progress_callback) as steps,
        ThreadPoolExecutor(4, thread_name_prefix="capture") as pool,
    ):

        def lap(stage: str) -> None:
            now = time.perf_counter()
            timings[stage], last_lap[0] = now - last_lap[0], now
            steps.next(stage)

        inputs, rec, masks = _load_and_reconstruct(
            pool, case, calib, (left_path, right_path), preop_loader, reconstruction_params, segment, lap, timings
        )
        with NewCapture(case, capture_id, pool, explicit_id=explicit_id) as new:
            before_f = pool.submit(_timed, before_pose, inputs, rec, masks, new.capture_id, reconstruction_params)
            reg, masks, masked = register_stage(inputs, rec, registration_path, registration_options, masks)
            lap("register")
            # written after the registration: beside it, the writes' kernel and cache time slowed it
            files = capture_files(rec, inputs.left_path, inputs.right_path, calib, inputs.pair_bytes)
            new.write_soon(files)
            # what a nudge re-scores on: a garbled points.ply still parses, as other points
            reg = reg.updated(points_sha256=hashlib.sha256(files["points.ply"]).hexdigest())
            rec, reg, revision = _draw(pool, new, inputs, _with_history(reg, source), masks, masked, timings, before_f)
            for stage in ("scene", "overlay"):  # they ran side by side
                steps.next(stage)
            then, written = finishing_files(case, rec, reg, revision, timings, t_start, served)
            new.finish(revision, then)
        steps.next("write")
    reg = written[-1]
    return CaptureResult(new.capture_id, new.final, reg, rec)


def _load_and_reconstruct(pool, case, calib, pair, preop_loader, params, segment: bool, lap, timings):
    """Load, then reconstruct: ``(inputs, reconstruction, scene masks or None)``.

    The pair is decoded both images at once (OpenCV releases the GIL) and checked against the
    calibration.  The pre-op loads (and, before an automatic registration,
    :func:`warm_registration` runs) beside the decoding and the reconstruction, and so does the
    scene understanding; their own seconds are ``timings["preop"]`` and ``["segment"]``.
    """
    from ..io.images import check_image_size, read_image_rgb_and_bytes
    from ..preop_cache import load_preop_fast
    from ..stereo.reconstruct import reconstruct_stereo
    from ..stereo.segment import segment_scene

    loader = preop_loader or load_preop_fast
    preop_f = pool.submit(_timed, (lambda d: warm_registration(loader(d))) if segment else loader, case.preop_dir)
    decoded = [pool.submit(read_image_rgb_and_bytes, path) for path in pair]
    # the reconstruction's cleanup (connected components) needs it: imported while the pair decodes, which
    # releases the GIL, rather than on the critical path: 15-20 ms off the reconstruction's "cleanup" step
    pool.submit(importlib.import_module, "scipy.sparse.csgraph")
    (left_rgb, left_bytes), (right_rgb, right_bytes) = (f.result() for f in decoded)
    for image, path in zip((left_rgb, right_rgb), pair):
        check_image_size(image, calib, path)
    lap("load")
    seg_f = pool.submit(_timed, segment_scene, left_rgb) if segment else None
    rec = reconstruct_stereo(left_rgb, right_rgb, calib, params, mesh=False)  # meshed beside the registration
    lap("reconstruct")
    preop, timings["preop"] = preop_f.result()
    masks = None
    if seg_f is not None:
        masks, timings["segment"] = seg_f.result()
    inputs = CaptureInputs(case, calib, preop, Path(pair[0]), Path(pair[1]), left_rgb, (left_bytes, right_bytes))
    return inputs, rec, masks
