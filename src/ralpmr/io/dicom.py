"""Reading DICOM image series (MR, and any other single-frame image series) in patient LPS mm.

Slices are ordered by their position along the slice normal (``row × column``
direction cosines), never by file name or ``InstanceNumber``; oblique
orientations are kept exactly in the voxel → patient affine.

Conventions
-----------
``ImageSeries.pixels`` has shape ``(n_slices, rows, columns)``.  The affine
``ImageSeries.affine`` maps a voxel index ``(column, row, slice)`` — the DICOM /
ITK order, ``x`` index first — to patient LPS millimetres::

    lps = affine @ [column, row, slice, 1]
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputDataError
from ..log import get_logger
from .folder import files_under

log = get_logger("io.dicom")

#: SOP classes of RT Structure Sets.
RTSTRUCT_SOP_CLASS = "1.2.840.10008.5.1.4.1.1.481.3"
_IMAGE_MODALITIES = {"MR", "CT", "PT", "OT", "US", "NM"}
_POSITION_TOLERANCE_MM = 1e-3


@dataclass
class ImageSeries:
    """One image series on a regular grid, in patient LPS mm.

    Attributes
    ----------
    affine
        4×4 voxel ``(column, row, slice)`` → patient LPS mm.
    pixels
        ``(n_slices, rows, columns)`` float32 values with rescale applied, or None
        when read with ``read_pixels=False``.
    shape
        ``(n_slices, rows, columns)``.
    series_uid, frame_of_reference_uid, modality, description
        Identification (no patient identifiers are kept).
    files
        The slice files, in geometric order.
    """

    affine: np.ndarray
    shape: tuple[int, int, int]
    series_uid: str
    frame_of_reference_uid: str
    modality: str
    description: str
    files: list[Path]
    pixels: np.ndarray | None = None

    @property
    def spacing(self) -> tuple[float, float, float]:
        """Voxel size (column step, row step, slice step) in mm."""
        return tuple(float(np.linalg.norm(self.affine[:3, k])) for k in range(3))  # type: ignore[return-value]

    @property
    def slice_normal(self) -> np.ndarray:
        """Unit vector along increasing slice index (patient LPS)."""
        n = self.affine[:3, 2]
        return n / np.linalg.norm(n)

    def index_to_lps(self, index) -> np.ndarray:
        """Voxel indices ``(..., 3)`` as ``(column, row, slice)`` → LPS mm."""
        idx = np.asarray(index, dtype=float)
        return idx @ self.affine[:3, :3].T + self.affine[:3, 3]

    def lps_to_index(self, points) -> np.ndarray:
        """LPS mm ``(..., 3)`` → continuous voxel indices ``(column, row, slice)``."""
        p = np.asarray(points, dtype=float)
        inv = np.linalg.inv(self.affine)
        return p @ inv[:3, :3].T + inv[:3, 3]


@dataclass
class DicomFolder:
    """What a folder of DICOM files holds: image series, structure sets, and files skipped."""

    series: list[ImageSeries] = field(default_factory=list)
    rtstructs: list[Path] = field(default_factory=list)
    skipped: list[tuple[Path, str]] = field(default_factory=list)


#: MR / CT / enhanced MR image storage: objects that must carry a slice's geometry and pixels
_IMAGE_SOP_CLASSES = {"1.2.840.10008.5.1.4.1.1.4", "1.2.840.10008.5.1.4.1.1.2", "1.2.840.10008.5.1.4.1.1.4.1"}


def _truncation(path: Path, ds, pixel_offset: int) -> str | None:
    """Why the pixel data of an uncompressed image file is cut short, or None when it is complete.

    The header read stops at the pixel data element (*pixel_offset*); its value must fit
    in the file.  Compressed (encapsulated) transfer syntaxes are left to the decoder.
    """
    meta = getattr(ds, "file_meta", None)
    syntax = str(getattr(meta, "TransferSyntaxUID", "") or "")
    uncompressed = {"", "1.2.840.10008.1.2", "1.2.840.10008.1.2.1", "1.2.840.10008.1.2.2"}
    if syntax not in uncompressed or "Rows" not in ds or "Columns" not in ds:
        return None
    try:
        nbytes = (
            int(ds.Rows)
            * int(ds.Columns)
            * int(ds.get("SamplesPerPixel", 1) or 1)
            * int(ds.get("NumberOfFrames", 1) or 1)
            * ((int(ds.get("BitsAllocated", 16) or 16) + 7) // 8)
        )
    except (TypeError, ValueError):
        return None
    element_header = 8 if syntax == "1.2.840.10008.1.2" else 12
    size = path.stat().st_size
    if size <= pixel_offset:
        return "pixel data is missing (the file ends after the header)"
    if size < pixel_offset + element_header + nbytes:
        return (
            f"pixel data is truncated: the file has {size - pixel_offset - element_header} of the "
            f"{nbytes} bytes a {int(ds.Columns)}x{int(ds.Rows)} slice needs"
        )
    return None


def _read_header(path: Path):
    """Read a DICOM header (no pixels) or return ``(None, reason)``.

    Raises :class:`InputDataError` for an image slice whose pixel data is cut short.
    """
    import pydicom
    from pydicom.errors import InvalidDicomError

    try:
        with open(path, "rb") as fh:
            ds = pydicom.dcmread(fh, stop_before_pixels=True)
            offset = fh.tell()
        if _is_image(ds):
            reason = _truncation(path, ds, offset)
            if reason:
                raise InputDataError(reason, path=path)
        elif str(ds.get("SOPClassUID", "")) in _IMAGE_SOP_CLASSES:
            # an MR/CT image object without its geometry: the file was cut inside its header
            missing = [
                k for k in ("ImagePositionPatient", "ImageOrientationPatient", "PixelSpacing", "Rows") if k not in ds
            ]
            raise InputDataError(
                f"image slice is incomplete (no {', '.join(missing)}; the file has "
                f"{path.stat().st_size} bytes: truncated?)",
                path=path,
            )
        return ds, None
    except InputDataError:
        raise
    except InvalidDicomError:
        pass
    except Exception as exc:  # truncated/corrupt files raise assorted errors
        return None, f"unreadable DICOM ({type(exc).__name__}: {exc})"
    # Files without the 128-byte preamble / file meta (legal in old exports) need force=True;
    # accept them only if they look like a real dataset.
    try:
        ds = pydicom.dcmread(path, stop_before_pixels=True, force=True)
    except Exception as exc:
        return None, f"not a DICOM file ({type(exc).__name__})"
    if "SOPClassUID" not in ds and "Modality" not in ds:
        return None, "not a DICOM file"
    return ds, None


def _is_rtstruct(ds) -> bool:
    return str(ds.get("SOPClassUID", "")) == RTSTRUCT_SOP_CLASS or str(ds.get("Modality", "")) == "RTSTRUCT"


def _is_image(ds) -> bool:
    return (
        "ImagePositionPatient" in ds
        and "ImageOrientationPatient" in ds
        and "PixelSpacing" in ds
        and "Rows" in ds
        and str(ds.get("Modality", "")) in _IMAGE_MODALITIES
    )


def scan_dicom_folder(folder: str | os.PathLike, *, read_pixels: bool = True) -> DicomFolder:
    """Find the image series and RT structure sets under *folder* (any nesting).

    Files that are not DICOM, or DICOM objects that are neither images on a
    grid nor structure sets, are skipped with a warning naming each of them.

    Parameters
    ----------
    folder
        Folder to search recursively (hidden files are ignored).
    read_pixels
        Also load the pixel data of each series.

    Returns
    -------
    DicomFolder
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputDataError("no such DICOM folder", path=folder)
    out = DicomFolder()
    by_series: dict[str, list[tuple[Path, object]]] = {}
    for path in files_under(folder):
        if path.suffix.lower() in {".nii", ".gz", ".json", ".md", ".txt", ".yaml", ".yml", ".csv"}:
            continue
        ds, reason = _read_header(path)
        if ds is None:
            out.skipped.append((path, reason))
            continue
        if _is_rtstruct(ds):
            out.rtstructs.append(path)
        elif _is_image(ds):
            uid = str(ds.get("SeriesInstanceUID", "")) or f"no-uid:{path.parent}"
            by_series.setdefault(uid, []).append((path, ds))
        else:
            out.skipped.append((path, f"DICOM {ds.get('Modality', '?')} object is not an image slice nor an RTSTRUCT"))
    for path, reason in out.skipped:
        log.warning("skipping %s: %s", path, reason)
    for uid, members in by_series.items():
        out.series.append(_assemble_series(uid, members, read_pixels=read_pixels, skipped=out.skipped))
    out.series.sort(key=lambda s: -s.shape[0])
    return out


