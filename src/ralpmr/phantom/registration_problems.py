"""Registration problems with known answers, for the registration's tests and benchmark.

:func:`make_problem`: a prostate-like closed surface (patient LPS mm) in front of a pinhole camera
near the RALP view prior; the z-buffer of dense surface samples (optionally with the tissue around
the gland) gives the "stereo" points and pixels, with noise and outliers added.
:func:`phantom_problem`: the same from a phantom's ``truth/`` folder (:func:`ralpmr.phantom.make_phantom`).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from ..geometry import vertex_normals
from ..transforms import R_LPS_TO_CAMERA_PRIOR, apply_transform, make_transform, rotation_from_euler_deg


def perturb_transform(
    T: np.ndarray, pivot_cam: np.ndarray, rotation_deg: float, translation_mm: float, rng
) -> np.ndarray:
    """*T* turned by *rotation_deg* about a random axis through *pivot_cam*, shifted by *translation_mm*."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    Rd = Rotation.from_rotvec(np.radians(rotation_deg) * axis).as_matrix()
    c = np.asarray(pivot_cam, dtype=float)
    D = make_transform(Rd, c - Rd @ c + translation_mm * direction)
    return D @ np.asarray(T, dtype=float)


def _fibonacci_sphere(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    theta = np.pi * (1 + 5**0.5) * i
    return np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], axis=1)


