"""Poisson meshing of contoured structures the star-shaped hybrid model cannot represent.

The route of the RALP mixed-reality paper (Shape Modelling, last paragraph):

1. an image-space volume ``L × B × D`` — in-plane pixels × the ``D`` contoured
   slices — holding 0 inside a contour and the in-plane distance to the contour
   elsewhere;
2. an isosurface of that volume (marching cubes), whose normals give the
   normals at the contour points;
3. the contour points and normals mapped from image space to metric space
   (normals with the inverse-transpose of the anisotropic scaling);
4. Open3D screened Poisson reconstruction, trimmed to the contours' extent:
   low-density vertices (a small quantile) go, and so does anything beyond
   the end caps along the slice axis or outside the in-plane bounding box.

Both ends are closed half a slice beyond the end contours (where, on average,
the structure ends): the end ring is repeated there and the end slice's
interior added as a flat cap, so Poisson gets a closed, well-posed boundary
instead of rounding off inside the end contours.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..io.rtstruct import contour_normal, contour_planes


@dataclass
class SliceFrame:
    """An orthonormal slice frame: in-plane axes ``e1``, ``e2`` and the slice normal ``n`` (world mm)."""

    e1: np.ndarray
    e2: np.ndarray
    n: np.ndarray

    @classmethod
    def from_normal(cls, normal) -> SliceFrame:
        n = np.asarray(normal, float)
        n = n / np.linalg.norm(n)
        ref = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        e1 = ref - (ref @ n) * n
        e1 /= np.linalg.norm(e1)
        return cls(e1, np.cross(n, e1), n)

    def project(self, points: np.ndarray) -> np.ndarray:
        p = np.asarray(points, float)
        return np.column_stack([p @ self.e1, p @ self.e2, p @ self.n])


def _fill(shape, polygons_px) -> np.ndarray:
    """Even-odd fill of polygons given in (column, row) pixel coordinates (inner rings make holes)."""
    from matplotlib.path import Path as PolyPath

    mask = np.zeros(shape, dtype=bool)
    for poly in polygons_px:
        poly = np.asarray(poly, float)
        c0, r0 = np.maximum(np.floor(poly.min(axis=0)).astype(int), 0)
        c1, r1 = np.minimum(np.ceil(poly.max(axis=0)).astype(int) + 1, [shape[1], shape[0]])
        if c1 <= c0 or r1 <= r0:
            continue
        cc, rr = np.meshgrid(np.arange(c0, c1), np.arange(r0, r1))
        # a pixel is inside when its centre is (as skimage.draw.polygon), tested only within the bounding box
        inside = PolyPath(poly).contains_points(np.column_stack([cc.ravel(), rr.ravel()])).reshape(cc.shape)
        mask[r0:r1, c0:c1] ^= inside
    return mask


def contour_distance_volume(contours, frame: SliceFrame, pixel_mm: float, margin_px: int = 6):
    """The ``D × B × L`` in-plane distance volume of the paper (pixels), with its geometry.

    Returns
    -------
    volume : (D, B, L) float32
        0 inside, in-plane distance (pixels) to the region elsewhere.
    geometry : dict
        ``origin`` (s0, t0) mm, ``pixel_mm``, ``planes`` (slice offsets along n, mm),
        ``slice_of`` (plane index of each contour).
    """
    from scipy.ndimage import distance_transform_edt

    planes = np.asarray(contour_planes(contours, frame.n))
    proj = [frame.project(c) for c in contours]
    slice_of = [int(np.argmin(np.abs(planes - p[:, 2].mean()))) for p in proj]
    allp = np.vstack(proj)
    s0 = allp[:, 0].min() - margin_px * pixel_mm
    t0 = allp[:, 1].min() - margin_px * pixel_mm
    L = int(np.ceil((allp[:, 0].max() - s0) / pixel_mm)) + margin_px + 1
    B = int(np.ceil((allp[:, 1].max() - t0) / pixel_mm)) + margin_px + 1
    volume = np.empty((len(planes), B, L), dtype=np.float32)
    for k in range(len(planes)):
        polys = [
            np.column_stack([(p[:, 0] - s0) / pixel_mm, (p[:, 1] - t0) / pixel_mm])
            for p, sk in zip(proj, slice_of)
            if sk == k
        ]
        mask = _fill((B, L), polys)
        volume[k] = distance_transform_edt(~mask) if mask.any() else np.float32(L + B)
    return volume, {"origin": (s0, t0), "pixel_mm": pixel_mm, "planes": planes, "slice_of": slice_of}


@dataclass(frozen=True)
class _ImageSpace:
    """The padded image-space volume's axes (k, row, col) -> world mm, for points and normals."""

    frame: SliceFrame
    origin: tuple[float, float]
    pixel_mm: float
    ext_k: np.ndarray  # padded index k <-> plane k - 1
    ext_w: np.ndarray

    @classmethod
    def of(cls, frame: SliceFrame, geo: dict, pixel_mm: float, step: float) -> _ImageSpace:
        planes = geo["planes"]
        ext_w = np.concatenate([[planes[0] - step], planes, [planes[-1] + step]])
        return cls(frame, geo["origin"], pixel_mm, np.arange(len(planes) + 2, dtype=float), ext_w)

    def to_world(self, kji: np.ndarray) -> np.ndarray:
        k, row, col = kji[:, 0], kji[:, 1], kji[:, 2]
        w = np.interp(k, self.ext_k, self.ext_w)
        s = self.origin[0] + col * self.pixel_mm
        t = self.origin[1] + row * self.pixel_mm
        return s[:, None] * self.frame.e1 + t[:, None] * self.frame.e2 + w[:, None] * self.frame.n

    def normals_world(self, kji: np.ndarray, g: np.ndarray) -> np.ndarray:
        # image → metric is diag(Δw/Δk, px, px) along (k, row, col): normals scale by the inverse.
        dwdk = np.gradient(self.ext_w)[np.clip(np.round(kji[:, 0]).astype(int), 0, len(self.ext_w) - 1)]
        nk, nr, nc = g[:, 0] / dwdk, g[:, 1] / self.pixel_mm, g[:, 2] / self.pixel_mm
        n = nc[:, None] * self.frame.e1 + nr[:, None] * self.frame.e2 + nk[:, None] * self.frame.n
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def _contour_points_image(contours, frame: SliceFrame, geo: dict, pixel_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Contour points in padded image space (k, row, col), and the slice index of each."""
    s0, t0 = geo["origin"]
    img_pts_per_slice, on_plane_per_slice = [], []
    for c, k in zip(contours, geo["slice_of"]):
        p = frame.project(c)
        img_pts_per_slice.append(
            np.column_stack([np.full(len(p), k + 1.0), (p[:, 1] - t0) / pixel_mm, (p[:, 0] - s0) / pixel_mm])
        )
        on_plane_per_slice.append(np.full(len(p), k))
    return np.vstack(img_pts_per_slice), np.concatenate(on_plane_per_slice)


def _oriented_points(
    contours, frame: SliceFrame, volume, geo: dict, pixel_mm: float, iso_level: float, add_isosurface_points: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Oriented points (world mm) for the Poisson solve: contours with isosurface normals, and end caps."""
    from scipy.ndimage import gaussian_filter, map_coordinates
    from scipy.spatial import cKDTree
    from skimage.measure import marching_cubes

    planes = geo["planes"]
    D = len(planes)
    space = _ImageSpace.of(frame, geo, pixel_mm, float(np.median(np.diff(planes))))
    # Edge-pad one slice at each end: gradients at the end contours stay one-sided estimates.
    padded = np.pad(volume, ((1, 1), (0, 0), (0, 0)), mode="edge")
    verts, _, _, _ = marching_cubes(padded, level=iso_level)
    # Gradients of a lightly smoothed field: the raw distance map is flat inside the contour.
    grads = np.stack(np.gradient(gaussian_filter(padded, sigma=(0.0, 1.0, 1.0))), axis=0)  # d/d(k, row, col)
    # Contour points in image space (k, row, col) and their isosurface normals (nearest isosurface vertex).
    img_pts, on_plane = _contour_points_image(contours, frame, geo, pixel_mm)
    iso_grad = np.stack([map_coordinates(grads[a], verts.T, order=1) for a in range(3)], axis=1)
    _, nearest = cKDTree(verts).query(img_pts)
    contour_grad = iso_grad[nearest]
    pts_parts = [img_pts]
    grad_parts = [contour_grad]
    if add_isosurface_points:
        between = (verts[:, 0] > 1.0) & (verts[:, 0] < D)
        pts_parts.append(verts[between])
        grad_parts.append(iso_grad[between])
    # Close both ends half a slice beyond the end contours (where, on average, the organ ends):
    # the end rings continue as a short wall, then a flat cap of the end slice's interior.
    sub = max(1, int(round(0.5 / pixel_mm)))
    for k_end, k_cap, sign in ((0, 0.5, -1.0), (D - 1, D + 0.5, 1.0)):
        ring = on_plane == k_end
        pts_parts.append(np.column_stack([np.full(int(ring.sum()), k_cap), img_pts[ring, 1:]]))
        grad_parts.append(contour_grad[ring])
        rr, cc = np.nonzero(volume[k_end][::sub, ::sub] == 0)
        cap = np.column_stack([np.full(len(rr), k_cap), rr * sub, cc * sub]).astype(float)
        pts_parts.append(cap)
        grad_parts.append(np.tile([sign, 0.0, 0.0], (len(cap), 1)))
    pts_img = np.vstack(pts_parts)
    grad_img = np.vstack(grad_parts)
    keep = np.linalg.norm(grad_img, axis=1) > 1e-6
    return space.to_world(pts_img[keep]), space.normals_world(pts_img[keep], grad_img[keep])


def _poisson_trimmed(
    pts_w, nrm_w, contours, frame: SliceFrame, planes, depth: int, density_quantile: float
) -> tuple[np.ndarray, np.ndarray]:
    """Open3D's Poisson surface of the oriented points, trimmed to the contours' extent and density."""
    import open3d as o3d

    step = float(np.median(np.diff(planes)))
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts_w))
    pcd.normals = o3d.utility.Vector3dVector(nrm_w)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        # one thread: the threaded solve sums in a varying order, so the same contours gave other meshes on
        # every run (pre-op not reproducible); single-threaded cost nothing measurable (6.0-6.8 s per pre-op both)
        mesh, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
            pcd, depth=depth, scale=1.2, linear_fit=True, n_threads=1
        )
    v = np.asarray(mesh.vertices)
    density = np.asarray(dens)
    proj = frame.project(v)
    cp = frame.project(np.vstack(contours))
    margin = 2.0
    drop = density < np.quantile(density, density_quantile)
    drop |= (proj[:, 2] < planes[0] - 0.75 * step) | (proj[:, 2] > planes[-1] + 0.75 * step)
    for a in (0, 1):
        drop |= (proj[:, a] < cp[:, a].min() - margin) | (proj[:, a] > cp[:, a].max() + margin)
    mesh.remove_vertices_by_mask(drop)
    mesh.remove_degenerate_triangles()
    mesh.remove_unreferenced_vertices()
    return np.asarray(mesh.vertices).copy(), np.asarray(mesh.triangles).astype(np.int64).copy()


