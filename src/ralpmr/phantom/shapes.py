"""Exact analytic solids for the phantom: star-shaped blobs and swept tubes.

Every solid has two faces that agree by construction:

* an implicit function ``f(p)`` (negative inside, zero on the surface) used to
  synthesise the MR volume, and
* a watertight triangle mesh whose vertices lie *exactly* on ``f = 0`` (the
  surface the camera sees, the RTSTRUCT is cut from and the truth samples come from).

A :class:`StarShape` is ``{c + r(u) u : |u| = 1}`` for a smooth positive radial
function ``r`` (a tapered superquadric times Gaussian lobe bumps), meshed by
scaling a fine icosphere.  A :class:`Tube` is the union of balls of radius ``rho``
centred on a polyline (a capsule chain), meshed by sweeping rings along the
polyline with parallel-transported frames and closing it with hemispherical caps.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class TriMesh:
    """A triangle mesh: ``vertices`` (V, 3) float mm and ``faces`` (F, 3) int, outward winding."""

    vertices: np.ndarray
    faces: np.ndarray

    def area(self) -> float:
        return float(face_areas(self.vertices, self.faces).sum())

    def transformed(self, T: np.ndarray) -> TriMesh:
        return TriMesh(self.vertices @ T[:3, :3].T + T[:3, 3], self.faces.copy())


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def sample_surface(mesh: TriMesh, n: int, rng: np.random.Generator) -> np.ndarray:
    """*n* points uniformly distributed (by area) on the mesh surface, exactly on its triangles."""
    areas = face_areas(mesh.vertices, mesh.faces)
    idx = rng.choice(len(areas), size=n, p=areas / areas.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    w = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)
    tri = mesh.vertices[mesh.faces[idx]]
    return np.einsum("ni,nij->nj", w, tri)


def icosphere(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit icosphere vertices and outward faces."""
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    v = np.asarray(s.vertices, dtype=float)
    return v / np.linalg.norm(v, axis=1, keepdims=True), np.asarray(s.faces, dtype=np.int64)


@dataclass
class StarShape:
    """A star-shaped solid ``{c + t r(u) u : 0 <= t <= 1}``.

    ``r(u)`` is a superquadric with semi-axes ``axes`` (local x, y, z) and exponent
    ``exponent`` (2 = ellipsoid, larger = boxier) whose x/y semi-axes scale with
    ``1 + taper * u_z`` (a pear shape), multiplied by ``1 + sum_k A_k exp((u.d_k - 1) / w_k^2)``
    (lobes for ``A_k > 0``, grooves for ``A_k < 0``).  ``rotation`` maps local
    directions to patient LPS.
    """

    # Array-likes in (lists are fine), float ndarrays after __post_init__.
    center: Any
    axes: Any
    rotation: Any = field(default_factory=lambda: np.eye(3))
    exponent: float = 2.0
    taper: float = 0.0
    bumps: list[tuple[Any, float, float]] = field(default_factory=list)

    def __post_init__(self):
        self.center = np.asarray(self.center, dtype=float)
        self.axes = np.asarray(self.axes, dtype=float)
        self.rotation = np.asarray(self.rotation, dtype=float)
        self.bumps = [(np.asarray(d, float) / np.linalg.norm(d), float(a), float(w)) for d, a, w in self.bumps]

    def radius(self, directions: np.ndarray) -> np.ndarray:
        """``r(u)`` for unit *directions* (N, 3) given in patient LPS."""
        u = np.asarray(directions, dtype=float) @ self.rotation  # LPS → local
        scale_xy = 1.0 + self.taper * u[:, 2]
        a = self.axes[0] * scale_xy
        b = self.axes[1] * scale_xy
        n = self.exponent
        s = np.abs(u[:, 0] / a) ** n + np.abs(u[:, 1] / b) ** n + np.abs(u[:, 2] / self.axes[2]) ** n
        r = s ** (-1.0 / n)
        g = np.ones(len(u))
        for d, amp, width in self.bumps:
            g += amp * np.exp((u @ d - 1.0) / width**2)
        return r * g

    def implicit(self, points: np.ndarray) -> np.ndarray:
        """``|p - c| - r(u)``: negative inside, zero on the surface, about the distance nearby."""
        v = np.asarray(points, dtype=float).reshape(-1, 3) - self.center
        rho = np.linalg.norm(v, axis=1)
        u = v / np.maximum(rho, 1e-12)[:, None]
        u[rho < 1e-12] = (0.0, 0.0, 1.0)  # the centre itself: any direction will do
        return rho - self.radius(u)

    def mesh(self, subdivisions: int = 6) -> TriMesh:
        u, faces = icosphere(subdivisions)
        return TriMesh(self.center + u * self.radius(u)[:, None], faces)

    def bounds(self, margin: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        v = self.mesh(3).vertices
        pad = 0.05 * float(self.axes.max()) + margin  # the coarse mesh cuts corners a little
        return v.min(0) - pad, v.max(0) + pad


def _resample_polyline(points: np.ndarray, step: float) -> np.ndarray:
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(2, int(np.ceil(s[-1] / step)) + 1)
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, points[:, k]) for k in range(3)], axis=1)


