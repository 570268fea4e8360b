"""MR series reading: geometric slice order, oblique affines, skipped files, the real PROSTATEx series."""

from __future__ import annotations

import logging

import numpy as np
import pydicom
import pytest
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.uid import ExplicitVRLittleEndian, generate_uid

from conftest import shared
from ralpmr.errors import InputDataError
from ralpmr.io.dicom import read_series, scan_dicom_folder

MR_STORAGE = "1.2.840.10008.5.1.4.1.1.4"


def write_slice(path, position, row_dir, col_dir, pixel_mm, values, *, series_uid, frame_uid, instance):
    ds = Dataset()
    ds.file_meta = FileMetaDataset()
    ds.file_meta.MediaStorageSOPClassUID = MR_STORAGE
    ds.file_meta.MediaStorageSOPInstanceUID = generate_uid()
    ds.file_meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds.SOPClassUID = MR_STORAGE
    ds.SOPInstanceUID = ds.file_meta.MediaStorageSOPInstanceUID
    ds.Modality = "MR"
    ds.SeriesInstanceUID = series_uid
    ds.FrameOfReferenceUID = frame_uid
    ds.InstanceNumber = instance
    ds.ImagePositionPatient = [float(v) for v in position]
    ds.ImageOrientationPatient = [float(v) for v in list(row_dir) + list(col_dir)]
    ds.PixelSpacing = [pixel_mm[0], pixel_mm[1]]
    ds.Rows, ds.Columns = values.shape
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.BitsAllocated = ds.BitsStored = 16
    ds.HighBit = 15
    ds.PixelRepresentation = 0
    ds.RescaleSlope, ds.RescaleIntercept = 2, -10
    ds.PixelData = values.astype(np.uint16).tobytes()
    ds.save_as(path, enforce_file_format=True)


def oblique_series(folder, n=6, tilt_deg=20.0, spacing=3.0):
    """An oblique series whose file names and InstanceNumbers run against the geometry."""
    folder.mkdir(parents=True, exist_ok=True)
    t = np.radians(tilt_deg)
    row_dir = np.array([1.0, 0.0, 0.0])
    col_dir = np.array([0.0, np.cos(t), -np.sin(t)])
    normal = np.cross(row_dir, col_dir)
    origin = np.array([-10.0, -20.0, 30.0])
    series, frame = generate_uid(), generate_uid()
    order = np.random.default_rng(1).permutation(n)
    for k in range(n):
        values = np.full((8, 10), 100 + k, dtype=np.uint16)
        write_slice(folder / f"img{order[k]:02d}.dcm", origin + k * spacing * normal, row_dir, col_dir, (0.7, 0.5), values,
                    series_uid=series, frame_uid=frame, instance=int(n - order[k]))
    return origin, row_dir, col_dir, normal, frame


def test_slices_are_ordered_by_geometry_and_oblique_affine_kept(tmp_path):
    origin, row_dir, col_dir, normal, frame = oblique_series(tmp_path / "mr")
    s = read_series(tmp_path / "mr")
    assert s.shape == (6, 8, 10)
    assert s.frame_of_reference_uid == frame
    # stored value 100 + k, rescaled ×2 − 10: slice k of the geometric order
    assert np.allclose(s.pixels[:, 0, 0], 2 * (100 + np.arange(6)) - 10)
    assert np.allclose(s.spacing, (0.5, 0.7, 3.0))
    assert np.allclose(s.slice_normal, normal)
    # voxel (column 3, row 2, slice 4) → LPS
    expect = origin + 3 * 0.5 * row_dir + 2 * 0.7 * col_dir + 4 * 3.0 * normal
    assert np.allclose(s.index_to_lps([3, 2, 4]), expect)
    assert np.allclose(s.lps_to_index(expect), [3, 2, 4])