def prostate_like_mesh(
    semi_axes=(22.0, 15.0, 17.0),
    exponent: float = 0.8,
    taper: float = 0.25,
    bumps: float = 0.06,
    n_vertices: int = 4000,
    seed: int = 0,
):
    """A chestnut-like closed surface centred at 0 in LPS: (vertices, faces, vertex normals).

    Semi-axes left-right, anterior-posterior, superior-inferior (mm); narrower towards the apex by
    *taper*, flattened posteriorly, with low-frequency *bumps*.
    """
    rng = np.random.default_rng(seed)
    u = _fibonacci_sphere(n_vertices)
    faces = ConvexHull(u).simplices
    a, b, c = semi_axes
    e = 2.0 / exponent
    F = (np.abs(u[:, 0] / a) ** e + np.abs(u[:, 1] / b) ** e + np.abs(u[:, 2] / c) ** e) ** (1.0 / e)
    r = 1.0 / F
    # Low-frequency bumps: a few random plane waves on the sphere.
    k = rng.normal(size=(4, 3)) * 1.5
    ph = rng.uniform(0, 2 * np.pi, 4)
    r = r * (1.0 + bumps * np.sum(np.sin(u @ k.T + ph), axis=1) / 2.0)
    v = u * r[:, None]
    # Apex taper (narrower inferiorly) and a flatter posterior face (towards the rectum).
    v[:, 0] *= 1.0 + taper * (v[:, 2] / c)
    v[:, 1] = np.where(v[:, 1] > 0, 0.7 * v[:, 1], v[:, 1])
    # Consistent outward winding.
    tri = v[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    flip = np.einsum("ij,ij->i", fn, tri.mean(axis=1)) < 0
    faces[flip] = faces[flip][:, ::-1]
    fn[flip] *= -1
    vn = np.zeros_like(v)
    for j in range(3):
        np.add.at(vn, faces[:, j], fn)
    vn /= np.linalg.norm(vn, axis=1, keepdims=True)
    return v, faces, vn


def sample_mesh(vertices, faces, normals, n: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """Area-uniform random samples on a triangle mesh with interpolated normals."""
    tri = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    f = rng.choice(len(faces), n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    w = np.stack([1 - s, s * (1 - r2), s * r2], axis=1)
    p = np.einsum("nk,nki->ni", w, vertices[faces[f]])
    nn = np.einsum("nk,nki->ni", w, normals[faces[f]])
    nn /= np.linalg.norm(nn, axis=1, keepdims=True)
    return p, nn


def _zbuffer(z: np.ndarray, uv: np.ndarray, image_size, pixel_step: int) -> np.ndarray:
    """Indices of the nearest point in each visible cell of a coarse pixel grid."""
    w, h = image_size
    ij = np.floor(uv / pixel_step).astype(int)
    ok = (ij[:, 0] >= 0) & (ij[:, 1] >= 0) & (ij[:, 0] < w // pixel_step) & (ij[:, 1] < h // pixel_step)
    key = ij[ok, 1] * (w // pixel_step) + ij[ok, 0]
    order = np.lexsort((z[ok], key))
    key_s = key[order]
    first = np.r_[True, key_s[1:] != key_s[:-1]]
    return np.flatnonzero(ok)[order[first]]


def make_problem(
    seed: int = 0,
    *,
    noise_mm: float = 1.0,
    outlier_fraction: float = 0.2,
    background: bool = True,
    view_jitter_deg: float = 10.0,
    depth_mm: float = 75.0,
    n_model: int = 4000,
    image_size=(1280, 1024),
    focal_px: float = 1100.0,
    pixel_step: int = 4,
) -> dict:
    """A registration problem with its truth: ``model_points, model_normals`` (LPS, an independent
    sampling), ``data_points, data_pixels`` (camera mm / px, with noise and outliers), ``image_size, K,
    T_true, tumour_mri, center_mri, is_outlier, on_gland``.
    """
    rng = np.random.default_rng(seed)
    v, f, vn = prostate_like_mesh(seed=seed)
    center = np.array([5.0, 30.0, -40.0]) + rng.normal(scale=5.0, size=3)  # somewhere in the pelvis, LPS
    v_lps, model_n = v + center, vn
    jitter = rotation_from_euler_deg(*rng.uniform(-view_jitter_deg, view_jitter_deg, 3))
    R = jitter @ R_LPS_TO_CAMERA_PRIOR
    target = np.array([rng.uniform(-4, 4), rng.uniform(-4, 4), depth_mm + rng.uniform(-5, 5)])
    T_true = make_transform(R, target - R @ center)

    model_points, model_normals = sample_mesh(v_lps, f, model_n, n_model, rng)
    dense, _ = sample_mesh(v_lps, f, model_n, 150000, rng)
    cam = apply_transform(T_true, dense)
    w, h = image_size
    K = np.array([[focal_px, 0, w / 2.0], [0, focal_px, h / 2.0], [0, 0, 1.0]])
    pts = [cam]
    if background:
        # Tissue around the gland: a gently tilted surface at the depth of the gland centre.
        gx, gy = np.meshgrid(np.linspace(-60, 60, 300), np.linspace(-50, 50, 250))
        gz = target[2] + 0.08 * gx - 0.05 * gy + 1.5 * np.sin(gx / 9.0) * np.cos(gy / 11.0)
        pts.append(
            np.stack([gx.ravel() * gz.ravel() / target[2], gy.ravel() * gz.ravel() / target[2], gz.ravel()], axis=1)
        )
    allp = np.concatenate(pts)
    label = np.concatenate([np.ones(len(cam), bool)] + [np.zeros(len(p), bool) for p in pts[1:]])
    uv = allp[:, :2] / allp[:, 2:3] * focal_px + np.array([w / 2.0, h / 2.0])
    sel = _zbuffer(allp[:, 2], uv, (w, h), pixel_step)
    data = allp[sel]
    pix = uv[sel]
    on_gland = label[sel]
    data = data + rng.normal(scale=noise_mm, size=data.shape)
    n_out = int(round(outlier_fraction / max(1e-9, 1 - outlier_fraction) * len(data)))
    if n_out:
        lo, hi = data.min(axis=0) - 10, data.max(axis=0) + 10
        out = rng.uniform(lo, hi, size=(n_out, 3))
        out_pix = out[:, :2] / out[:, 2:3] * focal_px + np.array([w / 2.0, h / 2.0])
        data = np.concatenate([data, out])
        pix = np.concatenate([pix, out_pix])
        on_gland = np.concatenate([on_gland, np.zeros(n_out, bool)])
    is_outlier = np.zeros(len(data), bool)
    if n_out:
        is_outlier[-n_out:] = True
    # A "tumour" inside the gland, off-centre (posterior-lateral, as most lesions are).
    tumour = center + np.array([-9.0, 6.0, -3.0])
    return {
        "model_points": model_points,
        "model_normals": model_normals,
        "data_points": data,
        "data_pixels": pix,
        "image_size": image_size,
        "K": K,
        "T_true": T_true,
        "tumour_mri": tumour,
        "center_mri": center,
        "is_outlier": is_outlier,
        "on_gland": on_gland,
    }


def phantom_problem(
    phantom_dir,
    seed: int = 0,
    *,
    noise_mm: float = 1.0,
    outlier_fraction: float = 0.2,
    pixel_step: int = 4,
    context_organs=(),
) -> dict:
    """A registration problem from a phantom's truth (``ralpmr.phantom.make_phantom`` output).

    The true left depth map back-projected every *pixel_step* pixels, with noise and outliers; the
    model the true prostate mesh.  Keys as :func:`make_problem`'s.
    """
    import json
    from pathlib import Path

    import cv2

    from ..io.calibration import StereoCalibration

    root = Path(phantom_dir)
    truth = json.loads((root / "truth" / "truth.json").read_text())
    calib = StereoCalibration.from_dict(truth["calibration"])
    depth = np.load(root / "truth" / "depth_left.npy")
    mesh = np.load(root / "truth" / "meshes" / "prostate.npz")
    rng = np.random.default_rng(seed)
    h, w = depth.shape
    v, u = np.mgrid[0:h:pixel_step, 0:w:pixel_step]
    z = depth[v, u].ravel().astype(float)
    uv = np.stack([u.ravel(), v.ravel()], 1).astype(float)
    ok = np.isfinite(z)
    uv, z = uv[ok], z[ok]
    xy = cv2.undistortPoints(uv.reshape(-1, 1, 2), calib.left.K, calib.left.dist).reshape(-1, 2)
    data = np.column_stack([xy * z[:, None], z]) + rng.normal(scale=noise_mm, size=(len(z), 3))
    pix = uv
    n_out = int(round(outlier_fraction / max(1e-9, 1 - outlier_fraction) * len(data)))
    is_outlier = np.zeros(len(data) + n_out, bool)
    if n_out:
        lo, hi = np.percentile(data, 2, axis=0) - 10, np.percentile(data, 98, axis=0) + 10
        out = rng.uniform(lo, hi, size=(n_out, 3))
        K = calib.left.K
        out_pix = np.column_stack(
            [K[0, 0] * out[:, 0] / out[:, 2] + K[0, 2], K[1, 1] * out[:, 1] / out[:, 2] + K[1, 2]]
        )
        data = np.concatenate([data, out])
        pix = np.concatenate([pix, out_pix])
        is_outlier[-n_out:] = True
    V, F = mesh["vertices"].astype(float), mesh["faces"]
    ctx_p, ctx_n = [], []
    for organ in context_organs:
        cm = np.load(root / "truth" / "meshes" / f"{organ}.npz")
        cv_, cf = cm["vertices"].astype(float), cm["faces"]
        ctx_p.append(cv_)
        ctx_n.append(vertex_normals(cv_, cf))
    return {
        "context_points": np.concatenate(ctx_p) if ctx_p else None,
        "context_normals": np.concatenate(ctx_n) if ctx_n else None,
        "model_points": V,
        "model_normals": vertex_normals(V, F),
        "data_points": data,
        "data_pixels": pix,
        "image_size": tuple(calib.image_size),
        "K": calib.left.K,
        "T_true": np.asarray(truth["T_mri_to_camera"]),
        "tumour_mri": np.asarray(truth["tumor_centroid_mri"]),
        "center_mri": np.asarray(truth["prostate_center_mri"]),
        "is_outlier": is_outlier,
    }


def add_front_bump(problem: dict, height_mm: float = 1.5, width_mm: float = 8.0):
    """Push the problem's gland data (within 2 mm of the true surface) along the normal by a Gaussian
    bump centred on the model point nearest the camera: ``(data_points, bump(points_mri), front_mri)``.
    """
    from scipy.spatial import cKDTree

    m, n, T = problem["model_points"], problem["model_normals"], problem["T_true"]
    front = m[np.argmin(apply_transform(T, m)[:, 2])]

    def bump(x):
        return height_mm * np.exp(-np.sum((np.asarray(x) - front) ** 2, axis=1) / (2 * width_mm**2))

    d = np.array(problem["data_points"], dtype=float)
    dist, j = cKDTree(m).query((d - T[:3, 3]) @ T[:3, :3])
    on = dist < 2.0
    d[on] += bump(m[j[on]])[:, None] * (n[j[on]] @ T[:3, :3].T)
    return d, bump, front
