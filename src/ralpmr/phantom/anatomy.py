"""The phantom's pelvic anatomy in DICOM patient LPS (mm), drawn from a seed.

Sizes and relative positions follow typical adult male pelvic anatomy: a prostate of
about 40 (LR) x 30 (AP) x 35 (SI) mm with two posterolateral lobes and a posterior
median groove, the bladder on its base (superior), the seminal vesicles behind the
bladder (posterior-superior), the rectum behind the prostate, the urethra through it,
the neurovascular bundles on its posterolateral capsule and one tumour inside the
peripheral zone touching the capsule.  A smooth tissue bed (``TISSUE``) surrounds the
organs so that most camera rays hit something; it is rendered but is not an organ.

Frames: patient LPS, +x left, +y posterior, +z superior.  The prostate's local frame
has the same axes before its seeded tilt ``rotation``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import geometry
from ..transforms import rotation_from_euler_deg
from .shapes import StarShape, TriMesh, Tube, smooth_curve

#: The rendered tissue bed's name (not an organ key).
TISSUE = "tissue"

#: Organs in drawing order (later ones win where solids overlap in the MR volume).
ORGAN_ORDER = ("rectum", "bladder", "seminal_vesicles", "prostate", "nvb_left", "nvb_right", "urethra", "tumor_1")


@dataclass
class Anatomy:
    """Organ solids (organ key → :class:`StarShape` or :class:`Tube`) and the tissue bed."""

    organs: dict
    prostate_center: np.ndarray
    tissue: TissueBed
    seed: int

    def meshes(self) -> dict[str, TriMesh]:
        """Watertight meshes of every organ (these are the exact true surfaces)."""
        out = {}
        for name, solid in self.organs.items():
            if isinstance(solid, StarShape):
                out[name] = solid.mesh(6 if name in ("prostate", "bladder") else 5)
            else:
                out[name] = solid.mesh()
        return out


def mesh_centroid(mesh: TriMesh) -> np.ndarray:
    """Centroid of the solid enclosed by a closed :class:`TriMesh` (see :func:`ralpmr.geometry.mesh_centroid`)."""
    return geometry.mesh_centroid(mesh.vertices, mesh.faces)


@dataclass
class TissueBed:
    """The surgical bed the organs lie in: ``y = y0 - k |(x, z) - c|^2 + bumps`` (LPS), seen from anterior."""

    center: np.ndarray  # (x, z) of the bowl's bottom
    y0: float
    curvature: float
    bumps: np.ndarray  # (n, 4): x, z, amplitude, width

    def height(self, x: np.ndarray, z: np.ndarray) -> np.ndarray:
        dx, dz = x - self.center[0], z - self.center[1]
        y = self.y0 - self.curvature * (dx * dx + dz * dz)
        for bx, bz, amp, w in self.bumps:
            y = y + amp * np.exp(-((x - bx) ** 2 + (z - bz) ** 2) / (2 * w * w))
        return y

    def mesh(self, half_size: float = 130.0, step: float = 1.0) -> TriMesh:
        n = int(round(2 * half_size / step)) + 1
        xs = self.center[0] + np.linspace(-half_size, half_size, n)
        zs = self.center[1] + np.linspace(-half_size, half_size, n)
        X, Z = np.meshgrid(xs, zs, indexing="ij")
        V = np.stack([X, self.height(X, Z), Z], axis=-1).reshape(-1, 3)
        i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1), indexing="ij")
        a = (i * n + j).ravel()
        b, c, d = a + n, a + 1, a + n + 1
        F = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
        return TriMesh(V, F.astype(np.int64))


def _surface_along(shape: StarShape, origin: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """Where the ray ``origin + t direction`` (origin inside) leaves *shape* (bisection on the implicit)."""
    lo, hi = 0.0, 4.0 * float(shape.axes.max())
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if shape.implicit(origin + mid * direction)[0] < 0:
            lo = mid
        else:
            hi = mid
    return origin + lo * direction


def _prostate(U, c_p: np.ndarray, R: np.ndarray) -> tuple[StarShape, tuple[float, float, float]]:
    """The gland and its semi-axes ``(a, b, c)``; draws from *U* in a fixed order."""
    a, b, c = U(19, 22), U(13.5, 16), U(16, 19)
    lobe = U(0.07, 0.11)
    prostate = StarShape(
        c_p,
        [a, b, c],
        R,
        exponent=U(2.2, 2.6),
        taper=U(0.08, 0.15),
        bumps=[
            ([0.62, 0.75, -0.1], lobe, 0.45),
            ([-0.62, 0.75, -0.1], lobe * U(0.85, 1.15), 0.45),
            ([0.0, 1.0, 0.05], -U(0.05, 0.08), 0.22),  # posterior median sulcus
            ([0.0, -1.0, 0.2], -U(0.03, 0.06), 0.6),  # flatter anterior fibromuscular stroma
            ([0.0, -0.3, -1.0], U(-0.06, 0.0), 0.4),  # apex
        ],
    )
    return prostate, (a, b, c)


def _tumor(rng, prostate: StarShape, c_p: np.ndarray, R: np.ndarray) -> StarShape:
    """A tumour in the peripheral zone (posterior, lateral), fully inside, within ~1 mm of the capsule."""
    U = rng.uniform
    rt = U(4.5, 6.0)  # ≥ 3 axial 3 mm slices: a 2-slice lesion can't be modelled reliably
    side = rng.choice([-1.0, 1.0])
    d_local = np.array([side * U(0.4, 0.8), U(0.6, 1.0), U(-0.5, 0.3)])
    d_world = R @ (d_local / np.linalg.norm(d_local))
    r_edge = float(prostate.radius(d_world[None])[0])
    tumor_rot = rotation_from_euler_deg(U(0, 360), U(-30, 30), U(0, 360))
    depth = rt + 0.6
    while True:
        tumor = StarShape(
            c_p + d_world * (r_edge - depth),
            [rt * U(0.9, 1.1), rt * U(0.9, 1.0), rt * U(0.95, 1.1)],
            tumor_rot,
            exponent=2.0,
            bumps=[(rng.normal(size=3), U(0.05, 0.12), 0.5), (rng.normal(size=3), U(0.05, 0.12), 0.5)],
        )
        gap = -prostate.implicit(tumor.mesh(4).vertices).max()
        if gap >= 0.4:
            return tumor
        depth += 0.4


def _nvbs(U, prostate: StarShape, c_p: np.ndarray, R: np.ndarray, c: float, tube) -> dict:
    """Both neurovascular bundles, running along the gland's posterolateral surface."""
    nvbs = {}
    for key, sgn in (("nvb_left", 1.0), ("nvb_right", -1.0)):
        az = np.radians(U(38, 52))
        rn = U(1.8, 2.2)
        pts = []
        for zl in np.linspace(-0.85 * c, 0.8 * c, 8):
            h_local = np.array([sgn * np.sin(az), np.cos(az), 0.0])
            h = R @ h_local
            o = c_p + np.array([0.0, 0.0, zl]) @ R.T
            s = _surface_along(prostate, o, h)
            pts.append((s + h * (rn + 0.8) - c_p) @ R)  # back to local for extension
        along = np.array(pts)
        lo = along[0] + np.array([0.0, 11.0, -8.0])  # into the pelvic floor
        hi = along[-1] + np.array([sgn * 4.0, 6.0, 10.0])
        nvbs[key] = tube(np.concatenate([[lo], along, [hi]]), rn)
    return nvbs


