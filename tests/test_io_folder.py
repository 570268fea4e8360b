"""Listing input folders: linked folders are followed (once), hidden files left out."""

from __future__ import annotations

import os

import pytest
from conftest import shared

from ralpmr.case import open_case
from ralpmr.errors import InputDataError
from ralpmr.io.dicom import scan_dicom_folder
from ralpmr.io.folder import files_under
from ralpmr.pipeline.structures import read_structures


def test_files_under_follows_a_linked_folder_once_and_skips_hidden_files(tmp_path):
    data = tmp_path / "data" / "series"
    data.mkdir(parents=True)
    (data / "a.dcm").write_bytes(b"a")
    (data / ".hidden").write_bytes(b"h")
    (data / "loop").symlink_to(data, target_is_directory=True)  # a link loop must end
    root = tmp_path / "mri"
    (root / ".git").mkdir(parents=True)
    (root / ".git" / "x").write_bytes(b"x")
    (root / "b.dcm").write_bytes(b"b")
    (root / "t2").symlink_to(data, target_is_directory=True)
    assert [p.relative_to(root).as_posix() for p in files_under(root)] == ["b.dcm", "t2/a.dcm"]
    listed = {p.relative_to(root).as_posix() for p in files_under(root, hidden=True)}
    assert listed == {"b.dcm", "t2/a.dcm", "t2/.hidden", ".git/x"}
    assert files_under(tmp_path / "absent") == []


def test_a_real_series_linked_into_mri_is_found(tmp_path):
    """A user links the PROSTATEx series in place (``mri/t2 -> …/t2_tse_tra``) instead of copying it.

    Before: "case has no MRI: expected DICOM files …" (``rglob`` does not enter a linked folder).
    """
    series = shared("prostatex-0000-t2w-dicom") / "t2_tse_tra"
    (tmp_path / "case" / "mri").mkdir(parents=True)
    os.symlink(series, tmp_path / "case" / "mri" / "t2", target_is_directory=True)
    found = scan_dicom_folder(tmp_path / "case" / "mri", read_pixels=False)
    assert len(found.series) == 1 and found.series[0].shape[0] == 19
    # the series has no contours: the error says so and what to supply
    with pytest.raises(InputDataError, match="found 1 image series but no RTSTRUCT .* labels.nii") as err:
        read_structures(open_case(tmp_path / "case"))
    assert "add the expert contours (at least the prostate) as an RTSTRUCT" in str(err.value)
