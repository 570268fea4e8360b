"""The pre-op pipeline: a case's MRI contours → one model per organ in ``preop/``.

::

    preop/
        models/<organ>.ply    closed triangle mesh, patient LPS mm
        points/<organ>.ply    registration points with outward normals, LPS mm
        preop.json            per-organ method, parameters, fit error, timing; errors; centroids
        scene.glb             planning scene (prostate as wireframe)

Contours come from ``mri/``: a DICOM series + RTSTRUCT (ROI names mapped to
organs by :mod:`ralpmr.io.rois`, ``case.json`` ``roi_map`` overriding), or a
NIfTI label map (``labels.nii[.gz]``; ``case.json`` ``label_map`` maps label
values such as ``"1"`` or ``"1+2"`` to organs; without one, all non-zero labels
together are the prostate, as in the MSD zonal labels).  The whole ``preop/`` is replaced
atomically.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..geometry import mesh_centroid, vertex_normals  # noqa: F401  (mesh_centroid is re-exported)

from .. import __version__
from ..case import Case, open_case
from ..errors import InputDataError, RalpmrError
from ..io.atomic import atomic_directory, atomic_write_json
from ..io.ply import write_ply
from ..io.rtstruct import contour_normal, contour_planes
from ..log import get_logger
from ..organs import is_tumor, organ_method
from ..progress import Steps
from .hybrid import polygon_area_centroid

log = get_logger("preop")

#: Defaults: 6 pose + 36 ESQ + 216 RBF (dome frequencies 1, 2, 4) = 258 parameters.
DEFAULT_HYBRID = {"lat_knots": 5, "lon_knots": 6, "rbf_frequencies": (1, 2, 4)}
MESH_FREQUENCY = 32  # 10 242 vertices, 20 480 triangles per hybrid organ
POINTS_FREQUENCY = 16  # 2 562 registration points
HYBRID_FALLBACK_MM = 0.3  # a hybrid fit worse than this (not star-shaped: curved, two-lobed) is retried with Poisson
_LABEL_NAMES = ("labels.nii.gz", "labels.nii", "label.nii.gz", "label.nii", "mask.nii.gz", "mask.nii")


@dataclass
class Structures:
    """Contours per ROI read from a case, and where they came from."""

    contours: dict[str, list[np.ndarray]]
    source: str  # "rtstruct" or "nifti"
    slice_normal: np.ndarray | None = None
    organ_rois: dict[str, list[str]] = field(default_factory=dict)

    @property
    def roi_names(self) -> list[str]:
        return list(self.contours)


# ----------------------------------------------------------------------------------------- reading


def _label_file(mri_dir: Path) -> Path | None:
    for name in _LABEL_NAMES:
        p = mri_dir / name
        if p.is_file():
            return p
    found = sorted(p for p in mri_dir.rglob("*.nii*") if any(k in p.name.lower() for k in ("label", "mask", "seg")))
    return found[0] if found else None


def read_structures(case: Case) -> Structures:
    """Read the ROI contours of *case* (RTSTRUCT if present, else a NIfTI label map) and map them to organs.

    Raises
    ------
    RalpmrError
        No contours, a frame-of-reference mismatch, or no prostate ROI (the
        message names the ROIs that are there).
    """
    from ..io.rois import map_rois

    mri_dir = case.require_mri()
    from ..io.dicom import scan_dicom_folder

    found = scan_dicom_folder(mri_dir, read_pixels=False)
    if found.rtstructs:
        structures = _from_rtstruct(found, mri_dir, case.meta.get("rtstruct"), case.root / "case.json")
        structures.organ_rois = map_rois(structures.roi_names, case.roi_map, where=case.root / "case.json")
    else:
        label = _label_file(mri_dir)
        if label is None:
            what = f"{len(found.series)} image series" if found.series else "no DICOM images"
            raise InputDataError(f"no contours: found {what} but no RTSTRUCT file and no labels.nii[.gz]", path=mri_dir)
        structures = _from_labels(label, _label_map(case))
    if "prostate" not in structures.organ_rois:
        names = ", ".join(f"'{n}'" for n in structures.roi_names) or "none"
        raise InputDataError(
            f"no prostate ROI among the ROIs present ({names}); name one in case.json, e.g. "
            '{"roi_map": {"<ROI name>": "prostate"}}',
            path=mri_dir,
        )
    return structures


def _choose_rtstruct(sets: list, series_frames: dict, mri_dir: Path, wanted: str | None, case_json: Path):
    """The structure set to use: the one case.json names, else the only one (copies that agree count once).

    Two that disagree are an error naming both files: using either silently could put the
    model millimetres off.
    """
    from ..io.rtstruct import structure_set_difference_mm

    if wanted:
        named = [s for s in sets if s.path.name == wanted or str(s.path.relative_to(mri_dir)) == wanted]
        if not named:
            raise InputDataError(f"case.json names rtstruct {wanted!r} but mri/ has no such RTSTRUCT "
                                 f"(it has: {', '.join(str(s.path.relative_to(mri_dir)) for s in sets)})", path=case_json)
        return named[0]
    candidates = [s for s in sets if s.frame_of_reference_uid in series_frames] or sets
    chosen = candidates[0]
    for other in candidates[1:]:
        diff = structure_set_difference_mm(chosen, other)
        if diff is not None:
            roi, mm = diff
            how = f"ROI {roi!r} is in only one of them" if mm == float("inf") else f"ROI {roi!r} differs by {mm:.1f} mm"
            raise InputDataError(
                f"two RTSTRUCTs disagree: {chosen.path} and {other.path} ({how}); name the one to use in "
                f'case.json, e.g. {{"rtstruct": "{chosen.path.name}"}}', path=mri_dir)
    return chosen


def _from_rtstruct(found, mri_dir: Path, wanted: str | None = None, case_json: Path | None = None) -> Structures:
    from ..io.rtstruct import check_frame_of_reference, read_rtstruct

    sets = [read_rtstruct(p) for p in found.rtstructs]
    series_frames = {s.frame_of_reference_uid: s for s in found.series}
    chosen = _choose_rtstruct(sets, series_frames, mri_dir, wanted, case_json or mri_dir.parent / "case.json")
    if len(sets) > 1:
        log.info("%s holds %d RTSTRUCT files; using %s", mri_dir, len(sets), chosen.path.name)
    normal = None
    if found.series:
        series = series_frames.get(chosen.frame_of_reference_uid, found.series[0])
        check_frame_of_reference(chosen, series.frame_of_reference_uid, series_path=series.files[0].parent)
        normal = series.slice_normal
    else:
        log.warning("%s: no image series next to the RTSTRUCT; using its contours as they are", mri_dir)
    contours: dict[str, list[np.ndarray]] = {}
    for roi in chosen.rois:
        contours.setdefault(roi.name, []).extend(roi.contours)
    return Structures(contours=contours, source="rtstruct", slice_normal=normal)


def _label_map(case: Case) -> dict:
    """``case.json`` ``label_map`` (label value(s) → organ); ``roi_map`` entries whose keys are label values count too."""
    from ..io.nifti import parse_label_key

    out = {}
    for key, organ in case.roi_map.items():
        try:
            parse_label_key(key)
        except InputDataError:
            continue
        out[str(key)] = organ
    out.update({str(k): v for k, v in dict(case.meta.get("label_map") or {}).items()})
    return out


def _from_labels(path: Path, roi_map: dict) -> Structures:
    from ..io.nifti import label_contours, parse_label_key, read_label_volume
    from ..io.rois import validate_organ_key

    from ..io.nifti import check_labels_match_image, image_beside

    vol = read_label_volume(path)
    image = image_beside(path)
    if image is not None:
        check_labels_match_image(vol, image)
    present = vol.values()
    if not present:
        raise InputDataError("label map is empty (no non-zero voxels)", path=path)
    groups: dict[str, list[int]] = {}
    names: dict[str, list[str]] = {}
    if roi_map:
        for key, organ in roi_map.items():
            organ = str(organ).strip().lower()
            if organ in ("ignore", "", "none"):
                continue
            validate_organ_key(organ, path)
            vals = parse_label_key(key)
            groups.setdefault(organ, []).extend(v for v in vals if v in present)
            names.setdefault(organ, []).append(str(key))
        groups = {k: v for k, v in groups.items() if v}
    else:
        # MSD-style zonal labels (1 = PZ, 2 = TZ): the gland is their union.
        groups = {"prostate": present}
        names = {"prostate": ["+".join(str(v) for v in present)]}
    contours = {}
    organ_rois = {}
    for organ, vals in groups.items():
        roi = names[organ][0] if len(names[organ]) == 1 else "+".join(names[organ])
        contours[roi] = label_contours(vol, vals)
        organ_rois[organ] = [roi]
    if not contours:
        contours = {str(v): [] for v in present}
    normal = vol.affine[:3, vol.slice_axis] / np.linalg.norm(vol.affine[:3, vol.slice_axis])
    return Structures(contours=contours, source="nifti", slice_normal=normal, organ_rois=organ_rois)


def preop_inputs_sha256(case) -> str:
    """SHA-256 over the files under ``mri/`` (relative path + content) and ``case.json``."""
    if not isinstance(case, Case):
        case = open_case(case)
    h = hashlib.sha256()
    files = sorted(p for p in case.mri_dir.rglob("*") if p.is_file()) if case.mri_dir.is_dir() else []
    cj = case.root / "case.json"
    if cj.is_file():
        files.append(cj)
    for p in files:
        h.update(str(p.relative_to(case.root)).encode("utf-8") + b"\0")
        with open(p, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
        h.update(b"\0")
    return h.hexdigest()


# ----------------------------------------------------------------------------------------- modelling


@dataclass
class OrganModel:
    organ: str
    method: str
    vertices: np.ndarray
    faces: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    n_params: int | None
    fit_error_mm: dict
    n_contour_points: int
    seconds: float
    roi_name: str
    n_slices: int
    extra: dict = field(default_factory=dict)


def _poisson_points(vertices, faces, spacing_mm: float = 0.8):
    """Evenly spread points + normals of a Poisson mesh (voxel-grid thinning of its vertices)."""
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(np.asarray(faces, np.int32)))
    mesh.compute_vertex_normals()
    pcd = o3d.geometry.PointCloud(mesh.vertices)
    pcd.normals = mesh.vertex_normals
    pcd = pcd.voxel_down_sample(spacing_mm)
    n = np.asarray(pcd.normals)
    return np.asarray(pcd.points), n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def model_organ(
    organ: str,
    contours: list[np.ndarray],
    *,
    method: str | None = None,
    slice_normal=None,
    roi_name: str = "",
    hybrid_options: dict | None = None,
    mesh_frequency: int = MESH_FREQUENCY,
    points_frequency: int = POINTS_FREQUENCY,
    fallback_mm: float | None = HYBRID_FALLBACK_MM,
) -> OrganModel:
    """Model one organ from its contours (hybrid ESQ+RBF or Poisson), with its fit error.

    Raises
    ------
    InputDataError
        Contours on fewer than 2 slices, or a fit that produced no surface.
    """
    from .hybrid import fit_hybrid
    from .metrics import error_summary, point_to_mesh_distance
    from .poisson import poisson_mesh

    t0 = time.perf_counter()
    contours = [np.asarray(c, float) for c in contours if len(c) >= 3]
    label = f"ROI '{roi_name}'" if roi_name else organ
    # The contours' own plane normal decides what a slice is (they may be drawn on a reformat).
    normal = contour_normal(contours) if contours else np.array([0.0, 0.0, 1.0])
    if contours and slice_normal is not None and abs(float(normal @ slice_normal)) < np.cos(np.radians(5.0)):
        log.warning("%s: contours are not parallel to the MR slices; using their own planes", label)
    n_slices = len(contour_planes(contours, normal)) if contours else 0
    if n_slices < 2:
        raise InputDataError(
            f"{label} ({organ}) has contours on {n_slices} slice{'s' if n_slices != 1 else ''}; "
            "at least 2 are needed to model a surface"
        )
    all_pts = np.vstack(contours)
    method = method or organ_method(organ)
    extra: dict = {}

    def hybrid():
        opts = {**DEFAULT_HYBRID, **(hybrid_options or {})}
        model = fit_hybrid(contours, **opts)
        V, F = model.reconstruct(mesh_frequency)
        P, Fp = model.reconstruct(points_frequency)
        return V, F, P, vertex_normals(P, Fp), model.n_params, {"model": model.to_dict()}

    def poisson():
        V, F, info = poisson_mesh(contours, normal=normal)
        P, N = _poisson_points(V, F)
        return V, F, P, N, None, {"poisson": info}

    try:
        V, F, P, N, n_params, extra = hybrid() if method == "hybrid" else poisson()
    except (ValueError, np.linalg.LinAlgError) as exc:
        raise InputDataError(f"{label} ({organ}): {method} model failed ({exc})") from None
    d = point_to_mesh_distance(all_pts, V, F)
    err = error_summary(d)
    if method == "hybrid" and fallback_mm is not None and err["mean"] > fallback_mm and organ != "prostate":
        # Not star-shaped about its centre (curved or two-lobed): the surface-from-contours route copes.
        try:
            alt = poisson()
            d_alt = point_to_mesh_distance(all_pts, alt[0], alt[1])
            if d_alt.mean() < err["mean"]:
                log.info("%s: hybrid fit error %.2f mm; Poisson %.2f mm is used", organ, err["mean"], d_alt.mean())
                V, F, P, N, n_params, extra = alt
                extra["fallback_from"] = {"method": "hybrid", "fit_error_mean_mm": err["mean"]}
                method, err = "poisson", error_summary(d_alt)
        except ValueError:
            pass
    return OrganModel(
        organ=organ, method=method, vertices=V, faces=np.asarray(F, np.int64), points=P, normals=N, n_params=n_params,
        fit_error_mm=err, n_contour_points=int(len(all_pts)), seconds=time.perf_counter() - t0, roi_name=roi_name,
        n_slices=n_slices, extra=extra,
    )


def _model_one(organ, rois, structures, models, errors, hybrid_options, mesh_frequency, points_frequency) -> None:
    contours = [c for r in rois for c in structures.contours.get(r, [])]
    try:
        m = model_organ(
            organ, contours, slice_normal=structures.slice_normal, roi_name="+".join(rois),
            hybrid_options=hybrid_options, mesh_frequency=mesh_frequency, points_frequency=points_frequency,
        )
    except RalpmrError as exc:
        if organ == "prostate":
            raise
        errors[organ] = str(exc)
        log.warning("%s not modelled: %s", organ, exc)
        return
    models[organ] = m
    log.debug("%s: %s, %s params, fit error mean %.3f mm, %.2f s", organ, m.method, m.n_params, m.fit_error_mm["mean"], m.seconds)


# ----------------------------------------------------------------------------------------- pipeline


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
) -> dict:
    """Model every contoured organ of *case* and write ``preop/`` atomically.

    Parameters
    ----------
    case
        A :class:`~ralpmr.case.Case` or its folder.
    out_dir
        Output folder (default ``<case>/preop``); replaced as a whole.
    reuse
        Return the existing ``preop.json`` (with ``"cached": True``) when it was
        made by this software version from identical inputs with the same
        options, and all its files exist.
    organs
        Only these organ keys (default: every mapped ROI); the prostate is always modelled.
    hybrid_options
        Overrides of :data:`DEFAULT_HYBRID` (``lat_knots``, ``lon_knots``,
        ``rbf_frequencies``, ``max_params`` …).
    mesh_frequency, points_frequency
        Geodesic dome frequencies of hybrid meshes and registration points.
    write_scene
        Also write ``scene.glb``.
    progress_callback
        Called as ``callback(organ, fraction_done)`` after each organ (e.g. by a flow).

    Returns
    -------
    dict
        The ``preop.json`` content.

    Raises
    ------
    RalpmrError
        Unusable input (no contours, no prostate, frame mismatch, the prostate
        cannot be modelled).  Other organs that fail are listed under ``errors``.
    """
    t_start = time.perf_counter()
    if not isinstance(case, Case):
        case = open_case(case, need=("mri",))
    out = Path(out_dir) if out_dir is not None else case.preop_dir
    digest = preop_inputs_sha256(case)
    options = json.loads(json.dumps({
        "organs": sorted(organs) if organs is not None else "all",
        "hybrid": {**DEFAULT_HYBRID, **(hybrid_options or {})},
        "mesh_frequency": mesh_frequency, "points_frequency": points_frequency, "scene": bool(write_scene),
        "viewer_exports": ["measurements", "mri_volume"],
    }))
    if reuse:
        cached = _cached_summary(out, digest, options)
        if cached is not None:
            cached["cached"] = True
            return cached
    structures = read_structures(case)
    _warm_up()
    selected = {o: r for o, r in structures.organ_rois.items() if organs is None or o in organs or o == "prostate"}
    models: dict[str, OrganModel] = {}
    errors: dict[str, str] = {}
    order = sorted(selected, key=lambda o: (o != "prostate", is_tumor(o), o))
    with Steps(order, desc="preop", callback=progress_callback) as steps:
        for organ in order:
            _model_one(organ, selected[organ], structures, models, errors, hybrid_options, mesh_frequency, points_frequency)
            steps.next(organ)
    if "prostate" not in models:
        raise InputDataError("the prostate was not modelled", path=case.mri_dir)
    summary = {
        "case_id": case.case_id,
        "software_version": __version__,
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "source": structures.source,
        "frame": "DICOM patient LPS, mm",
        "organs": {
            o: {
                "method": m.method, "n_params": m.n_params, "fit_error_mm": m.fit_error_mm,
                "n_contour_points": m.n_contour_points, "n_slices": m.n_slices, "seconds": round(m.seconds, 4),
                "roi_name": m.roi_name, "n_vertices": int(len(m.vertices)), "n_faces": int(len(m.faces)),
                "n_points": int(len(m.points)),
                **({"fallback_from": m.extra["fallback_from"]} if "fallback_from" in m.extra else {}),
            }
            for o, m in models.items()
        },
        "errors": errors,
        "prostate_center_mri": mesh_centroid(models["prostate"].vertices, models["prostate"].faces).tolist(),
        "inputs_sha256": digest,
        "options": options,
    }
    centroids = {}
    for o in sorted((o for o in selected if is_tumor(o)), key=lambda o: int(o[len("tumor_"):])):
        if o in models:
            centroids[o] = mesh_centroid(models[o].vertices, models[o].faces).tolist()
        else:
            # A lesion drawn on one slice has no surface, but its position still matters (expected TRE).
            cs = [c for r in selected[o] for c in structures.contours.get(r, []) if len(c) >= 3]
            if cs:
                centroids[o] = polygon_area_centroid(cs)[1].tolist()
    if centroids:
        summary["tumor_centroid_mri"] = next(iter(centroids.values()))
        summary["tumor_centroids_mri"] = centroids
    with atomic_directory(out, replace=True) as tmp:
        for o, m in models.items():
            write_ply(tmp / "models" / f"{o}.ply", m.vertices, m.faces, comments=[f"ralpmr {__version__} {o} {m.method} LPS mm"])
            write_ply(tmp / "points" / f"{o}.ply", m.points, normals=m.normals, comments=[f"ralpmr {__version__} {o} points LPS mm"])
            if "model" in m.extra:
                atomic_write_json(tmp / "params" / f"{o}.json", m.extra["model"])
        summary["seconds"] = round(time.perf_counter() - t_start, 3)
        if write_scene:
            _write_scene(tmp / "scene.glb", models, summary)
        _viewer_exports(tmp, case, models, summary)
        atomic_write_json(tmp / "preop.json", summary)
    return summary


def _warm_up() -> None:
    """Import the heavy modules before the per-organ clocks start (their seconds measure the fit)."""
    import open3d  # noqa: F401
    import scipy.optimize  # noqa: F401
    import skimage.measure  # noqa: F401

    from .metrics import point_to_mesh_distance

    point_to_mesh_distance(np.zeros((1, 3)), np.eye(3), np.array([[0, 1, 2]]))


def _viewer_exports(out: Path, case: Case, models: dict[str, OrganModel], summary: dict) -> None:
    """What the viewer shows beside the models: nerve-sparing distances and the MR volume (no identifiers)."""
    from ..scene.mri_volume import export_mri_volume
    from .measure import nerve_sparing_measurements

    meshes = {o: (m.vertices, m.faces) for o, m in models.items()}
    summary["measurements"] = nerve_sparing_measurements(meshes)
    try:
        summary["mri_volume"] = export_mri_volume(case.mri_dir, meshes, out)
    except RalpmrError as exc:  # a label map without its image: the viewer shows models only
        log.warning("no MR planes for the viewer: %s", exc)


def _write_scene(path: Path, models: dict[str, OrganModel], summary: dict) -> None:
    from ..scene.gltf import build_planning_scene

    meshes = {o: (m.vertices, m.faces) for o, m in models.items()}
    extras = {"case_id": summary["case_id"], "software_version": summary["software_version"]}
    build_planning_scene(meshes, extras).write_glb(path)


def _cached_summary(out: Path, digest: str, options: dict) -> dict | None:
    pj = out / "preop.json"
    if not pj.is_file():
        return None
    try:
        summary = json.loads(pj.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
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
    return summary
