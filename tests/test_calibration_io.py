import json

import numpy as np
import pytest

from ralpmr.errors import InputDataError
from ralpmr.io.calibration import (CameraIntrinsics, StereoCalibration, load_calibration, read_ros_camera_info,
                                   save_calibration, write_ros_camera_info)
from ralpmr.transforms import rotation_from_euler_deg


def make_calib():
    K = np.array([[1100.0, 0, 640.5], [0, 1098.0, 511.0], [0, 0, 1]])
    K2 = np.array([[1105.0, 0, 630.0], [0, 1103.0, 515.0], [0, 0, 1]])
    R = rotation_from_euler_deg(0.2, -1.5, 0.1)
    return StereoCalibration((1280, 1024), CameraIntrinsics(K, [-0.15, 0.05, 1e-4, -2e-4, 0.0]),
                             CameraIntrinsics(K2, [-0.14, 0.04, 0.0, 1e-4, 0.0]), R, [-5.0, 0.05, 0.1], 0.21)


def test_json_round_trip(tmp_path):
    c = make_calib()
    save_calibration(tmp_path / "calibration.json", c)
    d = json.loads((tmp_path / "calibration.json").read_text())
    assert set(d) >= {"image_size", "left", "right", "R", "T", "rms_px"}
    assert d["image_size"] == [1280, 1024]
    back = load_calibration(tmp_path / "calibration.json")
    np.testing.assert_allclose(back.left.K, c.left.K)
    np.testing.assert_allclose(back.R, c.R)
    np.testing.assert_allclose(back.T, c.T)
    assert back.rms_px == pytest.approx(0.21)
    assert back.baseline_mm == pytest.approx(np.linalg.norm(c.T))


def test_ros_camera_info_round_trip(tmp_path):
    c = make_calib()
    left, right = write_ros_camera_info(tmp_path, c)
    text = left.read_text()
    assert "camera_matrix" in text and "projection_matrix" in text and "plumb_bob" in text
    back = read_ros_camera_info(left, right)
    np.testing.assert_allclose(back.left.K, c.left.K, atol=1e-6)
    np.testing.assert_allclose(back.right.dist, c.right.dist, atol=1e-9)
    np.testing.assert_allclose(back.R, c.R, atol=1e-7)
    np.testing.assert_allclose(back.T, c.T, atol=1e-6)
    # the folder form and the left.yaml form read the same
    np.testing.assert_allclose(load_calibration(tmp_path).T, c.T, atol=1e-6)
    np.testing.assert_allclose(load_calibration(left).T, c.T, atol=1e-6)


@pytest.mark.parametrize("content, words", [
    ("{not json", "JSON"),
    ('{"image_size": [1280, 1024]}', "missing key"),
    ('[1, 2]', "object"),
])
def test_bad_calibration_names_file(tmp_path, content, words):
    p = tmp_path / "calibration.json"
    p.write_text(content)
    with pytest.raises(InputDataError) as e:
        load_calibration(p)
    assert str(p) in str(e.value) and words in str(e.value)


def test_broken_ros_yaml_is_one_line_naming_file_and_line(tmp_path):
    (tmp_path / "left.yaml").write_text("image_width: 640\nimage_height: [\n")
    (tmp_path / "right.yaml").write_text("image_width: 640\n")
    with pytest.raises(InputDataError) as e:
        load_calibration(tmp_path)
    message = str(e.value)
    assert message.startswith(str(tmp_path / "left.yaml")) and "line 3" in message and "\n" not in message


def test_not_a_rotation(tmp_path):
    d = make_calib().to_dict()
    d["R"] = [[2, 0, 0], [0, 1, 0], [0, 0, 1]]
    (tmp_path / "c.json").write_text(json.dumps(d))
    with pytest.raises(InputDataError, match="rotation"):
        load_calibration(tmp_path / "c.json")


def test_missing_file():
    with pytest.raises(InputDataError, match="not found"):
        load_calibration("/nonexistent/calibration.json")


def test_scaled_to_halves_focal_length():
    c = make_calib().scaled_to((640, 512))
    assert c.left.K[0, 0] == pytest.approx(550.0)
    assert c.image_size == (640, 512)
