import numpy as np
import pytest

from ralpmr.transforms import (R_LPS_TO_CAMERA_PRIOR, apply_transform, invert_transform, make_transform,
                               rotation_angle_deg, rotation_from_euler_deg, transform_from_list, transform_to_list)


def test_prior_is_a_rotation_with_the_documented_axes():
    R = R_LPS_TO_CAMERA_PRIOR
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R @ R.T, np.eye(3))
    # posterior (+P) is forward (+z); superior (+S) is image down (+y)
    np.testing.assert_allclose(R @ [0, 1, 0], [0, 0, 1])
    np.testing.assert_allclose(R @ [0, 0, 1], [0, 1, 0])


def test_inverse_rigid_and_similarity():
    rng = np.random.default_rng(1)
    p = rng.normal(size=(10, 3))
    for s in (1.0, 1.7):
        T = make_transform(rotation_from_euler_deg(10, -20, 30), [1, 2, 3], scale=s)
        np.testing.assert_allclose(apply_transform(invert_transform(T), apply_transform(T, p)), p, atol=1e-12)


def test_angles_and_lists():
    R = rotation_from_euler_deg(0, 0, 25)
    assert rotation_angle_deg(R) == pytest.approx(25)
    assert rotation_angle_deg(R, R) == pytest.approx(0, abs=1e-6)
    T = make_transform(R, [1, 2, 3])
    np.testing.assert_allclose(transform_from_list(transform_to_list(T)), T)
    with pytest.raises(ValueError):
        transform_from_list([[1, 0, 0], [0, 1, 0]])


def test_one_rigidity_check_for_nudges_and_board_poses():
    from ralpmr.transforms import RIGID_ATOL, rigid_transform_from_list

    T = make_transform(rotation_from_euler_deg(10, -20, 30), [1, 2, 3])
    rounded = np.round(T, 6)  # a pose file written with 6 digits is still rigid
    np.testing.assert_array_equal(rigid_transform_from_list(rounded.tolist()), rounded)
    for bad, says in ((np.diag([1.0 + 3 * RIGID_ATOL, 1, 1, 1]), "not a rigid"), (np.diag([-1.0, 1, 1, 1]), "mirrored"),
                      ([[1, 0, 0, 0], [0, 1, 0]], "4x4 matrix of numbers")):
        with pytest.raises(ValueError, match=says):
            rigid_transform_from_list(bad, "T_correction")


def test_a_board_pose_file_is_checked_by_the_one_rigidity_check(tmp_path):
    # (a nudge checks T_correction with the same function: tests/test_capture.py)
    import json

    from ralpmr.errors import InputDataError
    from ralpmr.pipeline.calibrate_robot import read_board_pose
    from ralpmr.transforms import RIGID_ATOL

    scaled = np.diag([1.0 + 3 * RIGID_ATOL, 1, 1, 1])
    (tmp_path / "pose.json").write_text(json.dumps({"T_board_to_camera": {"0": scaled.tolist()}}))
    with pytest.raises(InputDataError, match=r"pose\.json: T_board_to_camera for view 0 is not a rigid transform"):
        read_board_pose(tmp_path / "pose.json")
    nearly = np.diag([1.0 + RIGID_ATOL / 5, 1, 1, 1])
    (tmp_path / "pose.json").write_text(json.dumps({"T_board_to_camera": nearly.tolist()}))
    assert np.array_equal(read_board_pose(tmp_path / "pose.json")[0], nearly)
