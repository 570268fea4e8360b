"""Loader and validation of the ds28 recording (real data) and of broken copies (synthetic)."""

import numpy as np
import pytest

from conftest import shared
from ralpmr.errors import InputDataError
from ralpmr.tooltips.data import load_recording, samples


@pytest.fixture(scope="module")
def rec():
    return load_recording(shared("davinci-ar-ds28"))


def test_real_recording_shape_units_and_missing_labels(rec):
    assert rec.n_frames == 1798
    assert rec.tool_xyz_mm.shape == (1798, 2, 3) and rec.pixels.shape == (1798, 2, 2, 2)
    # PROVENANCE: PSM tip spans ~13 cm, ECM z moves ~5 cm -> mm after conversion
    assert 100 < np.ptp(rec.tool_xyz_mm[:, 0, 0]) < 160
    assert 40 < np.ptp(rec.camera_xyz_mm[:, 2]) < 60
    assert rec.missing_counts() == {"psm1": {"left": 42, "right": 228}, "psm2": {"left": 3, "right": 0}}
    assert np.isclose(rec.time_s[10], 1.0)
    s = samples(rec)
    assert len(s) + s.n_skipped == 2 * 1798
    assert np.isfinite(s.pixels).all()
    # first frame's labels as in 28_psm1_y.csv / 28_psm2_y.csv
    assert rec.pixels[0, 0].tolist() == [[379, 262], [433, 278]]
    assert rec.pixels[0, 1].tolist() == [[276, 245], [326, 259]]


def write_folder(tmp_path, kin_rows, left_rows=None, right_rows=None):
    (tmp_path / "dataset28.csv").write_text("\n".join(kin_rows) + "\n")
    left_rows = left_rows if left_rows is not None else [f"{10 + i},/x/Left/img{10 + i}.png,100,100,200,200" for i in range(len(kin_rows))]
    right_rows = right_rows if right_rows is not None else [f"{50 + i},/x/Right/img{50 + i}.png,90,100,190,-1" if i == 0 else f"{50 + i},/x/Right/img{50 + i}.png,90,100,-1,-1" for i in range(len(kin_rows))]
    (tmp_path / "tool_img_pos_left.csv").write_text("\r\n".join(left_rows) + "\r\n")
    (tmp_path / "tool_img_pos_right.csv").write_text("\r\n".join(right_rows) + "\r\n")
    return tmp_path


def kin_row(i, bad=None):
    vals = [f"{0.01 * (i + 1):.4f}"] * 9
    if bad is not None:
        vals[bad] = "oops"
    return ",".join(vals) + f",/x/Left/img{10 + i}.png,/x/Right/img{50 + i}.png"


def test_synthetic_folder_loads_and_skips_unlabelled(tmp_path):
    rec = load_recording(write_folder(tmp_path, [kin_row(i) for i in range(3)]))
    assert rec.n_frames == 3
    s = samples(rec)
    assert s.n_skipped == 3  # red tip undetected in the right image of every frame
    assert len(s) == 3 and np.allclose(s.tool_xyz[0], 10.0)


def test_non_numeric_value_names_file_row_and_column(tmp_path):
    folder = write_folder(tmp_path, [kin_row(0), kin_row(1, bad=4)])
    with pytest.raises(InputDataError, match=r"dataset28\.csv: row 2, column 5 \(psm2_y\)"):
        load_recording(folder)


def test_missing_columns_are_named(tmp_path):
    folder = write_folder(tmp_path, [kin_row(0), "0.1,0.2,0.3"])
    with pytest.raises(InputDataError, match=r"row 2: 3 columns, expected 11 \(missing column\(s\) psm2_x"):
        load_recording(folder)


def test_detection_for_unknown_frame(tmp_path):
    folder = write_folder(tmp_path, [kin_row(0)], left_rows=["999,/x/Left/img999.png,1,1,2,2"])
    with pytest.raises(InputDataError, match=r"tool_img_pos_left\.csv: row 1, column 1 \(frame\): frame 999"):
        load_recording(folder)


def test_missing_file(tmp_path):
    with pytest.raises(InputDataError, match="dataset28.csv: file not found"):
        load_recording(tmp_path)
