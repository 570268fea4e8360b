"""Paired-point registration: Arun/Umeyama fits, FRE/TRE statistics, outlier detection."""

from __future__ import annotations

import numpy as np
import pytest

from ralpmr.errors import InputDataError
from ralpmr.register.points import (
    check_configuration,
    check_units,
    expected_tre,
    fit_transform,
    fle_from_fre,
    register_points,
    residuals,
    transform_scale,
)
from ralpmr.transforms import apply_transform, make_transform, rotation_angle_deg, rotation_from_euler_deg

T_TRUE = make_transform(rotation_from_euler_deg(25.0, -40.0, 130.0), [12.0, -35.0, 95.0])


def fiducials(rng, n=8, extent=(30.0, 22.0, 14.0)):
    return rng.normal(size=(n, 3)) * np.asarray(extent)


def tre_at(T_est, T_true, target):
    return float(np.linalg.norm(apply_transform(T_est, target) - apply_transform(T_true, target)))


def test_exact_rigid_recovery():
    src = fiducials(np.random.default_rng(0), 5)
    T = fit_transform(src, apply_transform(T_TRUE, src))
    np.testing.assert_allclose(T, T_TRUE, atol=1e-9)
    assert residuals(T, src, apply_transform(T_TRUE, src)).max() < 1e-9


def test_exact_similarity_recovery():
    src = fiducials(np.random.default_rng(1), 6)
    T_sim = make_transform(T_TRUE[:3, :3], T_TRUE[:3, 3], scale=1.37)
    T = fit_transform(src, apply_transform(T_sim, src), similarity=True)
    np.testing.assert_allclose(T, T_sim, atol=1e-9)
    assert transform_scale(T) == pytest.approx(1.37, abs=1e-12)
    # Rigid fit of the same data keeps scale 1.
    assert transform_scale(fit_transform(src, apply_transform(T_sim, src))) == pytest.approx(1.0, abs=1e-12)


def test_reflection_is_never_returned():
    rng = np.random.default_rng(2)
    src = fiducials(rng, 6)
    mirrored = src * [1.0, 1.0, -1.0]  # a point set whose best orthogonal fit is a reflection
    T = fit_transform(src, mirrored)
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0, abs=1e-9)
    # Coplanar noisy fiducials are the practical case where plain SVD can flip.
    planar = src * [1.0, 1.0, 0.0]
    for _ in range(50):
        dst = apply_transform(T_TRUE, planar) + rng.normal(scale=0.8, size=planar.shape)
        T = fit_transform(planar, dst)
        assert np.linalg.det(T[:3, :3]) > 0
        assert rotation_angle_deg(T, T_TRUE) < 10.0


def test_noisy_recovery_and_fre_statistics():
    rng = np.random.default_rng(3)
    src = fiducials(rng, 10)
    sigma = 0.7  # per axis
    fre2 = []
    for _ in range(400):
        dst = apply_transform(T_TRUE, src) + rng.normal(scale=sigma, size=src.shape)
        reg = register_points(src, dst, outliers="none")
        fre2.append(reg.fre_rms_mm**2)
        assert rotation_angle_deg(reg.T, T_TRUE) < 3.0
    fle = np.sqrt(3.0) * sigma
    # <FRE²> = (1 − 2/N) FLE² (Fitzpatrick 1998): the FLE estimate inverts it.
    assert fle_from_fre(np.sqrt(np.mean(fre2)), len(src)) == pytest.approx(fle, rel=0.05)


@pytest.mark.parametrize("n, extent, target", [
    (6, (30.0, 20.0, 10.0), (40.0, 10.0, 30.0)),
    (4, (25.0, 25.0, 5.0), (0.0, 0.0, 60.0)),
    (12, (15.0, 15.0, 15.0), (2.0, -3.0, 1.0)),
])
def test_expected_tre_matches_monte_carlo(n, extent, target):
    rng = np.random.default_rng(n)
    src = fiducials(rng, n, extent)
    target = np.asarray(target)
    sigma = 1.0
    trials = 2000
    sq = np.empty(trials)
    for k in range(trials):
        dst = apply_transform(T_TRUE, src) + rng.normal(scale=sigma, size=src.shape)
        sq[k] = tre_at(fit_transform(src, dst), T_TRUE, target) ** 2
    observed = np.sqrt(sq.mean())
    predicted = expected_tre(src, target, np.sqrt(3.0) * sigma)
    assert observed == pytest.approx(predicted, rel=0.15)


def test_expected_tre_shape_and_geometry():
    rng = np.random.default_rng(5)
    src = fiducials(rng, 7)
    centroid = src.mean(axis=0)
    # Minimum at the centroid: FLE / sqrt(N); grows away from it; invariant to a rigid move.
    assert expected_tre(src, centroid, 2.0) == pytest.approx(2.0 / np.sqrt(7), rel=1e-12)
    far = centroid + [100.0, 0, 0]
    many = expected_tre(src, np.stack([centroid, far]), 2.0)
    assert many.shape == (2,) and many[1] > many[0]
    moved = expected_tre(apply_transform(T_TRUE, src), apply_transform(T_TRUE, far), 2.0)
    assert moved == pytest.approx(many[1], rel=1e-9)


