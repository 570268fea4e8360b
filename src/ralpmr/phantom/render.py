"""Ray-cast stereo endoscope views of the phantom's anatomy.

Every pixel centre's ray is found by undistorting the pixel through the true
calibration (so the distorted pinhole model is honoured exactly), and cast with
open3d's ``RaycastingScene`` against the organ meshes and the tissue bed.  The left
view's ray parameter is the true depth (rays are ``(x, y, 1)``).  Shading: Lambert
and Blinn–Phong specular from a light at the endoscope tip, inverse-square falloff,
a solid tissue texture evaluated at the 3D hit point in patient coordinates (so both
views agree), organ tints, vignetting, lens blur and sensor noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import o3d_tensor, raycasting_scene, vertex_normals
from ..io.calibration import CameraIntrinsics, StereoCalibration
from ..transforms import apply_transform, invert_transform
from .camera import pixel_ray_grid
from .shapes import TriMesh
from .texture import TissueTexture

#: Linear-RGB albedo per surface (organ key or ``tissue``).
ALBEDO = {
    "tissue": (0.80, 0.60, 0.36),
    "prostate": (0.78, 0.46, 0.40),
    "bladder": (0.82, 0.62, 0.52),
    "seminal_vesicles": (0.78, 0.60, 0.45),
    "rectum": (0.66, 0.40, 0.34),
    "urethra": (0.86, 0.74, 0.70),
    "nvb_left": (0.62, 0.24, 0.24),
    "nvb_right": (0.62, 0.24, 0.24),
    "tumor_1": (0.75, 0.40, 0.38),
}
VESSEL_RGB = np.array([0.50, 0.05, 0.06])
SHININESS = {"tissue": 18.0}
SPECULAR = {"tissue": 0.18}
#: Surgical-scene materials by name prefix (``ralpmr.phantom.surgical``): albedo, specular
#: strength, shininess and how much of the tissue texture shows (metal: almost none).
PREFIX_MATERIALS = {
    "instrument_1_shaft": ((0.30, 0.30, 0.32), 1.4, 60.0, 0.08),
    "instrument_2_shaft": ((0.30, 0.30, 0.32), 1.4, 60.0, 0.08),
    "instrument": ((0.62, 0.62, 0.64), 1.8, 80.0, 0.08),
    "fat": ((0.95, 0.80, 0.36), 0.30, 30.0, 0.45),
}


def material(name: str) -> tuple[tuple[float, float, float], float, float, float]:
    """``(albedo, specular, shininess, texture_gain)`` of a rendered surface."""
    for prefix, mat in PREFIX_MATERIALS.items():
        if name.startswith(prefix):
            return mat
    return ALBEDO.get(name, (0.7, 0.5, 0.45)), SPECULAR.get(name, 0.35), SHININESS.get(name, 45.0), 1.0


@dataclass
class SceneMesh:
    """All surfaces merged into one mesh in the left camera frame, with a per-face surface label."""

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray  # per-vertex, unit
    face_label: np.ndarray  # index into names
    names: list[str]


def build_scene(meshes: dict[str, TriMesh], T_mri_to_camera: np.ndarray) -> SceneMesh:
    names = list(meshes)
    Vs, Fs, Ns, labels = [], [], [], []
    off = 0
    for i, name in enumerate(names):
        m = meshes[name]
        V = apply_transform(T_mri_to_camera, m.vertices)
        Vs.append(V)
        Fs.append(m.faces + off)
        Ns.append(vertex_normals(V, m.faces))
        labels.append(np.full(len(m.faces), i, dtype=np.int32))
        off += len(V)
    return SceneMesh(np.concatenate(Vs), np.concatenate(Fs), np.concatenate(Ns), np.concatenate(labels), names)


class RayCaster:
    """open3d ray casting against a :class:`SceneMesh`."""

    def __init__(self, scene: SceneMesh):
        self.mesh = scene
        self._scene = raycasting_scene(scene.vertices.astype(np.float32), scene.faces.astype(np.uint32))

    def cast(self, origin: np.ndarray, directions: np.ndarray) -> dict:
        """Cast rays ``origin + t d``; returns ``t`` (inf on a miss), ``face`` (-1), ``uv`` barycentrics."""

        d = np.asarray(directions, np.float32).reshape(-1, 3)
        rays = np.concatenate([np.broadcast_to(np.asarray(origin, np.float32), d.shape), d], axis=1)
        ans = self._scene.cast_rays(o3d_tensor(np.ascontiguousarray(rays)))
        t = ans["t_hit"].numpy().astype(np.float64)
        face = ans["primitive_ids"].numpy().astype(np.int64)
        face[~np.isfinite(t)] = -1
        return {"t": t, "face": face, "uv": ans["primitive_uvs"].numpy().astype(np.float64)}


def refine_hits(scene: SceneMesh, origin: np.ndarray, directions: np.ndarray, face: np.ndarray) -> np.ndarray:
    """Exact (float64) ray–plane parameter for rays whose hit face is known; NaN on misses.

    open3d works in float32; intersecting again with the hit triangle's plane in
    float64 makes the truth depth exact to ~1e-9 mm rather than ~1e-5 mm.
    """
    V, F = scene.vertices, scene.faces
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    offset = np.einsum("ij,ij->i", n, V[F[:, 0]] - origin)  # plane: n . (x - origin) = offset
    t = np.full(len(face), np.nan)
    ok = face >= 0
    f = face[ok]
    d = directions[ok]
    nf = n[f]
    t[ok] = offset[f] / (nf[:, 0] * d[:, 0] + nf[:, 1] * d[:, 1] + nf[:, 2] * d[:, 2])
    return t


def camera_rays(calib: StereoCalibration, which: str, grid: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Origin (3,) and directions (h*w, 3) of every pixel-centre ray of *which* camera, in the left frame.

    *grid* is an optional precomputed :func:`pixel_ray_grid` (any border) of that camera.
    """
    cam: CameraIntrinsics = calib.left if which == "left" else calib.right
    w, h = calib.image_size
    if grid is None:
        grid = pixel_ray_grid(cam, calib.image_size)
    b = (grid.shape[0] - h) // 2
    xy = grid[b : b + h, b : b + w].reshape(-1, 2)
    d = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
    if which == "left":
        return np.zeros(3), d
    Rt = calib.R.T
    return -Rt @ calib.T, d @ Rt.T  # right camera centre and directions, expressed in the left frame


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1] + a[:, 2] * b[:, 2]


