"""Rectification at a working scale and the left-image sample grid."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from ralpmr.io.calibration import CameraIntrinsics, StereoCalibration
from ralpmr.stereo.rectify import compute_rectification, sample_grid, scale_intrinsics, working_size


@pytest.fixture(scope="module")
def calib():
    """A converged (toe-in) endoscope with barrel distortion, 5 mm baseline."""
    K = np.array([[1100.0, 0, 641.3], [0, 1101.0, 509.2], [0, 0, 1]])
    a = np.radians(1.5)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    T = -R @ np.array([5.0, 0.02, -0.03])
    return StereoCalibration((1280, 1024), CameraIntrinsics(K, [-0.15, 0.05, 2e-4, -3e-4, 0]),
                             CameraIntrinsics(K * [[1.004], [1.004], [1]], [-0.12, 0.04, 0, 0, 0]), R, T)


def _project(points, cam, R=np.eye(3), t=np.zeros(3)):
    p, _ = cv2.projectPoints(points, cv2.Rodrigues(R)[0], t, cam.K, cam.dist)
    return p.reshape(-1, 2)


@pytest.mark.parametrize("scale", [1.0, 0.5])
def test_rectified_rows_agree_and_disparity_gives_depth(calib, scale):
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(-15, 15, 200), rng.uniform(-12, 12, 200), rng.uniform(50, 120, 200)])
    rect = compute_rectification(calib, scale)
    s = np.array(rect.size) / np.array(calib.image_size)
    ul = _project(pts, calib.left) * s + (0.5 * s - 0.5)
    ur = _project(pts, calib.right, calib.R, calib.T) * s + (0.5 * s - 0.5)
    left_w, right_w = scale_intrinsics(calib.left, s[0]), scale_intrinsics(calib.right, s[0])
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10)
    rl = cv2.undistortPoints(ul.reshape(-1, 1, 2), left_w.K, left_w.dist, R=rect.R1, P=rect.P1, criteria=crit).reshape(-1, 2)
    rr = cv2.undistortPoints(ur.reshape(-1, 1, 2), right_w.K, right_w.dist, R=rect.R2, P=rect.P2, criteria=crit).reshape(-1, 2)
    assert np.max(np.abs(rl[:, 1] - rr[:, 1])) < 1e-3
    d = rl[:, 0] - rr[:, 0]
    hom = np.column_stack([rl, d, np.ones(len(d))]) @ rect.Q.T
    back = (hom[:, :3] / hom[:, 3:4]) @ rect.R1
    np.testing.assert_allclose(back, pts, atol=1e-3)
    assert rect.baseline_mm == pytest.approx(calib.baseline_mm, rel=1e-6)


def test_rectification_is_cached(calib):
    assert compute_rectification(calib, 0.5) is compute_rectification(calib, 0.5)
    assert compute_rectification(calib, 0.5) is not compute_rectification(calib, 1.0)


def test_sample_grid_maps_pixels_into_the_rectified_image(calib):
    rect = compute_rectification(calib, 0.5)
    pixels, rectified = sample_grid(calib, rect, 5)
    assert pixels.shape == (256 * 205, 2) and pixels[0].tolist() == [2.0, 2.0] and pixels[1].tolist() == [7.0, 2.0]
    # The rectifying map sends each rectified grid position back to its full-size pixel (in working px).
    mx, my = cv2.convertMaps(rect.maps_left[0], rect.maps_left[1], cv2.CV_32FC1)
    sel = np.flatnonzero((rectified[:, 0] > 2) & (rectified[:, 0] < 636) & (rectified[:, 1] > 2) & (rectified[:, 1] < 509))[::97]
    back_x = cv2.remap(mx, rectified[sel, 0].reshape(1, -1), rectified[sel, 1].reshape(1, -1), cv2.INTER_LINEAR).ravel()
    back_y = cv2.remap(my, rectified[sel, 0].reshape(1, -1), rectified[sel, 1].reshape(1, -1), cv2.INTER_LINEAR).ravel()
    np.testing.assert_allclose(back_x, pixels[sel, 0] * 0.5 - 0.25, atol=0.05)
    np.testing.assert_allclose(back_y, pixels[sel, 1] * 0.5 - 0.25, atol=0.05)


def test_working_size_and_scaled_intrinsics(calib):
    assert working_size((1280, 1024), 0.5) == (640, 512)
    k = scale_intrinsics(calib.left, 0.5).K
    assert k[0, 0] == pytest.approx(550.0) and k[0, 2] == pytest.approx(641.3 * 0.5 - 0.25)