@pytest.mark.parametrize("method", ["ransac", "loo"])
def test_one_gross_outlier_found(method):
    rng = np.random.default_rng(6)
    src = fiducials(rng, 8)
    dst = apply_transform(T_TRUE, src) + rng.normal(scale=0.5, size=src.shape)
    dst[5] += [12.0, -8.0, 6.0]  # one bad pick
    reg = register_points(src, dst, outliers=method)
    assert reg.outliers.tolist() == [5]
    assert reg.inlier_fraction == pytest.approx(7 / 8)
    assert rotation_angle_deg(reg.T, T_TRUE) < 1.5
    assert tre_at(reg.T, T_TRUE, src.mean(axis=0)) < 1.0
    assert reg.residuals_mm[5] > 10.0 and reg.fre_rms_mm < 1.5
    # Without detection the bad pick drags the fit.
    plain = register_points(src, dst, outliers="none")
    assert plain.fre_rms_mm > 2 * reg.fre_rms_mm


def test_two_outliers_and_clean_data():
    rng = np.random.default_rng(7)
    src = fiducials(rng, 12)
    clean = apply_transform(T_TRUE, src) + rng.normal(scale=0.4, size=src.shape)
    for method in ("ransac", "loo"):
        assert register_points(src, clean, outliers=method).outliers.size == 0
    bad = clean.copy()
    bad[[2, 9]] += [[0, 15, 0], [-9, 0, 9]]
    assert register_points(src, bad, outliers="ransac").outliers.tolist() == [2, 9]
    assert register_points(src, bad, outliers="loo").outliers.tolist() == [2, 9]


def test_ransac_finds_several_outliers_that_mask_each_other():
    rng = np.random.default_rng(11)
    src = fiducials(rng, 12)
    dst = apply_transform(T_TRUE, src) + rng.normal(scale=0.5, size=src.shape)
    bad = [1, 4, 7, 10, 11]
    direction = rng.normal(size=(5, 3))
    dst[bad] += 15.0 * direction / np.linalg.norm(direction, axis=1)[:, None]
    reg = register_points(src, dst, outliers="ransac")
    assert reg.outliers.tolist() == bad
    assert rotation_angle_deg(reg.T, T_TRUE) < 1.5


def test_few_noisy_pairs_give_few_false_outliers():
    """Six pairs with ~2.6 mm RMS localisation error and no bad pick: good pairs stay in."""
    rng = np.random.default_rng(12)
    flagged = {"ransac": 0, "loo": 0}
    for _ in range(100):
        src = fiducials(rng, 6)
        dst = apply_transform(T_TRUE, src) + rng.normal(scale=1.5, size=src.shape)
        for method in flagged:
            flagged[method] += register_points(src, dst, outliers=method).outliers.size
    assert flagged["ransac"] <= 6 and flagged["loo"] <= 6  # of 600 good pairs


def test_too_few_pairs_for_outlier_detection_uses_all():
    rng = np.random.default_rng(8)
    src = fiducials(rng, 4)
    dst = apply_transform(T_TRUE, src)
    dst[0] += 20
    reg = register_points(src, dst)
    assert reg.inliers.all() and reg.notes


def test_bad_configurations_raise():
    with pytest.raises(InputDataError, match="at least 3"):
        register_points(np.zeros((2, 3)), np.zeros((2, 3)))
    line = np.outer(np.linspace(0, 50, 6), [1.0, 2.0, 0.5])
    line += np.random.default_rng(9).normal(scale=0.3, size=line.shape)  # "nearly": 0.3 mm off a 60 mm line
    with pytest.raises(InputDataError, match="collinear"):
        register_points(line, apply_transform(T_TRUE, line))
    with pytest.raises(InputDataError, match="collinear"):
        check_configuration(line)
    with pytest.raises(InputDataError, match="non-finite"):
        register_points(np.full((4, 3), np.nan), np.zeros((4, 3)))
    with pytest.raises(InputDataError, match="3 points but target has 4"):
        register_points(np.eye(3), np.zeros((4, 3)))


def test_unit_mismatch_detected():
    src = fiducials(np.random.default_rng(10), 6)
    dst = apply_transform(T_TRUE, src)
    assert check_units(src, dst) == pytest.approx(1.0)
    with pytest.raises(InputDataError, match="metres instead of mm"):
        check_units(src, dst / 1000.0, "MRI", "camera")
    with pytest.raises(InputDataError, match="cm instead of mm"):
        check_units(src / 10.0, dst, "robot", "camera")
