"""The pre-op job: a case's MRI contours → one model per organ in ``preop/`` (``docs/case-layout.md``).

Its one cache is ``preop.json`` itself: the same input hash, software version and options with
every file present is reused, not refitted.  :func:`ralpmr.pipeline.records.load_preop` reads it back.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

from .. import __version__
from ..case import Case, open_case
from ..errors import InputDataError, RalpmrError
from ..io.atomic import PARTIAL_MARK, atomic_directory, atomic_write_bytes, atomic_write_json
from ..io.digest import damaged_files, folder_digests
from ..io.json import read_json_object
from ..io.ply import write_ply
from ..log import get_logger
from ..scene.mri_volume import MARGIN_MM, MAX_VOXELS, display_volume
from ..shape.preop import DEFAULT_HYBRID, MESH_FREQUENCY, POINTS_FREQUENCY, OrganModel, model_organs, preop_summary
from .record import user_path, writing
from .records import load_preop
from .structures import preop_inputs_sha256, read_mr_image, read_structures

log = get_logger("preop")


def preop_options(organs, hybrid_options, mesh_frequency: int, points_frequency: int, write_scene: bool) -> dict:
    """The options ``preop.json`` records (JSON-normalised: tuples become lists), part of the cache key."""
    return json.loads(
        json.dumps(
            {
                "organs": sorted(organs) if organs is not None else "all",
                "hybrid": {**DEFAULT_HYBRID, **(hybrid_options or {})},
                "mesh_frequency": mesh_frequency,
                "points_frequency": points_frequency,
                "scene": bool(write_scene),
                "viewer_exports": ["measurements", "mri_volume"],
            }
        )
    )


def display_meshes_npz(meshes: dict) -> bytes:
    """``display_meshes.npz``: the pre-op structures at scene resolution, made once."""
    from ..scene.display import prepare_display_meshes

    return prepare_display_meshes(meshes).to_npz_bytes()


def _ensure_display(out: Path) -> None:
    """Give a pre-op made before display meshes were stored its ``display_meshes.npz`` (one atomic file)."""
    from ..scene.display import DISPLAY_MESHES_NAME

    if not (out / DISPLAY_MESHES_NAME).is_file():
        preop = load_preop(out)
        atomic_write_bytes(out / DISPLAY_MESHES_NAME, display_meshes_npz(preop.meshes))


def cached_summary(out: Path, digest: str, options: dict) -> dict | None:
    """The existing ``preop.json`` when it was made by this version from *digest* with *options*, files intact."""
    try:
        summary = read_json_object(out / "preop.json")
    except InputDataError:  # absent, unreadable or not an object: refit
        return None
    if summary.get("inputs_sha256") != digest or summary.get("software_version") != __version__:
        return None
    if summary.get("options") != options or (options.get("scene") and not (out / "scene.glb").is_file()):
        return None
    volume = summary.get("mri_volume")
    if volume and not (out / volume["file"]).is_file():
        return None
    for o in summary.get("organs", {}):
        if not (out / "models" / f"{o}.ply").is_file() or not (out / "points" / f"{o}.ply").is_file():
            return None
    digests = summary.get("files_sha256")
    damaged = damaged_files(out, digests) if isinstance(digests, dict) else []
    if damaged:  # a cache is repaired, never trusted
        log.warning(
            "%s: not the file pre-op wrote (damaged or changed since); fitting the models again", out / damaged[0]
        )
        return None
    _ensure_display(out)
    return summary


def run_preop(
    case,
    out_dir: str | os.PathLike | None = None,
    *,
    reuse: bool = True,
    organs: list[str] | None = None,
    hybrid_options: dict | None = None,
    mesh_frequency: int = MESH_FREQUENCY,
    points_frequency: int = POINTS_FREQUENCY,
    write_scene: bool = True,
    progress_callback=None,
    inputs_sha256: str | None = None,
) -> dict:
    """Model every contoured organ of *case* (a Case or its folder) into ``preop/``, replaced atomically.

    Parameters
    ----------
    out_dir : default ``<case>/preop``
    reuse : return the existing ``preop.json`` (with ``"cached": True``) while it is still valid
    organs : only these organ keys (the prostate is always modelled)
    hybrid_options : overrides of :data:`~ralpmr.shape.preop.DEFAULT_HYBRID`
    mesh_frequency, points_frequency : geodesic dome frequencies of meshes and registration points
    progress_callback : ``callback(organ, fraction_done)`` after each organ
    inputs_sha256 : :func:`~ralpmr.pipeline.structures.preop_inputs_sha256`, when the caller has it

    Returns
    -------
    dict
        The ``preop.json`` content.  Unusable input (no contours, no prostate, frame mismatch)
        is a RalpmrError; other organs that fail are listed under ``errors``.
    """
    t_start = time.perf_counter()
    if not isinstance(case, Case):
        case = open_case(case, need=("mri",))
    out = Path(out_dir) if out_dir is not None else case.preop_dir
    refuse_foreign_output(out)
    digest = inputs_sha256 or preop_inputs_sha256(case)
    options = preop_options(organs, hybrid_options, mesh_frequency, points_frequency, write_scene)
    cached = cached_summary(out, digest, options) if reuse else None
    if cached is not None:
        return {**cached, "cached": True}
    structures = read_structures(case)
    _refuse_organs_without_contours(organs, structures, case)
    _warm_up()
    models, errors, selected = model_organs(
        structures,
        organs,
        hybrid_options=hybrid_options,
        mesh_frequency=mesh_frequency,
        points_frequency=points_frequency,
        progress_callback=progress_callback,
    )
    if "prostate" not in models:
        raise InputDataError("the prostate was not modelled", path=case.mri_dir)
    _refuse_changed_inputs(case, digest)
    summary = preop_summary(case.case_id, structures, models, errors, selected, inputs_sha256=digest, options=options)
    write_preop(out, case, models, summary, write_scene=write_scene, t_start=t_start)
    return summary


def _refuse_changed_inputs(case: Case, digest: str) -> None:
    """Refuse to save models of inputs that changed while they were read (a copy still arriving, a replaced series).

    ``preop.json`` records *digest* as what the models were made from; models of a mix of old and
    new slices saved under it would be reused as if they were the new series' own.
    """
    if preop_inputs_sha256(case) != digest:
        raise InputDataError(
            "the MRI (or case.json) changed while pre-op read it (files replaced or still arriving); "
            "nothing was saved: run it again once mri/ is complete",
            path=case.mri_dir,
        )


def _refuse_organs_without_contours(organs: list[str] | None, structures, case: Case) -> None:
    """Refuse (one line, before any fitting) organs asked for that no ROI of the case maps to."""
    missing = [o for o in organs or [] if o != "prostate" and o not in structures.organ_rois]
    if missing:
        present = ", ".join(repr(r) for r in structures.roi_names[:12]) or "none"
        if structures.source == "nifti":
            where, example = "the label map's labels", f'{{"label_map": {{"<label>": "{missing[0]}"}}}}'
        else:
            where, example = "the RTSTRUCT's ROIs", f'{{"roi_map": {{"<ROI name>": "{missing[0]}"}}}}'
        raise InputDataError(
            f"{', '.join(missing)} asked for, but no contours map to it ({where}: {present}); "
            f"map one in case.json, e.g. {example}, or leave it out of the organs",
            path=case.mri_dir,
        )


#: what a pre-op folder holds (``docs/case-layout.md``): replacing a folder holds only these loses nothing
PREOP_NAMES = frozenset(
    {"preop.json", "models", "points", "params", "mri", "scene.glb", "display_meshes.npz", "preop_bundle.npz"}
)


def _written_by_preop(name: str) -> bool:
    """A pre-op file, or what a killed atomic write of one left (``.preop_bundle.npz.abc123.tmp``, a partial folder)."""
    return PARTIAL_MARK in name or user_path(name).name in PREOP_NAMES


def refuse_foreign_output(out: Path) -> None:
    """Refuse (one line, before any work) an output folder that holds anything pre-op did not write.

    The output is replaced as a whole, so ``-o`` at a folder of the user's own files would delete them.
    """
    if not out.exists():
        return
    if not out.is_dir():
        raise RalpmrError("exists and is not a folder; not replaced", path=out)
    others = sorted(p.name for p in out.iterdir() if not _written_by_preop(p.name))
    if others:
        shown = ", ".join(others[:3]) + (", …" if len(others) > 3 else "")
        raise RalpmrError(f"holds files pre-op did not write ({shown}); not replaced", path=out)


def write_preop(
    out: Path, case: Case, models: dict[str, OrganModel], summary: dict, *, write_scene: bool, t_start: float
) -> None:
    """Replace *out* with the models, points, display meshes, viewer exports, ``scene.glb``, ``preop.json``."""
    from ..scene.display import DISPLAY_MESHES_NAME
    from ..scene.rules import build_planning_scene

    meshes = {o: (m.vertices, m.faces) for o, m in models.items()}
    # a failed write (disk full, EFBIG) names the file as the user will find it, not the hidden folder's
    unchanged = "the earlier pre-op is unchanged" if out.is_dir() else "nothing was saved"
    with writing(out, unchanged=unchanged), atomic_directory(out, replace=True) as tmp:
        for o, m in models.items():
            write_ply(
                tmp / "models" / f"{o}.ply",
                m.vertices,
                m.faces,
                comments=[f"ralpmr {__version__} {o} {m.method} LPS mm"],
            )
            write_ply(
                tmp / "points" / f"{o}.ply",
                m.points,
                normals=m.normals,
                comments=[f"ralpmr {__version__} {o} points LPS mm"],
            )
            if "model" in m.extra:
                atomic_write_json(tmp / "params" / f"{o}.json", m.extra["model"])
        atomic_write_bytes(tmp / DISPLAY_MESHES_NAME, display_meshes_npz(meshes))
        summary["seconds"] = round(time.perf_counter() - t_start, 3)
        if write_scene:
            extras = {"case_id": summary["case_id"], "software_version": summary["software_version"]}
            atomic_write_bytes(tmp / "scene.glb", build_planning_scene(meshes, extras).to_glb())
        _viewer_exports(tmp, case, meshes, summary)
        summary["files_sha256"] = folder_digests(tmp)  # what a later reader checks its files against
        atomic_write_json(tmp / "preop.json", summary)


def _warm_up() -> None:
    """Import the heavy modules before the per-organ clocks start (their seconds measure the fit)."""
    import open3d  # noqa: F401
    import scipy.optimize  # noqa: F401
    import skimage.measure  # noqa: F401

    from ..shape.metrics import point_to_mesh_distance

    point_to_mesh_distance(np.zeros((1, 3)), np.eye(3), np.array([[0, 1, 2]]))


def _viewer_exports(out: Path, case: Case, meshes: dict, summary: dict) -> None:
    """What the viewer shows beside the models: nerve-sparing distances and the MR volume (no identifiers)."""
    from ..shape.measure import nerve_sparing_measurements

    summary["measurements"] = nerve_sparing_measurements(meshes)
    try:
        summary["mri_volume"] = export_mri_volume(case.mri_dir, meshes, out)
    except RalpmrError as exc:  # a label map without its image: the viewer shows models only
        log.warning("no MR planes for the viewer: %s", exc)


def export_mri_volume(
    mri_dir, meshes: dict, out_dir: str | os.PathLike, *, margin_mm: float = MARGIN_MM, max_voxels: int = MAX_VOXELS
) -> dict:
    """Write the case's MR image around *meshes* into ``out_dir/mri/volume.u8``; its geometry for ``preop.json``.

    *out_dir* is the ``preop/`` folder being written; the grid is
    :func:`~ralpmr.scene.mri_volume.display_volume`'s.
    """
    values, T = read_mr_image(mri_dir)
    u8, geometry = display_volume(values, T, meshes, margin_mm=margin_mm, max_voxels=max_voxels)
    atomic_write_bytes(Path(out_dir) / geometry["file"], u8.tobytes())
    return geometry
