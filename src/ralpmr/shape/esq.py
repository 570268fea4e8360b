"""Extended superquadrics (ESQ) whose size and exponents are cubic splines of the angles.

In the model frame (centred, principal axes) a direction ``u`` on the unit
sphere has latitude ``η = asin(u_z)`` and longitude ``ω = atan2(u_y, u_x)``.
The inside-outside function of equation 2 of the RALP mixed-reality paper,

    F(x) = [(|x|/a)^(2/ε2) + (|y|/b)^(2/ε2)]^(ε2/ε1) + (|z|/c)^(2/ε1),

is homogeneous, ``F(t u) = t^(2/ε1) F(u)``, so the ESQ surface along ``u`` lies at
radius ``r(u) = F(u)^(-ε1/2)`` — which is how equation 4 projects a geodesic
dome onto it.  Here the five parameters vary with direction:

- ``a``, ``b`` = ``exp(latitude spline + zero-mean periodic longitude spline)``:
  the cross-section tapers with height and may be lopsided front/back;
- ``c`` = ``exp(latitude spline)``: the two poles may differ;
- ``ε1`` = latitude spline (profile squareness pole → equator);
- ``ε2`` = periodic longitude spline (cross-section squareness around the axis).

The exponents pass through a logistic map onto ``(EPS_MIN, EPS_MAX)`` so the
fit needs no bounds (and Levenberg–Marquardt can be used).

Every spline interpolates its knot values with a cubic (``not-a-knot`` over
latitude, ``periodic`` over longitude), so the parameter vector is just the
knot values; for fixed directions the splines are linear maps, precomputed
once as basis matrices, which makes the least-squares fit cheap.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline

EPS_MIN, EPS_MAX = 0.1, 1.95


def raw_to_eps(raw):
    """Logistic map of an unbounded spline value onto the exponent range ``(EPS_MIN, EPS_MAX)``."""
    return EPS_MIN + (EPS_MAX - EPS_MIN) / (1.0 + _exp_minus(raw))


def raw_to_eps_derivative(raw):
    s = 1.0 / (1.0 + _exp_minus(raw))
    return (EPS_MAX - EPS_MIN) * s * (1.0 - s)


def _exp_minus(raw):
    # exp(-raw) overflows to inf for a strongly negative value, and the logistic's 1 / inf is the right
    # limit (0): without the errstate, a fit trying such a value printed numpy's overflow warning.
    with np.errstate(over="ignore"):
        return np.exp(-np.asarray(raw, float))


def eps_to_raw(eps):
    t = (np.asarray(eps, float) - EPS_MIN) / (EPS_MAX - EPS_MIN)
    return np.log(t / (1.0 - t))


def direction_angles(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Latitude ``η ∈ [-π/2, π/2]`` and longitude ``ω ∈ (-π, π]`` of directions ``(N, 3)``."""
    u = np.asarray(u, float)
    n = np.linalg.norm(u, axis=1)
    eta = np.arcsin(np.clip(u[:, 2] / np.where(n > 0, n, 1.0), -1.0, 1.0))
    omega = np.arctan2(u[:, 1], u[:, 0])
    return eta, omega


def latitude_knots(n: int) -> np.ndarray:
    return np.linspace(-np.pi / 2, np.pi / 2, n)


def longitude_knots(n: int) -> np.ndarray:
    return -np.pi + 2.0 * np.pi * np.arange(n) / n


def latitude_basis(eta: np.ndarray, n_knots: int) -> np.ndarray:
    """``(N, n_knots)`` matrix: cubic-spline interpolation of knot values at latitudes *eta*."""
    if n_knots == 1:
        return np.ones((len(eta), 1))
    x = latitude_knots(n_knots)
    bc = "not-a-knot" if n_knots >= 4 else "natural"
    return CubicSpline(x, np.eye(n_knots), bc_type=bc, axis=0)(np.asarray(eta, float))


def longitude_basis(omega: np.ndarray, n_knots: int) -> np.ndarray:
    """``(N, n_knots)`` matrix: periodic cubic-spline interpolation at longitudes *omega*."""
    if n_knots == 1:
        return np.ones((len(omega), 1))
    x = np.append(longitude_knots(n_knots), np.pi)
    y = np.vstack([np.eye(n_knots), np.eye(n_knots)[:1]])
    w = np.mod(np.asarray(omega, float) + np.pi, 2.0 * np.pi) - np.pi
    return CubicSpline(x, y, bc_type="periodic", axis=0)(w)