def smooth_curve(control: np.ndarray, step: float = 0.5) -> np.ndarray:
    """A C2 curve through *control* points (chord-length cubic spline), sampled every ~*step* mm."""
    from scipy.interpolate import CubicSpline

    control = np.asarray(control, dtype=float)
    d = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(control, axis=0), axis=1))])
    spline = CubicSpline(d, control, axis=0, bc_type="natural")
    dense = spline(np.linspace(0.0, d[-1], int(np.ceil(d[-1] / 0.05)) + 1))
    return _resample_polyline(dense, step)


@dataclass
class Tube:
    """Union of balls of radius ``radius`` centred on the polyline ``path`` (N, 3)."""

    path: np.ndarray
    radius: float

    def __post_init__(self):
        self.path = np.asarray(self.path, dtype=float)
        self.radius = float(self.radius)

    def implicit(self, points: np.ndarray) -> np.ndarray:
        """Distance to the polyline minus the radius (a signed distance near the surface).

        The polyline is dense and smooth, so the closest point lies on one of the two
        segments at the nearest polyline vertex.
        """
        from scipy.spatial import cKDTree

        p = np.asarray(points, dtype=float).reshape(-1, 3)
        P = self.path
        _, k = cKDTree(P).query(p)
        best = np.linalg.norm(p - P[k], axis=1)
        for a_idx in (k - 1, k):
            ok = (a_idx >= 0) & (a_idx < len(P) - 1)
            ai = np.where(ok, a_idx, 0)
            a, b = P[ai], P[ai + 1]
            ab = b - a
            t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.einsum("ij,ij->i", ab, ab), 0.0, 1.0)
            d = np.linalg.norm(p - a - t[:, None] * ab, axis=1)
            best = np.where(ok, np.minimum(best, d), best)
        return best - self.radius

    def mesh(self, ring: int = 40, cap_rings: int = 10) -> TriMesh:
        P = self.path
        tang = np.gradient(P, axis=0)
        tang /= np.linalg.norm(tang, axis=1, keepdims=True)
        # Parallel transport keeps the rings from twisting.
        ref = np.array([1.0, 0.0, 0.0]) if abs(tang[0, 0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        n0 = np.cross(tang[0], ref)
        n0 /= np.linalg.norm(n0)
        normals = [n0]
        for i in range(1, len(P)):
            n = normals[-1] - tang[i] * (normals[-1] @ tang[i])
            normals.append(n / np.linalg.norm(n))
        N = np.array(normals)
        B = np.cross(tang, N)
        phi = np.linspace(0.0, 2 * np.pi, ring, endpoint=False)
        cos, sin = np.cos(phi), np.sin(phi)

        def ring_at(centre, n, b, rad):
            return centre + rad * (cos[:, None] * n + sin[:, None] * b)

        rings = []
        # start cap (hemisphere behind P[0]), then the body, then the end cap.
        lat = np.linspace(0.0, np.pi / 2, cap_rings + 1)[1:-1][::-1]  # from near-pole to equator, exclusive
        for th in lat:
            rings.append(ring_at(P[0] - tang[0] * self.radius * np.sin(th), N[0], B[0], self.radius * np.cos(th)))
        for i in range(len(P)):
            rings.append(ring_at(P[i], N[i], B[i], self.radius))
        for th in lat[::-1]:
            rings.append(ring_at(P[-1] + tang[-1] * self.radius * np.sin(th), N[-1], B[-1], self.radius * np.cos(th)))
        V = np.concatenate(rings + [P[0:1] - tang[0:1] * self.radius, P[-1:] + tang[-1:] * self.radius])
        nr = len(rings)
        faces = []
        j = np.arange(ring)
        jn = (j + 1) % ring
        for r in range(nr - 1):
            a0, a1 = r * ring + j, r * ring + jn
            b0, b1 = (r + 1) * ring + j, (r + 1) * ring + jn
            faces.append(np.stack([a0, a1, b1], 1))
            faces.append(np.stack([a0, b1, b0], 1))
        south, north = nr * ring, nr * ring + 1
        faces.append(np.stack([np.full(ring, south), jn, j], 1))
        last = (nr - 1) * ring
        faces.append(np.stack([np.full(ring, north), last + j, last + jn], 1))
        F = np.concatenate(faces).astype(np.int64)
        mesh = TriMesh(V, F)
        # Make the winding outward (the sweep direction decides it).
        if _signed_volume(mesh) < 0:
            mesh.faces = mesh.faces[:, ::-1].copy()
        return mesh

    def bounds(self, margin: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        pad = self.radius + margin
        return self.path.min(0) - pad, self.path.max(0) + pad


def _signed_volume(mesh: TriMesh) -> float:
    a, b, c = (mesh.vertices[mesh.faces[:, i]] for i in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def slice_mesh(mesh: TriMesh, z: float) -> list[np.ndarray]:
    """Closed polygons where the plane ``z = const`` cuts a watertight mesh.

    Each crossing edge contributes one point (linear interpolation, so the point lies
    exactly on the mesh); each crossing face links its two crossing edges.  Returns
    (n, 3) arrays, without repeating the first point.
    """
    V, F = mesh.vertices, mesh.faces
    above = V[:, 2] >= z
    fa = above[F]
    cross = fa.any(1) & ~fa.all(1)
    if not cross.any():
        return []
    Fc, ac = F[cross], fa[cross]
    edges = np.stack([Fc[:, [0, 1]], Fc[:, [1, 2]], Fc[:, [2, 0]]], axis=1)  # (m, 3, 2)
    crossing = ac != ac[:, [1, 2, 0]]  # exactly two per face
    e = np.sort(edges[crossing].reshape(-1, 2, 2), axis=2)
    keys = e[..., 0] * len(V) + e[..., 1]
    uniq, inv = np.unique(keys.ravel(), return_inverse=True)
    inv = inv.reshape(-1, 2)
    i0, i1 = uniq // len(V), uniq % len(V)
    t = (z - V[i0, 2]) / (V[i1, 2] - V[i0, 2])
    pts = V[i0] + t[:, None] * (V[i1] - V[i0])
    pts[:, 2] = z
    # Each point has exactly two neighbours (one per adjacent crossing face).
    pairs = np.concatenate([inv, inv[:, ::-1]])
    order = np.argsort(pairs[:, 0], kind="stable")
    nb = pairs[order, 1].reshape(-1, 2).tolist()
    seen = np.zeros(len(pts), dtype=bool)
    loops = []
    for start in range(len(pts)):
        if seen[start]:
            continue
        loop = [start]
        seen[start] = True
        prev, cur = -1, start
        while True:
            a, b = nb[cur]
            nxt = a if a != prev else b
            if nxt == start or seen[nxt]:
                break
            loop.append(nxt)
            seen[nxt] = True
            prev, cur = cur, nxt
        if len(loop) >= 3:
            p = pts[loop]
            # Drop zero-length steps (a vertex exactly on the plane makes two edges meet).
            keep = np.ones(len(p), dtype=bool)
            keep[1:] = np.linalg.norm(np.diff(p, axis=0), axis=1) > 1e-9
            loops.append(p[keep])
    return loops
