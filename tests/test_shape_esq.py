"""Extended superquadric: radius = F^(-ε1/2), the exact Jacobian, the spline bases."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from ralpmr.shape.esq import (
    EPS_MAX,
    EPS_MIN,
    ESQBasis,
    ESQLayout,
    inside_outside,
    latitude_basis,
    longitude_basis,
    raw_to_eps,
    raw_to_eps_derivative,
)


def unit(n, seed=0):
    u = np.random.default_rng(seed).normal(size=(n, 3))
    return u / np.linalg.norm(u, axis=1, keepdims=True)


def test_constant_fields_give_the_classic_superquadric():
    layout = ESQLayout(5, 6)
    theta = layout.initial(20.0, 12.0, 30.0, eps1=0.6, eps2=1.4)
    u = unit(500)
    r = ESQBasis(u, layout).radius(theta)
    x = u * r[:, None]
    e1, e2 = 0.6, 1.4
    f = ((np.abs(x[:, 0]) / 20) ** (2 / e2) + (np.abs(x[:, 1]) / 12) ** (2 / e2)) ** (e2 / e1) + (np.abs(x[:, 2]) / 30) ** (2 / e1)
    assert np.allclose(f, 1.0)  # equation 2 equals 1 on the surface
    assert np.allclose(inside_outside(x * 0.5, theta, layout), 0.5 ** (2 / e1))
    axes = ESQBasis(np.eye(3), layout).radius(theta)
    assert np.allclose(axes, [20, 12, 30])


def test_analytic_jacobian_matches_finite_differences():
    layout = ESQLayout(5, 6)
    rng = np.random.default_rng(3)
    theta = layout.initial(18, 11, 25, 0.8, 1.2) + rng.normal(scale=0.15, size=layout.n_params)
    basis = ESQBasis(unit(300, 1), layout)
    _, jac = basis.log_radius_and_jacobian(theta)
    num = np.empty_like(jac)
    for k in range(layout.n_params):
        d = np.zeros_like(theta)
        d[k] = 1e-6
        num[:, k] = (basis.log_radius(theta + d) - basis.log_radius(theta - d)) / 2e-6
    assert np.abs(jac - num).max() < 1e-6


def test_spline_bases_interpolate_and_the_longitude_is_periodic():
    lat_knots = np.linspace(-np.pi / 2, np.pi / 2, 5)
    assert np.allclose(latitude_basis(lat_knots, 5), np.eye(5), atol=1e-12)
    w = np.array([-np.pi, np.pi - 1e-12, 0.3, 0.3 + 2 * np.pi])
    b = longitude_basis(w, 6)
    assert np.allclose(b[0], b[1], atol=1e-9) and np.allclose(b[2], b[3])
    assert np.allclose(b.sum(axis=1), 1.0)  # constants are reproduced


def test_parameter_count():
    assert ESQLayout(5, 6).n_params == 36
    assert ESQLayout(3, 4).n_params == 2 * (3 + 3) + 3 + 3 + 4
    with pytest.raises(Exception):
        ESQLayout(5, 6).split(np.zeros(3))["eps2_lon"][5]


def test_the_exponent_map_saturates_without_a_warning():
    # a fit's line search can try a strongly negative raw value: exp(-raw) overflows, and the
    # limits are still right; the user's pre-op printed numpy's overflow warning for it
    raw = np.array([-1000.0, 0.0, 1000.0])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        eps = raw_to_eps(raw)
        slope = raw_to_eps_derivative(raw)
    assert eps[0] == EPS_MIN and eps[2] == EPS_MAX
    assert eps[1] == pytest.approx((EPS_MIN + EPS_MAX) / 2)
    assert slope[0] == 0.0 and slope[2] == 0.0 and slope[1] > 0