def zero_mean_basis(n: int) -> np.ndarray:
    """``(n, n-1)`` orthonormal basis of the vectors whose entries sum to zero."""
    if n <= 1:
        return np.zeros((n, 0))
    q, _ = np.linalg.qr(np.column_stack([np.ones(n), np.eye(n)[:, : n - 1]]))
    return q[:, 1:]


@dataclass
class ESQLayout:
    """How the ESQ parameter vector is split (knot counts over latitude and longitude)."""

    lat_knots: int = 5
    lon_knots: int = 6

    @property
    def sizes(self) -> dict[str, int]:
        L, K = self.lat_knots, self.lon_knots
        return {
            "log_a_lat": L,
            "log_a_lon": K - 1,
            "log_b_lat": L,
            "log_b_lon": K - 1,
            "log_c_lat": L,
            "eps1_lat": L,
            "eps2_lon": K,
        }

    @property
    def n_params(self) -> int:
        return int(sum(self.sizes.values()))

    def split(self, theta: np.ndarray) -> dict[str, np.ndarray]:
        out, k = {}, 0
        for name, n in self.sizes.items():
            out[name] = np.asarray(theta[k : k + n], float)
            k += n
        return out

    def join(self, parts: dict[str, np.ndarray]) -> np.ndarray:
        return np.concatenate([np.asarray(parts[name], float).reshape(-1) for name in self.sizes])

    def initial(self, a: float, b: float, c: float, eps1: float = 1.0, eps2: float = 1.0) -> np.ndarray:
        L, K = self.lat_knots, self.lon_knots
        eps1, eps2 = eps_to_raw(eps1), eps_to_raw(eps2)
        return self.join(
            {
                "log_a_lat": np.full(L, np.log(a)),
                "log_a_lon": np.zeros(K - 1),
                "log_b_lat": np.full(L, np.log(b)),
                "log_b_lon": np.zeros(K - 1),
                "log_c_lat": np.full(L, np.log(c)),
                "eps1_lat": np.full(L, eps1),
                "eps2_lon": np.full(K, eps2),
            }
        )


