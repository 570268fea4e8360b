"""Organ models from MRI contours: the library part of pre-op (no files read or written).

:func:`model_organ` fits one organ (hybrid ESQ+RBF or Poisson) and :func:`model_organs` every
organ of a :class:`Structures`; :func:`preop_summary` is the ``preop.json`` content of the
result.  Reading a case's contours and writing ``preop/`` is the pipeline's job
(:mod:`ralpmr.pipeline.preop`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .. import __version__
from ..errors import InputDataError, RalpmrError
from ..geometry import mesh_centroid, vertex_normals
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

    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(np.asarray(faces, np.int32))
    )
    mesh.compute_vertex_normals()
    pcd = o3d.geometry.PointCloud(mesh.vertices)
    pcd.normals = mesh.vertex_normals
    pcd = pcd.voxel_down_sample(spacing_mm)
    n = np.asarray(pcd.normals)
    return np.asarray(pcd.points), n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def _better_poisson(organ: str, poisson, all_pts: np.ndarray, hybrid_mean_mm: float):
    """``(Poisson model, its error summary)`` when it fits the contours better than the hybrid did, else None."""
    from .metrics import error_summary, point_to_mesh_distance

    try:
        alt = poisson()
    except ValueError:
        return None
    d_alt = point_to_mesh_distance(all_pts, alt[0], alt[1])
    if d_alt.mean() >= hybrid_mean_mm:
        return None
    log.info("%s: hybrid fit error %.2f mm; Poisson %.2f mm is used", organ, hybrid_mean_mm, d_alt.mean())
    alt[5]["fallback_from"] = {"method": "hybrid", "fit_error_mean_mm": hybrid_mean_mm}
    return alt, error_summary(d_alt)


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
        better = _better_poisson(organ, poisson, all_pts, err["mean"])
        if better is not None:
            (V, F, P, N, n_params, extra), err = better
            method = "poisson"
    return OrganModel(
        organ=organ,
        method=method,
        vertices=V,
        faces=np.asarray(F, np.int64),
        points=P,
        normals=N,
        n_params=n_params,
        fit_error_mm=err,
        n_contour_points=int(len(all_pts)),
        seconds=time.perf_counter() - t0,
        roi_name=roi_name,
        n_slices=n_slices,
        extra=extra,
    )


def _model_one(organ, rois, structures, models, errors, hybrid_options, mesh_frequency, points_frequency) -> None:
    contours = [c for r in rois for c in structures.contours.get(r, [])]
    try:
        m = model_organ(
            organ,
            contours,
            slice_normal=structures.slice_normal,
            roi_name="+".join(rois),
            hybrid_options=hybrid_options,
            mesh_frequency=mesh_frequency,
            points_frequency=points_frequency,
        )
    except RalpmrError as exc:
        if organ == "prostate":
            raise
        errors[organ] = str(exc)
        log.warning("%s not modelled: %s", organ, exc)
        return
    models[organ] = m
    log.debug(
        "%s: %s, %s params, fit error mean %.3f mm, %.2f s",
        organ,
        m.method,
        m.n_params,
        m.fit_error_mm["mean"],
        m.seconds,
    )


def model_organs(
    structures: Structures,
    organs: list[str] | None = None,
    *,
    hybrid_options: dict | None = None,
    mesh_frequency: int = MESH_FREQUENCY,
    points_frequency: int = POINTS_FREQUENCY,
    progress_callback=None,
) -> tuple[dict[str, OrganModel], dict[str, str], dict[str, list[str]]]:
    """Model the organs of *structures* (only *organs*, and always the prostate).

    Returns
    -------
    models : {organ: OrganModel}
    errors : {organ: message} for the organs that could not be modelled
    selected : {organ: ROI names} of the organs asked for

    Raises
    ------
    RalpmrError
        The prostate could not be modelled (other organs that fail are listed in *errors*).
    """
    selected = {o: r for o, r in structures.organ_rois.items() if organs is None or o in organs or o == "prostate"}
    models: dict[str, OrganModel] = {}
    errors: dict[str, str] = {}
    order = sorted(selected, key=lambda o: (o != "prostate", is_tumor(o), o))
    with Steps(order, desc="preop", callback=progress_callback) as steps:
        for organ in order:
            _model_one(
                organ, selected[organ], structures, models, errors, hybrid_options, mesh_frequency, points_frequency
            )
            steps.next(organ)
    return models, errors, selected


def _tumour_centroids(models: dict[str, OrganModel], selected: dict[str, list[str]], structures: Structures) -> dict:
    centroids = {}
    for o in sorted((o for o in selected if is_tumor(o)), key=lambda o: int(o[len("tumor_") :])):
        if o in models:
            centroids[o] = mesh_centroid(models[o].vertices, models[o].faces).tolist()
        else:
            # A lesion drawn on one slice has no surface, but its position still matters (expected TRE).
            cs = [c for r in selected[o] for c in structures.contours.get(r, []) if len(c) >= 3]
            if cs:
                centroids[o] = polygon_area_centroid(cs)[1].tolist()
    return centroids


def _organ_entry(m: OrganModel) -> dict:
    return {
        "method": m.method,
        "n_params": m.n_params,
        "fit_error_mm": m.fit_error_mm,
        "n_contour_points": m.n_contour_points,
        "n_slices": m.n_slices,
        "seconds": round(m.seconds, 4),
        "roi_name": m.roi_name,
        "n_vertices": int(len(m.vertices)),
        "n_faces": int(len(m.faces)),
        "n_points": int(len(m.points)),
        **({"fallback_from": m.extra["fallback_from"]} if "fallback_from" in m.extra else {}),
    }


def preop_summary(
    case_id: str,
    structures: Structures,
    models: dict[str, OrganModel],
    errors: dict[str, str],
    selected: dict[str, list[str]],
    *,
    inputs_sha256: str,
    options: dict,
) -> dict:
    """The ``preop.json`` content of modelled organs (per-organ method, fit error, timing; centroids)."""
    summary = {
        "case_id": case_id,
        "software_version": __version__,
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "source": structures.source,
        "frame": "DICOM patient LPS, mm",
        "organs": {o: _organ_entry(m) for o, m in models.items()},
        "errors": errors,
        "prostate_center_mri": mesh_centroid(models["prostate"].vertices, models["prostate"].faces).tolist(),
        "inputs_sha256": inputs_sha256,
        "options": options,
    }
    centroids = _tumour_centroids(models, selected, structures)
    if centroids:
        summary["tumor_centroid_mri"] = next(iter(centroids.values()))
        summary["tumor_centroids_mri"] = centroids
    return summary
