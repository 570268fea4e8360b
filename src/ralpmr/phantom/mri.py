"""Synthetic axial T2-weighted MR series and RTSTRUCT of the phantom, as real DICOM.

Geometry: axial slices (``ImageOrientationPatient = [1, 0, 0, 0, 1, 0]``: image rows run
along +x (patient left), columns down +y (posterior)), 0.5 mm pixels, 3 mm slices with
no gap.  Voxel ``(row i, column j)`` of slice ``k`` is centred at
``ImagePositionPatient_k + j * PixelSpacing[1] * [1, 0, 0] + i * PixelSpacing[0] * [0, 1, 0]``.

Intensities are T2-like (urine and seminal fluid bright, peripheral zone brighter than
the transition zone, tumour dark, rectal gas black), with through-slab partial volume
(each slice averages three planes across its 3 mm), in-plane partial volume at organ
boundaries, a little blur and Rician noise.  The RTSTRUCT contours are the exact cross
sections of the organ meshes with each slice's centre plane (every contour point lies
on a mesh edge), so they sit on the true surfaces.
"""

from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .anatomy import ORGAN_ORDER, Anatomy
from .shapes import StarShape, TriMesh, slice_mesh

#: organ key → RTSTRUCT ROI name (the names a hospital export typically uses).
ROI_NAMES = {
    "prostate": "Prostate",
    "bladder": "Bladder",
    "rectum": "Rectum",
    "seminal_vesicles": "SeminalVesicles",
    "urethra": "Urethra",
    "nvb_left": "NVB_L",
    "nvb_right": "NVB_R",
    "tumor_1": "Lesion1",
}
ROI_COLORS = {
    "prostate": (242, 191, 77),
    "bladder": (242, 230, 102),
    "rectum": (166, 102, 77),
    "seminal_vesicles": (140, 217, 115),
    "urethra": (242, 242, 242),
    "nvb_left": (51, 115, 255),
    "nvb_right": (51, 191, 255),
    "tumor_1": (255, 0, 26),
}
#: T2-like signal (arbitrary units, 12-bit range).
SIGNAL = {
    "background": 520.0,
    "rectum": 300.0,
    "rectum_lumen": 60.0,
    "bladder": 1150.0,
    "bladder_wall": 420.0,
    "seminal_vesicles": 950.0,
    "prostate_tz": 470.0,
    "prostate_pz": 780.0,
    "capsule": 330.0,
    "nvb_left": 380.0,
    "nvb_right": 380.0,
    "urethra": 640.0,
    "tumor_1": 250.0,
}

MR_IMAGE_STORAGE = "1.2.840.10008.5.1.4.1.1.4"
RT_STRUCTURE_SET_STORAGE = "1.2.840.10008.5.1.4.1.1.481.3"
DETACHED_STUDY_MANAGEMENT = (
    "1.2.840.10008.3.1.2.3.1"  # Detached Study Management, as RT objects conventionally reference
)


@dataclass
class SeriesGeometry:
    """Axial grid: ``origin`` = centre of voxel (row 0, col 0) of slice 0 (LPS mm)."""

    origin: np.ndarray
    pixel_spacing: float
    slice_spacing: float
    rows: int
    cols: int
    slices: int

    def slice_z(self, k) -> np.ndarray:
        return self.origin[2] + np.asarray(k, float) * self.slice_spacing

    def to_dict(self) -> dict:
        return {
            "origin_lps": self.origin.tolist(),
            "pixel_spacing_mm": self.pixel_spacing,
            "slice_spacing_mm": self.slice_spacing,
            "rows": self.rows,
            "cols": self.cols,
            "slices": self.slices,
            "image_orientation_patient": [1, 0, 0, 0, 1, 0],
        }


