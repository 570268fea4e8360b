"""Surface mesh of reconstructed points: Delaunay triangulation in image space.

The kept points are triangulated by their left-image pixel positions (the image
is a 2-D parametrisation of the visible surface).  Reconstructed pixels lie on a
regular grid, for which :func:`lattice_delaunay` gives the Delaunay triangles in
linear time; :func:`delaunay_2d` handles arbitrary pixel sets.  Then triangles that bridge a
depth discontinuity are removed: those with an edge longer than ``max_edge_mm``
and those that are thin in 3-D (smallest angle below ``min_angle_deg``) — a
triangle spanning a depth jump is stretched along the viewing ray.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np


@dataclass
class MeshParams:
    """Triangle filters.

    Attributes
    ----------
    max_edge_mm : longest allowed edge (mm); ``None`` → ``max_edge_factor`` × the
        median edge length of the triangulation
    max_edge_factor : see above
    min_angle_deg : smallest allowed interior angle (3-D)
    """

    max_edge_mm: float | None = None
    max_edge_factor: float = 4.0
    min_angle_deg: float = 10.0

    def to_dict(self) -> dict:
        return asdict(self)


def triangle_angles_deg(points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Interior angles (M×3, degrees) of triangles *faces* over *points*."""
    a, b, c = points[faces[:, 0]], points[faces[:, 1]], points[faces[:, 2]]

    def angle(p, q, r):
        u, v = q - p, r - p
        nu, nv = np.linalg.norm(u, axis=1), np.linalg.norm(v, axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            cos = np.einsum("ij,ij->i", u, v) / (nu * nv)
        return np.degrees(np.arccos(np.clip(np.nan_to_num(cos, nan=1.0), -1.0, 1.0)))

    return np.stack([angle(a, b, c), angle(b, c, a), angle(c, a, b)], axis=1)


def delaunay_2d(pixels: np.ndarray) -> np.ndarray:
    """Delaunay triangles (M×3 int32, indices into *pixels*) of 2-D points.

    Uses OpenCV's incremental ``Subdiv2D``, several times faster than Qhull on the
    lattice-like pixel sets of a reconstruction (Qhull struggles with their many
    co-circular points).  Duplicate points keep the first index.
    """
    import cv2

    P = np.asarray(pixels, dtype=np.float64)
    if len(P) < 3:
        return np.zeros((0, 3), np.int32)
    lo, hi = P.min(axis=0), P.max(axis=0)
    pad = 1.0 + 0.01 * float(np.max(hi - lo))
    subdiv = cv2.Subdiv2D(
        (
            int(np.floor(lo[0] - pad)),
            int(np.floor(lo[1] - pad)),
            int(np.ceil(hi[0] - lo[0] + 2 * pad)) + 1,
            int(np.ceil(hi[1] - lo[1] + 2 * pad)) + 1,
        )
    )
    P32 = P.astype(np.float32)
    subdiv.insert(P32)  # type: ignore[call-overload]  # the stubs know only the one-point form
    tri = np.asarray(subdiv.getTriangleList(), dtype=np.float32).reshape(-1, 3, 2)
    if not len(tri):
        return np.zeros((0, 3), np.int32)
    # Map triangle corners back to input indices; Subdiv2D's outer bounding vertices match nothing.
    keys = P32.view(np.uint32).astype(np.uint64)
    key_in = (keys[:, 0] << np.uint64(32)) | keys[:, 1]
    order = np.argsort(key_in, kind="stable")
    sorted_keys = key_in[order]
    tk = tri.reshape(-1, 2).view(np.uint32).astype(np.uint64)
    key_t = (tk[:, 0] << np.uint64(32)) | tk[:, 1]
    pos = np.clip(np.searchsorted(sorted_keys, key_t), 0, len(sorted_keys) - 1)
    found = sorted_keys[pos] == key_t
    idx = order[pos].reshape(-1, 3)
    ok = found.reshape(-1, 3).all(axis=1)
    return idx[ok].astype(np.int32)


def lattice_delaunay(pixels: np.ndarray, step: float) -> np.ndarray:
    """Delaunay triangles of points on a square lattice of spacing *step*, up to one cell in size.

    Every lattice cell with four kept corners gives two triangles, one with three
    kept corners gives one.  Each such triangle's circumcircle is its cell's
    circumcircle, which holds no other lattice point, so all of them are Delaunay
    triangles of the kept points and together form part of one Delaunay
    triangulation (the diagonal of a full cell is a free choice: its four corners are
    co-circular).  The Delaunay triangles left out are those bridging holes wider
    than a cell.  Linear time, no incremental insertion.
    """
    P = np.asarray(pixels, dtype=float)
    if len(P) < 3:
        return np.zeros((0, 3), np.int32)
    origin = np.array([P[:, 0].min(), P[:, 1].min()])  # per column: reductions along axis 0 are slow
    ij = np.rint((P - origin) / step).astype(np.int64)
    if not np.allclose(ij * step + origin, P, atol=1e-6 * step):
        raise ValueError("pixels are not on a lattice with this step")
    cols, rows = int(ij[:, 0].max()) + 2, int(ij[:, 1].max()) + 2
    ids = np.full((rows, cols), -1, dtype=np.int64)
    ids[ij[:, 1], ij[:, 0]] = np.arange(len(P))
    a, b = ids[:-1, :-1].ravel(), ids[:-1, 1:].ravel()  # top-left, top-right
    c, d = ids[1:, :-1].ravel(), ids[1:, 1:].ravel()  # bottom-left, bottom-right
    ha, hb, hc, hd = a >= 0, b >= 0, c >= 0, d >= 0
    tris = [
        np.stack([a, b, d], 1)[ha & hb & hd],  # full cells: diagonal a–d, both halves
        np.stack([a, d, c], 1)[ha & hc & hd],
        np.stack([a, b, c], 1)[ha & hb & hc & ~hd],  # three corners: the one triangle they span
        np.stack([b, d, c], 1)[hb & hc & hd & ~ha],
    ]
    return np.concatenate(tris).astype(np.int32)


def _sq_norm(d: np.ndarray) -> np.ndarray:
    """``(d**2).sum(1)`` of an (M, 3) array, the same sums, column by column (an axis-1 reduction is ~10x slower)."""
    x, y, z = d[:, 0], d[:, 1], d[:, 2]
    return x * x + y * y + z * z


def _face_the_camera(points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Order each triangle so its normal points toward the camera at the origin."""
    a, b, c = points[faces[:, 0]], points[faces[:, 1]], points[faces[:, 2]]
    u, v = b - a, c - a
    n = np.stack(
        [
            u[:, 1] * v[:, 2] - u[:, 2] * v[:, 1],
            u[:, 2] * v[:, 0] - u[:, 0] * v[:, 2],
            u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0],
        ],
        1,
    )
    away = np.einsum("ij,ij->i", n, a) > 0  # n: np.cross's own products, without its generic set-up
    faces = faces.copy()
    faces[away, 1], faces[away, 2] = faces[away, 2], faces[away, 1].copy()
    return faces


def triangulate_image_points(
    pixels: np.ndarray, points: np.ndarray, params: MeshParams | None = None, *, grid_step: float | None = None
) -> tuple[np.ndarray, dict]:
    """Delaunay triangles (M×3 int32) of *pixels* (N×2), filtered by the 3-D shape over *points* (N×3).

    With *grid_step* (the pixels lie on a square lattice of that spacing, as in
    :func:`~ralpmr.stereo.reconstruct.reconstruct_stereo`) the triangulation is
    :func:`lattice_delaunay`; otherwise :func:`delaunay_2d`.  Triangles are wound
    so their normals face the camera (origin of *points*).

    Returns the faces and ``{"delaunay", "dropped_long", "dropped_thin", "max_edge_mm"}``.
    """
    params = params or MeshParams()
    faces = delaunay_2d(pixels) if grid_step is None else lattice_delaunay(pixels, grid_step)
    if not len(faces):
        return faces, {"delaunay": 0, "dropped_long": 0, "dropped_thin": 0, "max_edge_mm": None}
    P = np.asarray(points, float)
    a, b, c = P[faces[:, 0]], P[faces[:, 1]], P[faces[:, 2]]
    e2 = np.stack([_sq_norm(b - a), _sq_norm(c - b), _sq_norm(a - c)], axis=1)
    e2.sort(axis=1)
    limit = (
        params.max_edge_mm if params.max_edge_mm is not None else params.max_edge_factor * float(np.sqrt(np.median(e2)))
    )
    long_ = e2[:, 2] > limit * limit
    # The smallest angle faces the shortest edge (law of cosines; no arccos needed).
    with np.errstate(invalid="ignore", divide="ignore"):
        cos_min = (e2[:, 1] + e2[:, 2] - e2[:, 0]) / (2.0 * np.sqrt(e2[:, 1] * e2[:, 2]))
    thin = ~(cos_min <= np.cos(np.radians(params.min_angle_deg)))  # degenerate (NaN) counts as thin
    keep = ~long_ & ~thin
    info = {
        "delaunay": int(len(faces)),
        "dropped_long": int(long_.sum()),
        "dropped_thin": int((thin & ~long_).sum()),
        "max_edge_mm": float(limit),
    }
    return _face_the_camera(P, faces[keep]), info


def image_uv(pixels: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    """Texture coordinates in glTF's convention (origin top-left): ``u = (x + 0.5) / w``, ``v = (y + 0.5) / h``."""
    w, h = image_size
    return np.stack([(pixels[:, 0] + 0.5) / w, (pixels[:, 1] + 0.5) / h], axis=1)