def make_anatomy(seed: int = 0) -> Anatomy:
    """Draw a plausible anatomy from *seed* (deterministic)."""
    rng = np.random.default_rng([seed, 20260601])
    U = rng.uniform

    c_p = np.array([U(-4, 4), U(8, 22), U(-95, -65)])
    R = rotation_from_euler_deg(U(-18, -6), U(-4, 4), U(-5, 5))  # prostate tilted, apex anterior

    def world(local):
        return c_p + np.asarray(local, float) @ R.T

    def tube(control_local, radius):
        return Tube(smooth_curve(world(np.asarray(control_local, float)), step=0.5), radius)

    prostate, (a, b, c) = _prostate(U, c_p, R)
    ab, bb, cb = U(26, 32), U(21, 25), U(20, 25)
    bladder = StarShape(
        world([U(-2, 2), -U(7, 10), c + 0.8 * cb]),
        [ab, bb, cb],
        R @ rotation_from_euler_deg(U(-8, 8), 0, U(-6, 6)),
        exponent=2.0,
        taper=-0.05,
        bumps=[([0.0, 0.3, -1.0], U(0.08, 0.14), 0.3), ([0.0, 0.0, 1.0], -U(0.0, 0.08), 0.6)],
    )
    tumor = _tumor(rng, prostate, c_p, R)
    urethra = tube(
        [[0, 24.0, -c - 9], [0, 5.0, -c - 4], [0, -2.5, -0.55 * c], [0, -1.5, 0], [0, -1.0, 0.6 * c], [0, -2.5, c + 9]],
        U(2.8, 3.2),
    )

    sv_r = U(3.6, 4.6)
    sv_y = b + U(4.0, 5.5)
    sv_spread = U(24, 32)
    svs = tube(
        [
            [-sv_spread, b + 1.5, c + U(12, 16)],
            [-0.5 * sv_spread, sv_y + 0.5, c + 5],
            [0, sv_y, c + 1.5],
            [0.5 * sv_spread, sv_y + 0.5, c + 5],
            [sv_spread, b + 1.5, c + U(12, 16)],
        ],
        sv_r,
    )

    rr = U(10, 12)
    zs = np.linspace(-c - 22, c + 50, 9)
    # Sacral curve above, anorectal angle below: the rectum runs posteriorly at both ends.
    y_rect = b + 1.8 + rr + 0.35 * np.maximum(0.0, zs + 0.3 * c) + 0.6 * np.maximum(0.0, -c - zs) + U(0, 1)
    rectum = tube(np.stack([U(-1.5, 1.5) * np.sin(zs / 30), y_rect, zs], 1), rr)
    nvbs = _nvbs(U, prostate, c_p, R, c, tube)

    organs = {
        "prostate": prostate,
        "bladder": bladder,
        "seminal_vesicles": svs,
        "rectum": rectum,
        "urethra": urethra,
        "nvb_left": nvbs["nvb_left"],
        "nvb_right": nvbs["nvb_right"],
        "tumor_1": tumor,
    }
    n_b = 5
    bumps = np.stack([c_p[0] + U(-70, 70, n_b), c_p[2] + U(-70, 70, n_b), U(-2.5, 2.5, n_b), U(8, 20, n_b)], 1)
    tissue = TissueBed(np.array([c_p[0], c_p[2]]), float(c_p[1] + U(10, 13)), U(0.0012, 0.0020), bumps)
    return Anatomy(organs, c_p, tissue, seed)