def test_unreadable_and_non_image_files_are_skipped_with_a_warning(tmp_path, caplog):
    oblique_series(tmp_path / "mr", n=3)
    (tmp_path / "mr" / "notes.bin").write_bytes(b"\x00\x01 definitely not DICOM")
    (tmp_path / "mr" / "truncated.dcm").write_bytes(b"\x00" * 128 + b"DICM" + b"\x02\x00")
    sr = Dataset()
    sr.file_meta = FileMetaDataset()
    sr.file_meta.MediaStorageSOPClassUID = "1.2.840.10008.5.1.4.1.1.88.11"
    sr.file_meta.MediaStorageSOPInstanceUID = generate_uid()
    sr.file_meta.TransferSyntaxUID = ExplicitVRLittleEndian
    sr.SOPClassUID = "1.2.840.10008.5.1.4.1.1.88.11"
    sr.SOPInstanceUID = sr.file_meta.MediaStorageSOPInstanceUID
    sr.Modality = "SR"
    sr.save_as(tmp_path / "mr" / "report.dcm", enforce_file_format=True)
    with caplog.at_level(logging.WARNING, logger="ralpmr"):
        found = scan_dicom_folder(tmp_path / "mr")
    assert len(found.series) == 1 and found.series[0].shape[0] == 3
    skipped = {p.name for p, _ in found.skipped}
    assert skipped == {"notes.bin", "truncated.dcm", "report.dcm"}
    for name in skipped:
        assert any(name in r.getMessage() for r in caplog.records)


def test_duplicate_slice_position_is_an_error(tmp_path):
    oblique_series(tmp_path / "mr", n=3)
    first = sorted((tmp_path / "mr").glob("*.dcm"))[0]
    ds = pydicom.dcmread(first)
    ds.SOPInstanceUID = generate_uid()
    ds.save_as(tmp_path / "mr" / "copy.dcm")
    with pytest.raises(InputDataError, match="share one position"):
        read_series(tmp_path / "mr")


def test_no_series_is_a_clear_error(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputDataError, match="no MR DICOM series"):
        read_series(tmp_path / "empty")


def test_real_prostatex_oblique_series():
    folder = shared("prostatex-0000-t2w-dicom")
    s = read_series(folder)
    assert s.shape == (19, 384, 384)
    assert np.allclose(s.spacing, (0.5, 0.5, 3.0), atol=1e-4)
    # ~18.5° tilt about x: the normal leans towards +y
    tilt = np.degrees(np.arccos(s.slice_normal @ [0, 0, 1.0]))
    assert 18.0 < tilt < 19.0
    positions = []
    for k, f in enumerate(s.files):
        ds = pydicom.dcmread(f, stop_before_pixels=True)
        ipp = np.array([float(v) for v in ds.ImagePositionPatient])
        assert np.allclose(s.index_to_lps([0, 0, k]), ipp, atol=1e-3)
        positions.append(ipp @ s.slice_normal)
    assert np.all(np.diff(positions) > 2.9)
    # stored 0..1118, 12 bits
    assert s.pixels.min() >= 0 and s.pixels.max() == pytest.approx(1118)


def test_a_real_slice_cut_before_its_header_is_named_not_skipped(tmp_path, caplog):
    """A copy of PROSTATEx whose 1-07.dcm kept only its first 100 bytes (inside the preamble: no DICOM to read).

    Before: the file was skipped as "not a DICOM file" and the series built across the gap, with the
    warning "using the median 3.000 mm" while the slices were placed 3.176 mm apart.
    """
    src = shared("prostatex-0000-t2w-dicom") / "t2_tse_tra"
    mri = tmp_path / "mri"
    mri.mkdir()
    for f in src.glob("*.dcm"):
        (mri / f.name).symlink_to(f)
    (mri / "1-07.dcm").unlink()
    (mri / "1-07.dcm").write_bytes((src / "1-07.dcm").read_bytes()[:100])
    with pytest.raises(InputDataError, match="1-07.dcm: a slice is missing between 1-08.dcm and 1-06.dcm"):
        scan_dicom_folder(mri, read_pixels=False)
    (mri / "1-07.dcm").unlink()  # the slice simply absent: built, with a warning that says how far off it is
    with caplog.at_level(logging.WARNING, logger="ralpmr"):
        (series,) = scan_dicom_folder(mri, read_pixels=False).series
    assert series.shape[0] == 18
    assert any("slices placed 3.176 mm apart, up to 1.9 mm from where they were taken" in r.getMessage()
               for r in caplog.records)
