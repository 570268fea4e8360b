"""A case's pre-op inputs: the ROI contours under ``mri/`` (RTSTRUCT or NIfTI labels), the MR image, their hash.

An RTSTRUCT's ROI names are mapped to organs by :mod:`ralpmr.io.rois` (``case.json``
``roi_map`` overriding); a NIfTI label map's values by ``case.json`` ``label_map`` (``"1"``,
``"1+2"``), without which all non-zero labels together are the prostate (the MSD zonal labels).
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Any

import numpy as np

from ..case import Case, open_case
from ..errors import InputDataError
from ..io.folder import files_under
from ..log import get_logger
from ..shape.preop import Structures

log = get_logger("preop")

_LABEL_NAMES = ("labels.nii.gz", "labels.nii", "label.nii.gz", "label.nii", "mask.nii.gz", "mask.nii")


def _label_file(mri_dir: Path) -> Path | None:
    found = [mri_dir / name for name in _LABEL_NAMES if (mri_dir / name).is_file()] or sorted(
        p
        for p in files_under(mri_dir)
        if ".nii" in p.name.lower() and any(k in p.name.lower() for k in ("label", "mask", "seg"))
    )
    return found[0] if found else None


def read_structures(case: Case) -> Structures:
    """Read the ROI contours of *case* (RTSTRUCT if present, else a NIfTI label map) and map them to organs.

    Raises
    ------
    RalpmrError
        No contours, a frame-of-reference mismatch, or no prostate ROI (the
        message names the ROIs that are there).
    """
    from ..io.dicom import scan_dicom_folder
    from ..io.rois import map_rois

    mri_dir = case.require_mri()
    found = scan_dicom_folder(mri_dir, read_pixels=False)
    if found.rtstructs:
        structures = _from_rtstruct(found, mri_dir, case.meta.get("rtstruct"), case.root / "case.json")
        structures.organ_rois = map_rois(structures.roi_names, case.roi_map, where=case.root / "case.json")
    else:
        label = _label_file(mri_dir)
        if label is None:
            what = f"{len(found.series)} image series" if found.series else "no DICOM images"
            raise InputDataError(
                f"no contours: found {what} but no RTSTRUCT file and no labels.nii[.gz]; add the expert contours "
                "(at least the prostate) as an RTSTRUCT of this series, or a label map mri/labels.nii[.gz]",
                path=mri_dir,
            )
        structures = _from_labels(label, _label_map(case))
    if "prostate" not in structures.organ_rois:
        names = ", ".join(f"'{n}'" for n in structures.roi_names) or "none"
        absent = _mapped_rois_absent(case.roi_map, "prostate", structures.roi_names)
        if absent:  # the user did name one: say that name is not there, not to name one
            raise InputDataError(
                f"case.json's roi_map maps {', '.join(repr(n) for n in absent)} to the prostate, but there is no "
                f"ROI of that name (the ROIs present: {names})",
                path=case.root / "case.json",
            )
        raise InputDataError(
            f"no prostate ROI among the ROIs present ({names}); name one in case.json, e.g. "
            '{"roi_map": {"<ROI name>": "prostate"}}',
            path=mri_dir,
        )
    return structures


def _mapped_rois_absent(roi_map: dict[str, str], organ: str, roi_names: list[str]) -> list[str]:
    """The ROI names *roi_map* maps to *organ* that none of *roi_names* matches (case-insensitively)."""
    from ..io.rois import normalise_roi_name

    present = {normalise_roi_name(n) for n in roi_names}
    return [k for k, v in roi_map.items() if str(v).strip().lower() == organ and normalise_roi_name(k) not in present]


def _choose_rtstruct(sets: list, series_frames: dict, mri_dir: Path, wanted: str | None, case_json: Path):
    """The structure set to use: the one case.json names, else the only one (copies that agree count once).

    Two that disagree are an error naming both files: using either silently could put the
    model millimetres off.
    """
    from ..io.rtstruct import structure_set_difference_mm

    if wanted:
        named = [s for s in sets if s.path.name == wanted or str(s.path.relative_to(mri_dir)) == wanted]
        if not named:
            raise InputDataError(
                f"case.json names rtstruct {wanted!r} but mri/ has no such RTSTRUCT "
                f"(it has: {', '.join(str(s.path.relative_to(mri_dir)) for s in sets)})",
                path=case_json,
            )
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
                f'case.json, e.g. {{"rtstruct": "{chosen.path.name}"}}',
                path=mri_dir,
            )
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
    """``case.json`` ``label_map`` (label value(s) → organ), and the ``roi_map`` entries keyed by label values."""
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
    from ..io.nifti import check_labels_match_image, image_beside, label_contours, parse_label_key, read_label_volume
    from ..io.rois import validate_organ_key

    vol = read_label_volume(path)
    image = image_beside(path)
    if image is not None:
        check_labels_match_image(vol, image)
    present = vol.values()
    if not present:
        raise InputDataError("label map is empty (no non-zero voxels)", path=path)
    # organ -> (the roi_map keys, their label values); without a map, MSD-style zonal labels
    # (1 = PZ, 2 = TZ): the gland is their union
    groups: dict[str, tuple[list[str], list[int]]] = {}
    if not roi_map:
        groups["prostate"] = (["+".join(str(v) for v in present)], present)
    for key, organ in roi_map.items():
        organ = str(organ).strip().lower()
        if organ not in ("ignore", "", "none"):
            keys, values = groups.setdefault(validate_organ_key(organ, path), ([], []))
            keys.append(str(key))
            values.extend(v for v in parse_label_key(key) if v in present)
    rois = {organ: "+".join(keys) for organ, (keys, values) in groups.items() if values}
    contours = {roi: label_contours(vol, groups[organ][1]) for organ, roi in rois.items()}
    contours = contours or {str(v): [] for v in present}
    normal = vol.affine[:3, vol.slice_axis] / np.linalg.norm(vol.affine[:3, vol.slice_axis])
    organ_rois = {organ: [roi] for organ, roi in rois.items()}
    return Structures(contours=contours, source="nifti", slice_normal=normal, organ_rois=organ_rois)


def read_mr_image(mri_dir: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """The case's MR image as ``(values [i, j, k], T_voxel_to_lps)``; InputDataError when there is none.

    A DICOM MR series under *mri_dir* (voxel ``(column, row, slice)``), else ``image.nii[.gz]``
    (voxel ``(i, j, k)`` as stored, RAS affine turned to LPS).
    """
    from ..io.dicom import scan_dicom_folder

    mri_dir = Path(mri_dir)
    found = scan_dicom_folder(mri_dir, read_pixels=True)
    series = [s for s in found.series if s.modality == "MR" and s.pixels is not None]
    if series:
        s = series[0]
        if len(found.series) > 1:  # a folder mixing series: say which one the viewer shows
            log.warning(
                "%s: %d image series; the viewer shows the MR series with the most slices, %s; not shown: %s",
                mri_dir,
                len(found.series),
                _series_label(s, mri_dir),
                ", ".join(_series_label(o, mri_dir) for o in found.series if o is not s),
            )
        label = None if found.rtstructs else _label_file(mri_dir)
        if label is not None:
            _warn_unless_labels_on_series_grid(label, s, mri_dir)
        return np.asarray(s.pixels, np.float32).transpose(2, 1, 0), np.asarray(s.affine, float)
    for name in ("image.nii.gz", "image.nii"):
        path = mri_dir / name
        if path.is_file():
            import nibabel as nib

            from ..io.nifti import RAS_TO_LPS

            try:
                img: Any = nib.load(str(path))  # a Nifti1Image; nibabel's stubs say FileBasedImage
                data = np.asanyarray(img.dataobj).astype(np.float32)
            except Exception as exc:
                raise InputDataError(f"not a readable NIfTI image ({exc})", path=path) from None
            if data.ndim == 4:
                data = data[..., 0]
            if data.ndim != 3:
                raise InputDataError(f"MR image must be 3-D, got shape {data.shape}", path=path)
            return data, RAS_TO_LPS @ np.asarray(img.affine, float)
    raise InputDataError("no MR image (DICOM MR series or image.nii[.gz]) to show in the viewer", path=mri_dir)


def _grid_corners(affine: np.ndarray, shape_ijk) -> np.ndarray:
    """The 8 corner voxel centres (LPS mm) of a grid of *shape_ijk* voxels under the voxel → LPS *affine*."""
    corners = np.array(
        [[i, j, k] for i in (0, shape_ijk[0] - 1) for j in (0, shape_ijk[1] - 1) for k in (0, shape_ijk[2] - 1)]
    )
    return corners @ np.asarray(affine, float)[:3, :3].T + np.asarray(affine, float)[:3, 3]


def _warn_unless_labels_on_series_grid(label: Path, series, mri_dir: Path, tol_mm: float = 1.0) -> None:
    """Warn when a label map is not on the MR series' grid: the viewer would show another image under its models.

    The grids are compared by their corner voxel centres in LPS, so a label map stored with other axis
    order or direction (a NIfTI conversion) still matches the series it was drawn on.
    """
    from scipy.spatial.distance import cdist

    from ..io.nifti import read_label_volume

    labels = read_label_volume(label)
    ours = _grid_corners(labels.affine, labels.labels.shape[:3])
    theirs = _grid_corners(series.affine, series.shape[::-1])  # (slices, rows, columns) → (column, row, slice)
    off = float(cdist(ours, theirs).min(axis=1).max())
    if off > tol_mm:
        log.warning(
            "%s: the label map is not on the grid of the MR series the viewer shows, %s (corners up to %.0f mm apart): "
            "the MR planes are not the image the labels were drawn on",
            label,
            _series_label(series, mri_dir),
            off,
        )


def _series_label(series, mri_dir: Path) -> str:
    """``'T2 TSE' (MR, 19 slices, t2/1-01.dcm …)``: a series as a user finds it in the folder (no identifiers)."""
    first = series.files[0]
    where = first.relative_to(mri_dir) if first.is_relative_to(mri_dir) else first
    n = series.shape[0]
    slices = f"{n} slice{'s' if n != 1 else ''}"
    return f"{series.description or 'no description'!r} ({series.modality}, {slices}, {where} …)"


def preop_inputs_sha256(case) -> str:
    """SHA-256 over the files under ``mri/`` (relative path + content) and ``case.json``."""
    if not isinstance(case, Case):
        case = open_case(case)
    h = hashlib.sha256()
    files = files_under(case.mri_dir, hidden=True)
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