def _orientation(ds) -> tuple[np.ndarray, np.ndarray]:
    iop = np.asarray([float(v) for v in ds.ImageOrientationPatient], dtype=float)
    row_dir, col_dir = iop[:3], iop[3:]
    return row_dir / np.linalg.norm(row_dir), col_dir / np.linalg.norm(col_dir)


def _slice_vector(entries: list, first_path: Path, skipped: list[tuple[Path, str]]) -> np.ndarray:
    """The step from slice to slice (LPS mm) of slices sorted along their normal, checking their spacing.

    A gap of about two steps where a file of the folder was skipped is that slice cut short (a copy
    truncated before its DICOM header): an error naming it, since every slice after the gap would be
    misplaced.  Other uneven spacing is a warning saying how far off the regular grid puts slices.
    """
    dist = np.array([e[0] for e in entries])
    gaps = np.diff(dist)
    if np.any(gaps < _POSITION_TOLERANCE_MM):
        dup = entries[int(np.argmin(gaps)) + 1][2]
        raise InputDataError("two slices of the series share one position (duplicate slice?)", path=dup)
    step = float(np.median(gaps))
    folders = {e[2].parent for e in entries}
    beside = [(p, why) for p, why in skipped if p.parent in folders]
    wide = int(np.argmax(gaps))
    if beside and gaps[wide] > 1.5 * step:
        (path, why), a, b = beside[0], entries[wide][2], entries[wide + 1][2]
        raise InputDataError(
            f"a slice is missing between {a.name} and {b.name} ({gaps[wide]:.1f} mm apart, the others "
            f"{step:.1f} mm) and this file of the series' folder was skipped ({why}): a cut-short copy of it?",
            path=path,
        )
    slice_vec = (entries[-1][1] - entries[0][1]) / (len(entries) - 1)
    if np.max(np.abs(gaps - step)) > max(0.01 * step, 0.01):
        spacing = float(np.linalg.norm(slice_vec))
        off = float(np.max(np.abs(dist - dist[0] - spacing * np.arange(len(dist)))))
        log.warning(
            "series %s: uneven slice spacing (%.3f–%.3f mm); slices placed %.3f mm apart, up to %.1f mm from "
            "where they were taken",
            first_path.parent,
            gaps.min(),
            gaps.max(),
            spacing,
            off,
        )
    return slice_vec