def series_geometry(
    meshes: dict[str, TriMesh], pixel_spacing=0.5, slice_spacing=3.0, matrix=320, margin=8.0
) -> SeriesGeometry:
    """A grid covering every organ with *margin* mm to spare."""
    lo = np.min([m.vertices.min(0) for m in meshes.values()], axis=0) - margin
    hi = np.max([m.vertices.max(0) for m in meshes.values()], axis=0) + margin
    centre = 0.5 * (lo + hi)
    fov = pixel_spacing * matrix
    if np.any(hi[:2] - lo[:2] > fov):
        matrix = int(np.ceil((hi[:2] - lo[:2]).max() / pixel_spacing / 16.0)) * 16
        fov = pixel_spacing * matrix
    n_slices = int(np.ceil((hi[2] - lo[2]) / slice_spacing)) + 1
    origin = np.array(
        [
            centre[0] - fov / 2 + pixel_spacing / 2,
            centre[1] - fov / 2 + pixel_spacing / 2,
            centre[2] - (n_slices - 1) * slice_spacing / 2,
        ]
    )
    # Round the grid to 0.01 mm so DICOM's decimal strings represent it exactly.
    return SeriesGeometry(np.round(origin, 2), pixel_spacing, slice_spacing, matrix, matrix, n_slices)


def _occupancy(f: np.ndarray, pixel: float) -> np.ndarray:
    """Fraction of a voxel inside, from an implicit that is ~ a signed distance near the surface."""
    return np.clip(0.5 - f / pixel, 0.0, 1.0)


def _coarse_index(n: int) -> np.ndarray:
    """Every other index of ``range(n)``, always including the last."""
    return np.unique(np.r_[np.arange(0, n, 2), n - 1])


def _upsample(a: np.ndarray, coarse: np.ndarray, n: int, axis: int) -> np.ndarray:
    """Linear interpolation along *axis* from samples at indices *coarse* to ``range(n)``."""
    if len(coarse) == 1:
        return np.repeat(a, n, axis=axis)
    t = np.arange(n)
    j = np.clip(np.searchsorted(coarse, t, side="right") - 1, 0, len(coarse) - 2)
    w = (t - coarse[j]) / (coarse[j + 1] - coarse[j])
    shape = [1] * a.ndim
    shape[axis] = n
    w = w.reshape(shape)
    return np.take(a, j, axis=axis) * (1 - w) + np.take(a, j + 1, axis=axis) * w