def poisson_mesh(
    contours: list[np.ndarray],
    *,
    normal=None,
    pixel_mm: float = 0.25,
    depth: int = 8,
    density_quantile: float = 0.005,
    iso_level: float = 0.5,
    add_isosurface_points: bool = False,
) -> tuple[np.ndarray, np.ndarray, dict]:
    """Mesh a structure from its planar contours by isosurface normals + Poisson reconstruction.

    Parameters
    ----------
    contours
        Closed planar contours, each ``(N_i, 3)`` world (LPS) mm, on at least 2 slices.
    normal
        Slice normal (world); default: estimated from the contours.
    pixel_mm
        In-plane pixel size of the image-space volume.
    depth
        Octree depth of the Poisson solve.
    density_quantile
        Vertices whose Poisson density is below this quantile are trimmed.
    iso_level
        Isosurface level in pixels (the contour itself is at ~0.5 px of the distance map).
    add_isosurface_points
        Also give Poisson the isosurface vertices between slices.  Off by default:
        the isosurface interpolates linearly between slices, which pulls branching
        shapes (two-lobed seminal vesicles) off their true surface; the paper's
        route (contour points only) measured better on the phantom.

    Returns
    -------
    vertices, faces, info
        Mesh in world mm and diagnostics (``n_oriented_points``, ``n_slices``).
    """
    contours = [np.asarray(c, float) for c in contours if len(c) >= 3]
    if not contours:
        raise ValueError("no contours to mesh")
    frame = SliceFrame.from_normal(contour_normal(contours) if normal is None else normal)
    volume, geo = contour_distance_volume(contours, frame, pixel_mm)
    planes = geo["planes"]
    if len(planes) < 2:
        raise ValueError("Poisson meshing needs contours on at least 2 slices")
    pts_w, nrm_w = _oriented_points(contours, frame, volume, geo, pixel_mm, iso_level, add_isosurface_points)
    vertices, faces = _poisson_trimmed(pts_w, nrm_w, contours, frame, planes, depth, density_quantile)
    if len(faces) == 0:
        raise ValueError("Poisson reconstruction left no surface after trimming")
    step = float(np.median(np.diff(planes)))
    return vertices, faces, {"n_oriented_points": int(len(pts_w)), "n_slices": int(len(planes)), "slice_step_mm": step}