def _assemble_series(
    uid: str, members: list, *, read_pixels: bool, skipped: list[tuple[Path, str]] | None = None
) -> ImageSeries:
    first_path, first = members[0]
    skipped = skipped or []
    row_dir, col_dir = _orientation(first)
    normal = np.cross(row_dir, col_dir)
    rows, cols = int(first.Rows), int(first.Columns)
    # PixelSpacing is (row spacing = between rows, column spacing = between columns).
    dr, dc = (float(v) for v in first.PixelSpacing)
    entries = []
    for path, ds in members:
        r, c = _orientation(ds)
        if not (np.allclose(r, row_dir, atol=1e-4) and np.allclose(c, col_dir, atol=1e-4)):
            raise InputDataError("slices of one series have different ImageOrientationPatient", path=path)
        if (int(ds.Rows), int(ds.Columns)) != (rows, cols):
            raise InputDataError("slices of one series have different matrix sizes", path=path)
        pos = np.asarray([float(v) for v in ds.ImagePositionPatient], dtype=float)
        entries.append((float(pos @ normal), pos, path))
    entries.sort(key=lambda e: e[0])
    if len(entries) > 1:
        slice_vec = _slice_vector(entries, first_path, skipped)
    else:
        step = float(first.get("SpacingBetweenSlices", first.get("SliceThickness", 1.0)) or 1.0)
        slice_vec = normal * step
    affine = np.eye(4)
    affine[:3, 0] = row_dir * dc
    affine[:3, 1] = col_dir * dr
    affine[:3, 2] = slice_vec
    affine[:3, 3] = entries[0][1]
    pixels = None
    if read_pixels:
        pixels = np.empty((len(entries), rows, cols), dtype=np.float32)
        import pydicom

        for k, (_, _, path) in enumerate(entries):
            ds = pydicom.dcmread(path, force=True)
            try:
                arr = ds.pixel_array.astype(np.float32)
            except Exception as exc:
                raise InputDataError(f"cannot decode pixel data ({exc})", path=path) from exc
            slope = float(ds.get("RescaleSlope", 1.0) or 1.0)
            intercept = float(ds.get("RescaleIntercept", 0.0) or 0.0)
            pixels[k] = arr * slope + intercept
    return ImageSeries(
        affine=affine,
        shape=(len(entries), rows, cols),
        series_uid=uid,
        frame_of_reference_uid=str(first.get("FrameOfReferenceUID", "")),
        modality=str(first.get("Modality", "")),
        description=str(first.get("SeriesDescription", "")),
        files=[e[2] for e in entries],
        pixels=pixels,
    )


def read_series(folder: str | os.PathLike, *, read_pixels: bool = True, modality: str | None = "MR") -> ImageSeries:
    """Read the (largest) image series of *modality* under *folder*.

    Raises
    ------
    InputDataError
        When the folder holds no such series.
    """
    found = scan_dicom_folder(folder, read_pixels=read_pixels)
    candidates = [s for s in found.series if modality is None or s.modality == modality]
    if not candidates:
        kinds = sorted({s.modality for s in found.series})
        raise InputDataError(
            f"no {modality or 'image'} DICOM series found" + (f" (found {', '.join(kinds)})" if kinds else ""),
            path=folder,
        )
    if len(candidates) > 1:
        log.warning(
            "%s holds %d %s series; using the largest (%s)",
            folder,
            len(candidates),
            modality,
            candidates[0].description,
        )
    return candidates[0]