def synthesize_volume(anatomy: Anatomy, geom: SeriesGeometry, rng: np.random.Generator) -> np.ndarray:
    """The T2-like volume, shape (slices, rows, cols), float32 signal."""
    from scipy.ndimage import gaussian_filter

    ps = geom.pixel_spacing
    sub = np.array([-1.0, 0.0, 1.0])  # three planes across each 3 mm slab → through-plane partial volume
    xs = geom.origin[0] + np.arange(geom.cols) * ps
    ys = geom.origin[1] + np.arange(geom.rows) * ps
    zs = (geom.slice_z(np.arange(geom.slices))[:, None] + sub[None, :] * geom.slice_spacing / 3.0).ravel()
    # Smooth background texture (fat and muscle), one field per slice, shared by its sub-planes.
    import cv2

    coarse = gaussian_filter(
        rng.standard_normal((geom.slices, geom.rows // 6, geom.cols // 6)).astype(np.float32), (0.7, 2.0, 2.0)
    )
    coarse /= coarse.std() + 1e-6
    bg = np.stack([cv2.resize(c, (geom.cols, geom.rows), interpolation=cv2.INTER_CUBIC) for c in coarse])
    vol = np.repeat(SIGNAL["background"] * (1.0 + 0.10 * bg), len(sub), axis=0).astype(np.float32)

    prostate: StarShape = anatomy.organs["prostate"]
    for name in ORGAN_ORDER:
        solid = anatomy.organs[name]
        lo, hi = solid.bounds(margin=1.5)
        ix = np.nonzero((xs >= lo[0]) & (xs <= hi[0]))[0]
        iy = np.nonzero((ys >= lo[1]) & (ys <= hi[1]))[0]
        iz = np.nonzero((zs >= lo[2]) & (zs <= hi[2]))[0]
        if not (len(ix) and len(iy) and len(iz)):
            continue
        # The implicits are smooth (~ signed distances), so evaluate them on every other
        # pixel and interpolate linearly: errors ~0.01 mm, a quarter of the work.
        cy, cx = _coarse_index(len(iy)), _coarse_index(len(ix))
        Z, Yb, Xb = np.meshgrid(zs[iz], ys[iy][cy], xs[ix][cx], indexing="ij")
        fc = solid.implicit(np.stack([Xb.ravel(), Yb.ravel(), Z.ravel()], 1)).reshape(Z.shape)
        f = _upsample(_upsample(fc, cx, len(ix), axis=2), cy, len(iy), axis=1).ravel()
        Z, Yb, Xb = np.meshgrid(zs[iz], ys[iy], xs[ix], indexing="ij")
        pts = np.stack([Xb.ravel(), Yb.ravel(), Z.ravel()], 1)
        occ = _occupancy(f, ps)
        inside = -f
        if name == "prostate":
            local = (pts - prostate.center) @ prostate.rotation
            pz = np.clip((5.0 - inside) / 2.0, 0, 1) * np.clip((local[:, 1] + 4.0) / 4.0, 0, 1)
            sig = SIGNAL["prostate_tz"] * (1 - pz) + SIGNAL["prostate_pz"] * pz
            cap = np.clip(1.0 - inside / 0.8, 0, 1)
            sig = sig * (1 - cap) + SIGNAL["capsule"] * cap
        elif name == "bladder":
            wall = np.clip(1.0 - (inside - 1.5) / 1.0, 0, 1)
            sig = SIGNAL["bladder"] * (1 - wall) + SIGNAL["bladder_wall"] * wall
        elif name == "rectum":
            lumen = np.clip((inside - 3.0) / 1.0, 0, 1)
            sig = SIGNAL["rectum"] * (1 - lumen) + SIGNAL["rectum_lumen"] * lumen
        else:
            sig = np.full(len(pts), SIGNAL[name])
        block = vol[np.ix_(iz, iy, ix)]
        occ = occ.reshape(block.shape).astype(np.float32)
        vol[np.ix_(iz, iy, ix)] = block * (1 - occ) + sig.reshape(block.shape).astype(np.float32) * occ

    vol = vol.reshape(geom.slices, len(sub), geom.rows, geom.cols).mean(axis=1)
    vol = gaussian_filter(vol, sigma=(0, 0.7, 0.7))
    sigma = 18.0
    n1 = rng.standard_normal(vol.shape, dtype=np.float32) * sigma
    n2 = rng.standard_normal(vol.shape, dtype=np.float32) * sigma
    return np.sqrt((vol + n1) ** 2 + n2**2)  # Rician magnitude noise


def _uid(seed: int, *parts) -> str:
    from pydicom.uid import generate_uid

    return generate_uid(entropy_srcs=["ralpmr-phantom", str(seed), *map(str, parts)])


def _ds(v: float) -> str:
    s = f"{v:.4f}".rstrip("0").rstrip(".")
    return "0" if s in ("-0", "") else s


CONTOUR_DATA = 0x30060050


def _raw_ds(tag: int, values: np.ndarray):
    """A DS element built directly as bytes (pydicom's per-value validation is slow for big contours)."""
    from pydicom.dataelem import RawDataElement
    from pydicom.tag import Tag

    text = "\\".join(_ds(v) for v in values).encode("ascii")
    if len(text) % 2:
        text += b" "
    return RawDataElement(Tag(tag), "DS", len(text), text, 0, False, True)


def _file_meta(sop_class: str, sop_instance: str):
    from pydicom.dataset import FileMetaDataset
    from pydicom.uid import PYDICOM_IMPLEMENTATION_UID, UID, ExplicitVRLittleEndian

    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = UID(sop_class)
    meta.MediaStorageSOPInstanceUID = UID(sop_instance)
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    meta.ImplementationClassUID = PYDICOM_IMPLEMENTATION_UID
    return meta


def _patient_study(ds, seed: int, uids: dict, when: _dt.datetime) -> None:
    ds.PatientName = f"PHANTOM^SEED{seed}"
    ds.PatientID = f"PHANTOM-SEED{seed}"
    ds.PatientBirthDate = "19600101"
    ds.PatientSex = "M"
    ds.StudyInstanceUID = uids["study"]
    ds.StudyID = "1"
    ds.StudyDate = when.strftime("%Y%m%d")
    ds.StudyTime = when.strftime("%H%M%S")
    ds.AccessionNumber = f"PH{seed:06d}"
    ds.ReferringPhysicianName = ""
    ds.StudyDescription = "ralpmr digital phantom: prostate MRI"
    ds.FrameOfReferenceUID = uids["frame"]
    ds.PositionReferenceIndicator = ""
    ds.Manufacturer = "ralpmr phantom"
    ds.InstitutionName = "ralpmr"


def write_mr_series(folder: Path, volume: np.ndarray, geom: SeriesGeometry, seed: int, uids: dict) -> list[str]:
    """Write one MR Image Storage file per slice; returns the SOPInstanceUIDs (slice order)."""
    from pydicom.dataset import Dataset

    folder.mkdir(parents=True, exist_ok=True)
    when = _dt.datetime(2024, 1, 1, 9, 0, 0) + _dt.timedelta(days=int(seed) % 365)
    data = np.clip(np.round(volume), 0, 4095).astype(np.uint16)
    sops = []
    for k in range(geom.slices):
        sop = _uid(seed, "mr", k)
        ds = Dataset()
        ds.file_meta = _file_meta(MR_IMAGE_STORAGE, sop)
        ds.SOPClassUID = MR_IMAGE_STORAGE
        ds.SOPInstanceUID = sop
        ds.SpecificCharacterSet = "ISO_IR 100"
        ds.ImageType = ["ORIGINAL", "PRIMARY", "M", "ND"]
        _patient_study(ds, seed, uids, when)
        ds.Modality = "MR"
        ds.SeriesInstanceUID = uids["series"]
        ds.SeriesNumber = 3
        ds.SeriesDescription = "T2 TSE AX (phantom)"
        ds.SeriesDate = ds.StudyDate
        ds.SeriesTime = ds.StudyTime
        ds.BodyPartExamined = "PROSTATE"
        ds.PatientPosition = "HFS"
        ds.ScanningSequence = "SE"
        ds.SequenceVariant = "SK"
        ds.ScanOptions = ""
        ds.MRAcquisitionType = "2D"
        ds.RepetitionTime = "4000"
        ds.EchoTime = "100"
        ds.MagneticFieldStrength = "3"
        ds.InstanceNumber = k + 1
        ds.AcquisitionNumber = 1
        z = float(geom.slice_z(k))
        ds.ImagePositionPatient = [_ds(geom.origin[0]), _ds(geom.origin[1]), _ds(z)]
        ds.ImageOrientationPatient = ["1", "0", "0", "0", "1", "0"]
        ds.SliceLocation = _ds(z)
        ds.SliceThickness = _ds(geom.slice_spacing)
        ds.SpacingBetweenSlices = _ds(geom.slice_spacing)
        ds.PixelSpacing = [_ds(geom.pixel_spacing), _ds(geom.pixel_spacing)]
        ds.SamplesPerPixel = 1
        ds.PhotometricInterpretation = "MONOCHROME2"
        ds.Rows, ds.Columns = geom.rows, geom.cols
        ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 12, 11, 0
        ds.WindowCenter, ds.WindowWidth = "600", "1200"
        ds.PixelData = data[k].tobytes()
        ds.save_as(folder / f"MR{k + 1:04d}.dcm", enforce_file_format=True)
        sops.append(sop)
    return sops


def _image_item(mr_sops: list[str], k: int):
    from pydicom.dataset import Dataset

    it = Dataset()
    it.ReferencedSOPClassUID = MR_IMAGE_STORAGE
    it.ReferencedSOPInstanceUID = mr_sops[k]
    return it


def _referenced_frame(geom: SeriesGeometry, mr_sops: list[str], uids: dict):
    """ReferencedFrameOfReferenceSequence: frame -> study -> MR series -> every slice."""
    from pydicom.dataset import Dataset
    from pydicom.sequence import Sequence

    series_ref = Dataset()
    series_ref.SeriesInstanceUID = uids["series"]
    series_ref.ContourImageSequence = Sequence([_image_item(mr_sops, k) for k in range(geom.slices)])
    study_ref = Dataset()
    study_ref.ReferencedSOPClassUID = DETACHED_STUDY_MANAGEMENT
    study_ref.ReferencedSOPInstanceUID = uids["study"]
    study_ref.RTReferencedSeriesSequence = Sequence([series_ref])
    frame_ref = Dataset()
    frame_ref.FrameOfReferenceUID = uids["frame"]
    frame_ref.RTReferencedStudySequence = Sequence([study_ref])
    return Sequence([frame_ref])


def _roi_datasets(
    number: int, organ: str, roi_name: str, mesh: TriMesh, geom: SeriesGeometry, mr_sops: list[str], uids: dict
) -> tuple:
    """The StructureSetROI, ROIContour and RTROIObservations items of one organ."""
    from pydicom.dataset import Dataset
    from pydicom.sequence import Sequence

    roi = Dataset()
    roi.ROINumber = number
    roi.ReferencedFrameOfReferenceUID = uids["frame"]
    roi.ROIName = roi_name
    roi.ROIGenerationAlgorithm = "MANUAL"
    items: list = []
    for k in range(geom.slices):
        z = float(geom.slice_z(k))
        for loop in slice_mesh(mesh, z):
            c = Dataset()
            c.ContourImageSequence = Sequence([_image_item(mr_sops, k)])
            c.ContourGeometricType = "CLOSED_PLANAR"
            c.NumberOfContourPoints = len(loop)
            c.ContourNumber = len(items) + 1
            c[CONTOUR_DATA] = _raw_ds(CONTOUR_DATA, loop.ravel())
            items.append(c)
    rc = Dataset()
    rc.ReferencedROINumber = number
    rc.ROIDisplayColor = list(ROI_COLORS[organ])
    rc.ContourSequence = Sequence(items)
    obs = Dataset()
    obs.ObservationNumber = number
    obs.ReferencedROINumber = number
    obs.RTROIInterpretedType = "GTV" if organ.startswith("tumor") else "ORGAN"
    obs.ROIInterpreter = ""
    return roi, rc, obs, len(items)


def write_rtstruct(
    path: Path, meshes: dict[str, TriMesh], geom: SeriesGeometry, mr_sops: list[str], seed: int, uids: dict
) -> dict[str, int]:
    """Write the RTSTRUCT (one CLOSED_PLANAR contour per cross section per slice); returns contour counts."""
    from pydicom.dataset import Dataset
    from pydicom.sequence import Sequence

    when = _dt.datetime(2024, 1, 1, 9, 0, 0) + _dt.timedelta(days=int(seed) % 365)
    sop = _uid(seed, "rtstruct")
    ds = Dataset()
    ds.file_meta = _file_meta(RT_STRUCTURE_SET_STORAGE, sop)
    ds.SOPClassUID = RT_STRUCTURE_SET_STORAGE
    ds.SOPInstanceUID = sop
    ds.SpecificCharacterSet = "ISO_IR 100"
    _patient_study(ds, seed, uids, when)
    del ds.FrameOfReferenceUID, ds.PositionReferenceIndicator  # not in the RT Structure Set IOD
    ds.Modality = "RTSTRUCT"
    ds.SeriesInstanceUID = uids["rt_series"]
    ds.SeriesNumber = 100
    ds.SeriesDescription = "Contours (phantom truth)"
    ds.StructureSetLabel = "PHANTOM"
    ds.StructureSetName = "ralpmr phantom"
    ds.StructureSetDate = ds.StudyDate
    ds.StructureSetTime = ds.StudyTime
    ds.InstanceNumber = 1
    ds.ReferencedFrameOfReferenceSequence = _referenced_frame(geom, mr_sops, uids)

    rois, contours, observations = [], [], []
    counts = {}
    for number, (organ, roi_name) in enumerate(ROI_NAMES.items(), start=1):
        if organ not in meshes:
            continue
        roi, rc, obs, counts[organ] = _roi_datasets(number, organ, roi_name, meshes[organ], geom, mr_sops, uids)
        rois.append(roi)
        contours.append(rc)
        observations.append(obs)
    ds.StructureSetROISequence = Sequence(rois)
    ds.ROIContourSequence = Sequence(contours)
    ds.RTROIObservationsSequence = Sequence(observations)
    ds.ApprovalStatus = "UNAPPROVED"
    path.parent.mkdir(parents=True, exist_ok=True)
    ds.save_as(path, enforce_file_format=True)
    return counts


def write_mri(folder: Path, anatomy: Anatomy, meshes: dict[str, TriMesh], seed: int, rng: np.random.Generator) -> dict:
    """Write ``folder/MR*.dcm`` and ``folder/rtstruct.dcm``; returns the series geometry and UIDs."""
    organ_meshes = {k: v for k, v in meshes.items() if k in ROI_NAMES}
    geom = series_geometry(organ_meshes)
    uids = {k: _uid(seed, k) for k in ("study", "series", "rt_series", "frame")}
    volume = synthesize_volume(anatomy, geom, rng)
    sops = write_mr_series(folder, volume, geom, seed, uids)
    counts = write_rtstruct(folder / "rtstruct.dcm", organ_meshes, geom, sops, seed, uids)
    return {"geometry": geom.to_dict(), "uids": uids, "contours": counts}