def _unit(a: np.ndarray) -> np.ndarray:
    return a / np.maximum(np.sqrt(_dot(a, a)), 1e-12)[:, None]


def shade(
    scene: SceneMesh,
    hit: dict,
    origin: np.ndarray,
    directions: np.ndarray,
    t: np.ndarray,
    light: np.ndarray,
    T_camera_to_mri: np.ndarray,
    texture: TissueTexture,
    reference_distance: float,
) -> np.ndarray:
    """Linear RGB radiance (N, 3), float32, of each ray (zero on misses)."""
    f32 = np.float32
    out = np.zeros((len(t), 3), dtype=f32)
    ok = np.isfinite(t)
    face = hit["face"][ok]
    uv = hit["uv"][ok].astype(f32)
    p = origin.astype(f32) + directions[ok].astype(f32) * t[ok, None].astype(f32)
    F = scene.faces[face]
    N = scene.normals.astype(f32)
    nrm = N[F[:, 0]] * (1 - uv[:, 0:1] - uv[:, 1:2]) + N[F[:, 1]] * uv[:, 0:1] + N[F[:, 2]] * uv[:, 1:2]
    nrm = _unit(nrm)
    view = _unit(origin.astype(f32) - p)
    nrm *= np.where(_dot(nrm, view) < 0, f32(-1), f32(1))[:, None]  # two-sided surfaces
    to_light = light.astype(f32) - p
    dist_light = np.sqrt(_dot(to_light, to_light))
    L = to_light / dist_light[:, None]
    H = _unit(L + view)
    ndl = np.clip(_dot(nrm, L), 0.0, 1.0)
    ndh = np.clip(_dot(nrm, H), 0.0, 1.0)

    labels = scene.face_label[face]
    mats = [material(nm) for nm in scene.names]
    albedo = np.array([m[0] for m in mats], dtype=f32)[labels]
    ks = np.array([m[1] for m in mats], dtype=f32)[labels]
    shininess = np.array([m[2] for m in mats], dtype=f32)[labels]
    gain = np.array([m[3] for m in mats], dtype=f32)[labels]

    R = T_camera_to_mri[:3, :3].astype(f32)
    p_mri = p[:, 0:1] * R[:, 0] + p[:, 1:2] * R[:, 1] + p[:, 2:3] * R[:, 2] + T_camera_to_mri[:3, 3].astype(f32)
    mottle, vessel = texture(p_mri)
    col = albedo * np.clip(1.0 + 2.2 * gain[:, None] * (mottle[:, None] - 0.5), 0.2, 2.0)
    vw = (0.55 * gain * gain * vessel)[:, None]
    col = col * (1 - vw) + VESSEL_RGB.astype(f32) * vw
    falloff = (f32(reference_distance) / dist_light) ** 2
    rad = (col * (0.10 + 0.90 * ndl[:, None]) + (ks * ndh**shininess)[:, None]) * falloff[:, None]
    out[ok] = rad
    return out


