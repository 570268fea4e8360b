"""Camera projection (one implementation for overlay, registration, landmarks and phantom)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from ralpmr.io.calibration import CameraIntrinsics, StereoCalibration
from ralpmr.projection import project_points, project_stereo
from ralpmr.transforms import rotation_from_euler_deg

K = np.array([[1100.0, 0.0, 640.0], [0.0, 1100.0, 512.0], [0.0, 0.0, 1.0]])
DIST = np.array([-0.18, 0.04, 0.0008, -0.0006, 0.0])


def test_project_points_matches_opencv_and_drops_points_behind():
    rng = np.random.default_rng(0)
    P = np.column_stack([rng.uniform(-30, 30, 200), rng.uniform(-25, 25, 200), rng.uniform(40, 120, 200)])
    ref, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), K, DIST)
    np.testing.assert_allclose(project_points(P, K, DIST), ref.reshape(-1, 2), atol=1e-9)
    ref0, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), K, np.zeros(5))
    np.testing.assert_allclose(project_points(P, K, None), ref0.reshape(-1, 2), atol=1e-9)
    for dist in ([-0.2, 0.05, 0.001, -0.002, 0.01, 0.02, -0.01, 0.005],  # rational model
                 [-0.2, 0.05, 0.001, -0.002, 0.01, 0.02, -0.01, 0.005, 0.001, -0.002, 0.003, 0.001],  # thin prism
                 [-0.2, 0.05, 0.001, -0.002, 0.0, 0, 0, 0, 0, 0, 0, 0, 0.01, -0.02]):  # tilted sensor
        ref, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), K, np.array(dist))
        np.testing.assert_allclose(project_points(P, K, dist), ref.reshape(-1, 2), atol=1e-6)
    behind = np.array([[0.0, 0.0, -50.0], [1.0, 1.0, 0.0], [np.nan, 0, 50], [10.0, 0.0, 50.0]])
    uv = project_points(behind, K, DIST)
    assert np.isnan(uv[:3]).all() and np.isfinite(uv[3]).all()
    # Far off-axis, where the polynomial folds back (r_d decreasing), is not projected either.
    assert np.isnan(project_points([[500.0, 0.0, 50.0]], K, DIST)).all()


def test_project_stereo_matches_opencv_for_both_cameras():
    R = rotation_from_euler_deg(0.2, 1.5, -0.1)
    T = -R @ np.array([5.0, 0.02, -0.03])
    right_dist = np.array([-0.15, 0.03, -0.0004, 0.0005, 0.0])
    calib = StereoCalibration((1280, 1024), CameraIntrinsics(K, DIST), CameraIntrinsics(K * [[1.01], [1.01], [1]], right_dist),
                              R, T)
    rng = np.random.default_rng(1)
    P = np.column_stack([rng.uniform(-20, 20, 50), rng.uniform(-15, 15, 50), rng.uniform(50, 100, 50)])
    ref_l, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), calib.left.K, calib.left.dist)
    ref_r, _ = cv2.projectPoints(P, cv2.Rodrigues(R)[0], T, calib.right.K, calib.right.dist)
    np.testing.assert_allclose(project_stereo(calib, P, "left"), ref_l.reshape(-1, 2), atol=1e-8)
    np.testing.assert_allclose(project_stereo(calib, P, "right"), ref_r.reshape(-1, 2), atol=1e-8)
    with pytest.raises(ValueError, match="left' or 'right"):
        project_stereo(calib, P, "middle")
