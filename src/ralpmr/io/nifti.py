"""NIfTI label maps → per-slice organ contours in patient LPS mm.

NIfTI world coordinates are RAS (+x = Right,
+y = Anterior, +z = Superior); DICOM patient coordinates are LPS (+x = Left,
+y = Posterior, +z = Superior), so ``lps = diag(-1, -1, 1) @ ras``.  The label's own affine
(``sform`` if set, else ``qform``) is used, so oblique stacks come out right.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputDataError

RAS_TO_LPS = np.diag([-1.0, -1.0, 1.0, 1.0])


@dataclass
class LabelVolume:
    """An integer label map with its voxel → LPS affine.

    Attributes
    ----------
    labels
        Integer array indexed ``[i, j, k]`` as stored in the NIfTI file.
    affine
        4×4 voxel ``(i, j, k)`` → patient LPS mm.
    path
        Source file.
    """

    labels: np.ndarray
    affine: np.ndarray
    path: Path

    @property
    def spacing(self) -> tuple[float, float, float]:
        return tuple(float(np.linalg.norm(self.affine[:3, k])) for k in range(3))  # type: ignore[return-value]

    @property
    def slice_axis(self) -> int:
        """The array axis the label was drawn slice by slice along (the coarsest; ties → last)."""
        sp = np.asarray(self.spacing)
        return int(np.flatnonzero(sp >= sp.max() - 1e-6)[-1])

    def values(self) -> list[int]:
        """The non-zero label values present."""
        return [int(v) for v in np.unique(self.labels) if v != 0]


def read_label_volume(path: str | os.PathLike) -> LabelVolume:
    """Read a NIfTI (``.nii`` / ``.nii.gz``) label map.

    Raises
    ------
    InputDataError
        If the file is missing, unreadable, not 3-D, or not integer-valued.
    """
    path = Path(path)
    if not path.is_file():
        raise InputDataError("no such NIfTI file", path=path)
    import nibabel as nib

    try:
        img: Any = nib.load(str(path))  # a Nifti1Image; nibabel's stubs say FileBasedImage
        data = np.asanyarray(img.dataobj)
    except Exception as exc:
        raise InputDataError(f"not a readable NIfTI file ({exc})", path=path) from exc
    if data.ndim == 4 and data.shape[3] == 1:
        data = data[..., 0]
    if data.ndim != 3:
        raise InputDataError(f"label map must be 3-D, got shape {data.shape}", path=path)
    if data.dtype.kind == "f":
        if not np.allclose(data, np.round(data)):
            raise InputDataError("label map has non-integer values (is this an image rather than labels?)", path=path)
        data = np.round(data)
    affine = img.get_best_affine() if hasattr(img, "get_best_affine") else img.affine
    return LabelVolume(labels=data.astype(np.int32), affine=RAS_TO_LPS @ np.asarray(affine, float), path=path)


def image_beside(label_path: str | os.PathLike) -> Path | None:
    """The MR image NIfTI next to a label map (``image.nii[.gz]``, else the one non-label NIfTI), or None."""
    folder = Path(label_path).parent
    for name in ("image.nii.gz", "image.nii"):
        if (folder / name).is_file():
            return folder / name
    others = sorted(
        p
        for p in folder.glob("*.nii*")
        if p != Path(label_path) and not any(k in p.name.lower() for k in ("label", "mask", "seg"))
    )
    return others[0] if len(others) == 1 else None


def check_labels_match_image(labels: LabelVolume, image_path: str | os.PathLike) -> None:
    """The label map must lie on the image's voxel grid: same shape, same affine (within 1e-3 mm).

    Only the image's header is read.

    Raises
    ------
    InputDataError
        Naming the label file and both grids.
    """
    import nibabel as nib

    image_path = Path(image_path)
    try:
        img: Any = nib.load(str(image_path))
        shape = tuple(int(n) for n in img.shape[:3])
        affine = RAS_TO_LPS @ np.asarray(
            img.get_best_affine() if hasattr(img, "get_best_affine") else img.affine, float
        )
    except Exception as exc:
        raise InputDataError(f"not a readable NIfTI file ({exc})", path=image_path) from None
    lshape = tuple(int(n) for n in labels.labels.shape[:3])
    if lshape != shape:
        raise InputDataError(
            f"label map is {'x'.join(map(str, lshape))} voxels but the image {image_path.name} is "
            f"{'x'.join(map(str, shape))}: they must share one voxel grid",
            path=labels.path,
        )
    if np.abs(affine - labels.affine).max() > 1e-3:
        raise InputDataError(
            f"label map and image {image_path.name} have different voxel-to-patient affines "
            f"(differ by up to {np.abs(affine - labels.affine).max():.3g} mm)",
            path=labels.path,
        )


def mask_contours(mask: np.ndarray, affine: np.ndarray, slice_axis: int = 2, min_points: int = 4) -> list[np.ndarray]:
    """Closed in-plane contours of a binary volume, slice by slice, in world mm.

    Each slice's boundary is traced at the 0.5 iso-level (marching squares, so
    the contour runs half-way between inside and outside voxel centres).

    Parameters
    ----------
    mask
        Boolean volume indexed like *affine*'s voxel indices.
    affine
        4×4 voxel index → world (LPS) mm.
    slice_axis
        The array axis along which slices were drawn.
    min_points
        Contours with fewer points (single-voxel specks) are dropped.

    Returns
    -------
    list of (N_i, 3) arrays
        One per closed contour (the repeated closing point removed), ordered by slice.
    """
    from skimage.measure import find_contours

    mask = np.asarray(mask, dtype=bool)
    out = []
    other = [a for a in range(3) if a != slice_axis]
    for k in range(mask.shape[slice_axis]):
        sl = np.take(mask, k, axis=slice_axis)
        if not sl.any():
            continue
        padded = np.pad(sl.astype(np.float32), 1)  # closes contours touching the edge
        for c in find_contours(padded, 0.5):
            if np.allclose(c[0], c[-1]):
                c = c[:-1]
            if len(c) < min_points:
                continue
            idx = np.empty((len(c), 3))
            idx[:, other[0]] = c[:, 0] - 1.0
            idx[:, other[1]] = c[:, 1] - 1.0
            idx[:, slice_axis] = k
            out.append(idx @ affine[:3, :3].T + affine[:3, 3])
    return out


def label_contours(volume: LabelVolume, values) -> list[np.ndarray]:
    """Contours (LPS mm) of the union of label *values* (an int or a collection of ints)."""
    vals = [int(v) for v in np.atleast_1d(values)]
    return mask_contours(np.isin(volume.labels, vals), volume.affine, volume.slice_axis)


def parse_label_key(key: str) -> list[int]:
    """``"1"`` → [1]; ``"1+2"`` or ``"1,2"`` → [1, 2] (a ``roi_map`` key naming label values)."""
    parts = [p for p in str(key).replace(",", "+").split("+") if p.strip()]
    try:
        return [int(p) for p in parts]
    except ValueError:
        raise InputDataError(f'label map ROI \'{key}\' is not a label value (use e.g. "1" or "1+2")') from None