class ESQBasis:
    """The spline basis matrices of one set of directions (reused across fit iterations)."""

    def __init__(self, u: np.ndarray, layout: ESQLayout):
        u = np.asarray(u, float)
        u = u / np.linalg.norm(u, axis=1, keepdims=True)
        eta, omega = direction_angles(u)
        self.layout = layout
        self.lat = latitude_basis(eta, layout.lat_knots)
        self.lon = longitude_basis(omega, layout.lon_knots)
        self.lon0 = self.lon @ zero_mean_basis(layout.lon_knots)
        tiny = 1e-300
        self.log_abs = np.log(np.maximum(np.abs(u), tiny))

    def fields(self, theta: np.ndarray) -> dict[str, np.ndarray]:
        """``a, b, c, eps1, eps2`` at each direction."""
        f = self.log_fields(theta)
        return {
            "a": np.exp(f["log_a"]),
            "b": np.exp(f["log_b"]),
            "c": np.exp(f["log_c"]),
            "eps1": f["eps1"],
            "eps2": f["eps2"],
        }

    def log_fields(self, theta: np.ndarray) -> dict[str, np.ndarray]:
        """``log a, log b, log c, eps1, eps2`` at each direction (sizes kept in log form: no under/overflow)."""
        p = self.layout.split(theta)
        return {
            "log_a": self.lat @ p["log_a_lat"] + self.lon0 @ p["log_a_lon"],
            "log_b": self.lat @ p["log_b_lat"] + self.lon0 @ p["log_b_lon"],
            "log_c": self.lat @ p["log_c_lat"],
            "eps1": raw_to_eps(self.lat @ p["eps1_lat"]),
            "eps2": raw_to_eps(self.lon @ p["eps2_lon"]),
        }

    def log_radius(self, theta: np.ndarray) -> np.ndarray:
        """``log r(u) = -(ε1/2) log F(u)`` for the unit directions of this basis."""
        f = self.log_fields(theta)
        e1, e2 = f["eps1"], f["eps2"]
        lx = self.log_abs[:, 0] - f["log_a"]
        ly = self.log_abs[:, 1] - f["log_b"]
        lz = self.log_abs[:, 2] - f["log_c"]
        log_xy = np.logaddexp(2.0 / e2 * lx, 2.0 / e2 * ly)
        log_f = np.logaddexp(e2 / e1 * log_xy, 2.0 / e1 * lz)
        return -0.5 * e1 * log_f

    def radius(self, theta: np.ndarray) -> np.ndarray:
        return np.exp(self.log_radius(theta))

    def log_radius_and_jacobian(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``log r(u)`` and its exact Jacobian ``(N, n_params)`` with respect to the knot values.

        With ``X = 2/ε2 · log(|x|/a)``, ``Y = 2/ε2 · log(|y|/b)``, ``L = logaddexp(X, Y)``,
        ``A = ε2/ε1 · L``, ``B = 2/ε1 · log(|z|/c)`` and ``log F = logaddexp(A, B)``,
        the derivatives follow from the soft-max weights ``s_X = e^(X-L)`` and
        ``s_A = e^(A - log F)``.
        """
        p = self.layout.split(theta)
        f = self.log_fields(theta)
        e1, e2 = f["eps1"], f["eps2"]
        lx = self.log_abs[:, 0] - f["log_a"]
        ly = self.log_abs[:, 1] - f["log_b"]
        lz = self.log_abs[:, 2] - f["log_c"]
        X, Y = 2.0 / e2 * lx, 2.0 / e2 * ly
        L = np.logaddexp(X, Y)
        A, B = e2 / e1 * L, 2.0 / e1 * lz
        log_f = np.logaddexp(A, B)
        sX, sY = np.exp(X - L), np.exp(Y - L)
        sA, sB = np.exp(A - log_f), np.exp(B - log_f)
        # d log F / d(log a, log b, log c, e1, e2)
        dlf_la = -2.0 * sA * sX / e1
        dlf_lb = -2.0 * sA * sY / e1
        dlf_lc = -2.0 * sB / e1
        dlf_e1 = sA * (-(e2 / e1**2) * np.where(sA > 0, L, 0.0)) + sB * (-(2.0 / e1**2) * np.where(sB > 0, lz, 0.0))
        dL_e2 = -2.0 * (sX * lx + sY * ly) / e2**2
        dlf_e2 = sA * (np.where(sA > 0, L, 0.0) / e1 + e2 / e1 * dL_e2)
        h = -0.5 * e1  # log r = h · log F
        m1 = raw_to_eps_derivative(self.lat @ p["eps1_lat"])
        m2 = raw_to_eps_derivative(self.lon @ p["eps2_lon"])
        cols = {
            "log_a_lat": (h * dlf_la)[:, None] * self.lat,
            "log_a_lon": (h * dlf_la)[:, None] * self.lon0,
            "log_b_lat": (h * dlf_lb)[:, None] * self.lat,
            "log_b_lon": (h * dlf_lb)[:, None] * self.lon0,
            "log_c_lat": (h * dlf_lc)[:, None] * self.lat,
            "eps1_lat": ((-0.5 * log_f + h * dlf_e1) * m1)[:, None] * self.lat,
            "eps2_lon": ((h * dlf_e2) * m2)[:, None] * self.lon,
        }
        jac = np.hstack([cols[name] for name in self.layout.sizes])
        return h * log_f, jac


def inside_outside(points: np.ndarray, theta: np.ndarray, layout: ESQLayout) -> np.ndarray:
    """Equation 2, ``F(x, y, z)``, at model-frame points ``(N, 3)`` (1 on the ESQ surface)."""
    p = np.asarray(points, float)
    rho = np.linalg.norm(p, axis=1)
    basis = ESQBasis(np.where(rho[:, None] > 0, p, [[0, 0, 1.0]]), layout)
    e1 = basis.fields(theta)["eps1"]
    # F is homogeneous of degree 2/ε1: F(ρ u) = ρ^(2/ε1) F(u) = (ρ / r(u))^(2/ε1).
    return (rho / basis.radius(theta)) ** (2.0 / e1)