def finish_image(
    radiance: np.ndarray,
    image_size,
    rng: np.random.Generator,
    cam: CameraIntrinsics,
    exposure: float = 0.55,
    haze: float = 0.0,
    haze_rgb=(0.85, 0.80, 0.78),
) -> np.ndarray:
    """Vignetting, haze, gamma, lens blur, sensor noise and 8-bit quantisation → (h, w, 3) uint8.

    *haze* (0–1) blends a uniform veil of colour *haze_rgb* into the linear image (the light
    scattered by moisture and smoke in the insufflated abdomen).
    """
    import cv2

    w, h = image_size
    img: np.ndarray = radiance.reshape(h, w, 3) * exposure
    u = ((np.arange(w, dtype=np.float32) - cam.K[0, 2]) / (0.5 * np.hypot(w, h))) ** 2
    v = ((np.arange(h, dtype=np.float32) - cam.K[1, 2]) / (0.5 * np.hypot(w, h))) ** 2
    img *= (1.0 - 0.35 * (u[None, :] + v[:, None]))[..., None]
    img = np.clip(img, 0.0, None)
    if haze > 0:
        img = img * (1.0 - haze) + haze * np.asarray(haze_rgb, dtype=np.float32)
    img = img / (1.0 + 0.15 * img)  # soft shoulder instead of hard clipping on highlights
    img = np.power(np.clip(img, 0, 1), 1 / 2.2).astype(np.float32)
    img = cv2.GaussianBlur(img, (0, 0), 0.6)
    noise = rng.standard_normal(img.shape, dtype=np.float32)
    img = img + noise * (0.005 + 0.009 * np.sqrt(np.clip(img, 0, 1)))
    return np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8)


def render_stereo(
    meshes: dict[str, TriMesh],
    T_mri_to_camera: np.ndarray,
    calib: StereoCalibration,
    rng: np.random.Generator,
    texture: TissueTexture | None = None,
    ray_grids: dict | None = None,
    haze: float = 0.0,
    haze_rgb=(0.85, 0.80, 0.78),
) -> dict:
    """Render the left and right views and the left true depth.

    Returns
    -------
    dict
        ``left``, ``right``: (h, w, 3) uint8 RGB; ``depth_left``: (h, w) float32 mm (NaN on
        misses); ``label_left``: (h, w) int16 index into ``names`` (-1 on misses); ``names``.
    """
    w, h = calib.image_size
    texture = texture or TissueTexture(rng)
    scene = build_scene(meshes, T_mri_to_camera)
    caster = RayCaster(scene)
    T_cam_to_mri = invert_transform(T_mri_to_camera)
    right_origin = -calib.R.T @ calib.T
    light = 0.5 * right_origin + np.array([0.0, 1.5, 0.0])  # light guide just below the lenses
    out: dict = {"names": scene.names}
    ref: float | None = None
    for which in ("left", "right"):
        origin, dirs = camera_rays(calib, which, (ray_grids or {}).get(which))
        hit = caster.cast(origin, dirs)
        if which == "left":
            t = refine_hits(scene, origin, dirs, hit["face"])
            out["depth_left"] = t.reshape(h, w).astype(np.float32)
            lab = np.full(len(t), -1, dtype=np.int16)
            lab[hit["face"] >= 0] = scene.face_label[hit["face"][hit["face"] >= 0]]
            out["label_left"] = lab.reshape(h, w)
            ref = float(np.nanmedian(t)) if np.isfinite(t).any() else 80.0
        else:
            t = hit["t"]
        assert ref is not None  # the left view, rendered first, sets it
        rad = shade(scene, hit, origin, dirs, t, light, T_cam_to_mri, texture, ref)
        out[which] = finish_image(
            rad, calib.image_size, rng, calib.left if which == "left" else calib.right, haze=haze, haze_rgb=haze_rgb
        )
    return out
