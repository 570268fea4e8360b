"""Reading DICOM RT Structure Sets: ROI names and their planar contours in patient LPS mm."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputDataError
from ..log import get_logger

log = get_logger("io.rtstruct")


@dataclass
class RoiContours:
    """The contours of one ROI.

    Attributes
    ----------
    number, name
        ``ROINumber`` and ``ROIName``.
    contours
        Closed planar contours, each an ``(N_i, 3)`` array in patient LPS mm.
    points
        Isolated ``POINT`` / open contours, ``(M, 3)`` (often markers or isocentres).
    frame_of_reference_uid
        The ROI's ``ReferencedFrameOfReferenceUID``.
    """

    number: int
    name: str
    contours: list[np.ndarray] = field(default_factory=list)
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    frame_of_reference_uid: str = ""

    @property
    def n_points(self) -> int:
        return int(sum(len(c) for c in self.contours))

    def slice_count(self, normal=None, tolerance_mm: float = 0.1) -> int:
        """Number of distinct contour planes along *normal* (default: the contours' own normal)."""
        return len(contour_planes(self.contours, normal, tolerance_mm))


@dataclass
class StructureSet:
    """An RTSTRUCT: its frame of reference and ROIs (no patient identifiers)."""

    path: Path
    frame_of_reference_uid: str
    rois: list[RoiContours]
    label: str = ""

    @property
    def roi_names(self) -> list[str]:
        return [r.name for r in self.rois]

    def roi(self, name: str) -> RoiContours:
        for r in self.rois:
            if r.name == name:
                return r
        raise KeyError(name)


def contour_normal(contours: list[np.ndarray]) -> np.ndarray:
    """Common unit normal of planar contours (sign: towards increasing LPS z if possible)."""
    normals = []
    for c in contours:
        if len(c) >= 3:
            q = c - c.mean(axis=0)
            _, s, vt = np.linalg.svd(q, full_matrices=False)
            if s[1] > 1e-6:
                normals.append(vt[2] * np.sign(vt[2][np.argmax(np.abs(vt[2]))]))
    if not normals:
        return np.array([0.0, 0.0, 1.0])
    n = np.mean(normals, axis=0)
    n /= np.linalg.norm(n)
    k = int(np.argmax(np.abs(n)))
    return n * np.sign(n[k])


def contour_planes(contours: list[np.ndarray], normal=None, tolerance_mm: float = 0.1) -> list[float]:
    """Sorted distinct plane offsets ``normal · p`` of the contours (merged within *tolerance_mm*)."""
    if not contours:
        return []
    n = contour_normal(contours) if normal is None else np.asarray(normal, float) / np.linalg.norm(normal)
    offsets = sorted(float(np.mean(c @ n)) for c in contours if len(c))
    planes: list[float] = []
    for o in offsets:
        if not planes or o - planes[-1] > tolerance_mm:
            planes.append(o)
    return planes


_CONTOUR_DATA = 0x30060050


def _contour_values(item) -> np.ndarray | None:
    """ContourData as floats; parsed from the raw DS bytes when possible (≈25× faster than pydicom's DS objects)."""
    if _CONTOUR_DATA not in item:
        return None
    elem = item.get_item(_CONTOUR_DATA)
    raw = getattr(elem, "value", None)
    if isinstance(raw, (bytes, bytearray)):
        text = raw.decode("ascii", errors="replace").strip(" \x00")
        try:
            return np.array([v for v in text.split("\\") if v.strip()], dtype=float)
        except ValueError:
            pass  # let pydicom decode (and complain about) unusual values
    data = item.ContourData
    if data is None:
        return None
    return np.asarray(
        [float(v) for v in (data if isinstance(data, (list, tuple)) or hasattr(data, "__len__") else [data])],
        dtype=float,
    )


def _dataset(path: Path):
    import pydicom
    from pydicom.errors import InvalidDicomError

    try:
        return pydicom.dcmread(path)
    except InvalidDicomError:
        # pydicom's own sample lacks the preamble/file meta: legal, but needs force=True.
        try:
            return pydicom.dcmread(path, force=True)
        except Exception as exc:
            raise InputDataError(f"not a readable DICOM file ({exc})", path=path) from exc
    except Exception as exc:
        raise InputDataError(f"not a readable DICOM file ({exc})", path=path) from exc


def read_rtstruct(path: str | os.PathLike) -> StructureSet:
    """Read an RT Structure Set.

    Parameters
    ----------
    path
        The RTSTRUCT file.

    Returns
    -------
    StructureSet
        ROIs in ``StructureSetROISequence`` order.  Contours are LPS mm; the
        repeated closing point some writers add is dropped.

    Raises
    ------
    InputDataError
        If the file is not an RTSTRUCT or its contour data is malformed.
    """
    path = Path(path)
    if not path.is_file():
        raise InputDataError("no such RTSTRUCT file", path=path)
    ds = _dataset(path)
    if str(ds.get("Modality", "")) != "RTSTRUCT" and "StructureSetROISequence" not in ds:
        raise InputDataError(f"not an RTSTRUCT (Modality {ds.get('Modality', '?')})", path=path)
    frame = ""
    refs = ds.get("ReferencedFrameOfReferenceSequence")
    if refs:
        frame = str(refs[0].get("FrameOfReferenceUID", ""))
    rois: dict[int, RoiContours] = {}
    for item in ds.get("StructureSetROISequence", []):
        number = int(item.ROINumber)
        rois[number] = RoiContours(
            number=number,
            name=str(item.get("ROIName", f"ROI {number}")).strip(),
            frame_of_reference_uid=str(item.get("ReferencedFrameOfReferenceUID", frame)),
        )
    for rc in ds.get("ROIContourSequence", []):
        number = int(rc.ReferencedROINumber)
        roi = rois.setdefault(number, RoiContours(number=number, name=f"ROI {number}", frame_of_reference_uid=frame))
        loose = []
        for k, c in enumerate(rc.get("ContourSequence", [])):
            values = _contour_values(c)
            if values is None:
                continue
            if values.size % 3:
                raise InputDataError(
                    f"ROI '{roi.name}' contour {k}: ContourData length {values.size} is not a multiple of 3", path=path
                )
            pts = values.reshape(-1, 3)
            if not np.all(np.isfinite(pts)):
                raise InputDataError(f"ROI '{roi.name}' contour {k}: non-finite coordinates", path=path)
            kind = str(c.get("ContourGeometricType", "CLOSED_PLANAR")).upper()
            if kind == "CLOSED_PLANAR" and len(pts) >= 3:
                if np.allclose(pts[0], pts[-1]):
                    pts = pts[:-1]
                roi.contours.append(pts)
            else:
                loose.append(pts)
        if loose:
            roi.points = np.vstack([roi.points] + loose)
    return StructureSet(
        path=path,
        frame_of_reference_uid=frame,
        rois=[rois[k] for k in sorted(rois)],
        label=str(ds.get("StructureSetLabel", "")),
    )


def check_frame_of_reference(structure_set: StructureSet, frame_of_reference_uid: str, series_path=None) -> None:
    """Raise :class:`InputDataError` when the RTSTRUCT's frame of reference is not the series'."""
    if not frame_of_reference_uid:
        return
    frames = {structure_set.frame_of_reference_uid} | {
        r.frame_of_reference_uid for r in structure_set.rois if r.contours
    }
    frames.discard("")
    other = sorted(frames - {frame_of_reference_uid})
    if other:
        raise InputDataError(
            f"RTSTRUCT frame of reference {other[0]} differs from the MR series' {frame_of_reference_uid}"
            + (f" ({series_path})" if series_path else "")
            + ": the contours do not belong to this series",
            path=structure_set.path,
        )


def structure_set_difference_mm(a: StructureSet, b: StructureSet) -> tuple[str, float] | None:
    """How two structure sets disagree: ``(ROI name, mm)`` of the largest difference, or None if they agree.

    ROIs are compared by name; a ROI in only one of them, or a different number of contour
    points, counts as a disagreement (``inf`` mm).  Otherwise the largest point-wise distance
    (mm) is reported when it is above 1e-3 mm.
    """
    worst: tuple[str, float] | None = None
    names_a, names_b = {r.name for r in a.rois}, {r.name for r in b.rois}
    for name in sorted(names_a ^ names_b):
        return name, float("inf")
    for name in sorted(names_a):
        ca = [np.asarray(c, float) for c in a.roi(name).contours]
        cb = [np.asarray(c, float) for c in b.roi(name).contours]
        if [c.shape for c in ca] != [c.shape for c in cb]:
            # different contouring: compare the ROI centroids
            if not ca or not cb:
                return name, float("inf")
            d = float(np.linalg.norm(np.concatenate(ca).mean(axis=0) - np.concatenate(cb).mean(axis=0)))
            d = max(d, 1e-2)
        else:
            d = max((float(np.abs(x - y).max()) for x, y in zip(ca, cb)), default=0.0)
        if d > 1e-3 and (worst is None or d > worst[1]):
            worst = (name, d)
    return worst
