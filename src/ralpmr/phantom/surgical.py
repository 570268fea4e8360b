"""The phantom's realistic surgical scene: instruments, a fat pad, deformation, haze.

``--scene surgical`` turns the clean RALP view into what an endoscope sees during the
prostatectomy: two 8 mm instrument shafts with a wrist and jaws reaching across the
gland (metallic, specular), a periprostatic fat pad over the apex side of the visible
gland, the gland pressed a few per cent along the view axis plus a retraction bump of a
few mm where an instrument pulls on it, and light haze.  Everything is built in the left
camera frame (OpenCV, mm) around the prostate as the view pose places it, then mapped to
patient LPS mm for the renderer (which works on LPS meshes and ``T_mri_to_camera``).

The deformation is a smooth displacement field in the camera frame applied to every
rendered surface (organs and tissue bed alike), so the tumour inside the gland moves with
it: the truth records its displaced centroid in the camera frame.  The MR series stays the
pre-operative (undeformed) anatomy.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..transforms import apply_transform, invert_transform, rotation_from_euler_deg
from .shapes import TriMesh, icosphere

#: Label values of ``truth/labels_left.png``.
LABEL_VALUES = {"other": 0, "organ": 1, "instrument": 2, "fat": 3}
#: Surfaces that are not pre-op organs; everything else except the tissue bed counts as organ.
INSTRUMENT_PREFIX = "instrument"
FAT_PREFIX = "fat"


@dataclass
class Deformation:
    """Smooth intra-operative displacement of the tissue, in the left camera frame (mm).

    ``x' = x + w_c(x) [(k/2)(x−c)_xy, −k (x−c)_z] + a · exp(−|x − b|² / 2 r²)``: compression by *k*
    along the view axis about the gland centre *c* (with a half-as-large lateral bulge), faded
    out with distance from *c* (width ``fade_mm``), plus a retraction bump at *b* pulling by the
    vector *a*.
    """

    centre: np.ndarray
    compression: float
    fade_mm: float
    bump_centre: np.ndarray
    bump_vector: np.ndarray
    bump_width_mm: float

    def displacement(self, points_cam: np.ndarray) -> np.ndarray:
        p = np.asarray(points_cam, dtype=float)
        rel = p - self.centre
        w = np.exp(-np.einsum("ij,ij->i", rel, rel) / (2.0 * self.fade_mm**2))
        u = np.empty_like(rel)
        u[:, :2] = 0.5 * self.compression * rel[:, :2]
        u[:, 2] = -self.compression * rel[:, 2]
        u *= w[:, None]
        rb = p - self.bump_centre
        wb = np.exp(-np.einsum("ij,ij->i", rb, rb) / (2.0 * self.bump_width_mm**2))
        return u + wb[:, None] * self.bump_vector

    def __call__(self, points_cam: np.ndarray) -> np.ndarray:
        return np.asarray(points_cam, dtype=float) + self.displacement(points_cam)

    def to_dict(self) -> dict:
        return {
            "frame": "left camera (mm)",
            "centre": self.centre.tolist(),
            "compression": self.compression,
            "fade_mm": self.fade_mm,
            "bump_centre": self.bump_centre.tolist(),
            "bump_vector_mm": self.bump_vector.tolist(),
            "bump_width_mm": self.bump_width_mm,
        }


@dataclass
class SurgicalScene:
    """What ``--scene surgical`` adds to the clean view (camera-frame meshes and settings)."""

    deformation: Deformation
    extra_meshes_cam: dict[str, TriMesh]
    haze: float
    haze_rgb: tuple[float, float, float]
    description: dict = field(default_factory=dict)


def cylinder_mesh(p0: np.ndarray, p1: np.ndarray, radius: float, segments: int = 40, rings: int = 8) -> TriMesh:
    """A closed cylinder from *p0* to *p1* (capped, outward winding)."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    axis = p1 - p0
    length = float(np.linalg.norm(axis))
    a = axis / length
    u = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(a, u)
    th = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    circle = np.cos(th)[:, None] * u + np.sin(th)[:, None] * v
    ts = np.linspace(0.0, 1.0, rings + 1)
    side = (p0 + ts[:, None, None] * axis + radius * circle[None]).reshape(-1, 3)
    V = np.concatenate([side, [p0, p1]])
    i0, i1 = len(side), len(side) + 1
    F = []
    for r in range(rings):
        for s in range(segments):
            a0, a1 = r * segments + s, r * segments + (s + 1) % segments
            b0, b1 = a0 + segments, a1 + segments
            F += [[a0, a1, b1], [a0, b1, b0]]
    for s in range(segments):
        F.append([i0, (s + 1) % segments, s])
        top = rings * segments
        F.append([i1, top + s, top + (s + 1) % segments])
    return TriMesh(V, np.asarray(F, dtype=np.int64))


def box_mesh(centre: np.ndarray, axes: np.ndarray, half_sizes) -> TriMesh:
    """A closed box: *axes* rows are its unit edge directions, *half_sizes* the half lengths."""
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
    V = np.asarray(centre, float) + (corners * np.asarray(half_sizes, float)) @ np.asarray(axes, float)
    F = np.array(
        [
            [0, 1, 3],
            [0, 3, 2],
            [4, 6, 7],
            [4, 7, 5],
            [0, 4, 5],
            [0, 5, 1],
            [2, 3, 7],
            [2, 7, 6],
            [0, 2, 6],
            [0, 6, 4],
            [1, 5, 7],
            [1, 7, 3],
        ],
        dtype=np.int64,
    )
    return TriMesh(V, F)


def ellipsoid_mesh(centre, semi_axes, R: np.ndarray, subdivisions: int = 4) -> TriMesh:
    v, f = icosphere(subdivisions)
    return TriMesh(np.asarray(centre, float) + (v * np.asarray(semi_axes, float)) @ R.T, f)


def _perpendicular_rotation(direction: np.ndarray, angle_deg: float, rng: np.random.Generator) -> np.ndarray:
    """*direction* turned by *angle_deg* about a random axis perpendicular to it."""
    d = direction / np.linalg.norm(direction)
    k = np.cross(d, rng.normal(size=3))
    k /= np.linalg.norm(k)
    a = np.radians(angle_deg)
    return d * np.cos(a) + np.cross(k, d) * np.sin(a) + k * np.dot(k, d) * (1 - np.cos(a))


def instrument_meshes(
    tip_back: np.ndarray, wrist: np.ndarray, rng: np.random.Generator, shaft_radius: float = 4.0
) -> dict[str, TriMesh]:
    """An 8 mm shaft from *tip_back* to *wrist*, a bent wrist and two opened jaws (camera mm)."""
    d = (wrist - tip_back) / np.linalg.norm(wrist - tip_back)
    d2 = _perpendicular_rotation(d, rng.uniform(15, 35), rng)
    wrist_end = wrist + d2 * rng.uniform(7.0, 9.0)
    parts = {
        "shaft": cylinder_mesh(tip_back, wrist, shaft_radius),
        "wrist": cylinder_mesh(wrist - d * 1.0, wrist_end, shaft_radius * 0.85, rings=3),
    }
    side = np.cross(d2, rng.normal(size=3))
    side /= np.linalg.norm(side)
    opening = rng.uniform(10, 25)
    for k, sgn in (("jaw_a", 1.0), ("jaw_b", -1.0)):
        a = np.radians(sgn * opening)
        jaw_dir = d2 * np.cos(a) + side * np.sin(a)
        third = np.cross(jaw_dir, side)
        third /= np.linalg.norm(third)
        side_j = np.cross(third, jaw_dir)
        length = rng.uniform(9.0, 11.0)
        centre = wrist_end + jaw_dir * length / 2 + side_j * sgn * 0.8
        parts[k] = box_mesh(centre, np.stack([jaw_dir, side_j, third]), (length / 2, 0.9, 1.6))
    return parts


def make_surgical_scene(prostate_cam: TriMesh, calib, rng: np.random.Generator) -> SurgicalScene:
    """Draw instruments, fat pad, deformation and haze for a view of the gland.

    Parameters
    ----------
    prostate_cam
        The (undeformed) prostate mesh in the left camera frame.
    calib
        The true :class:`~ralpmr.io.calibration.StereoCalibration` (image size, focal length).
    rng
        This part's own random stream.
    """
    U = rng.uniform
    V = prostate_cam.vertices
    c = V.mean(axis=0)
    half = 0.5 * (np.percentile(V, 98, axis=0) - np.percentile(V, 2, axis=0))

    def front_point(x, y):
        # The gland's camera-facing surface point nearest to (x, y) in the image plane.
        near = np.hypot(V[:, 0] - x, V[:, 1] - y) < 3.0
        cand = V[near] if near.any() else V
        return cand[np.argmin(cand[:, 2])]

    # Fat pad over the apex side (top of the image, camera −y), over the gland's rim.
    fat_c = front_point(c[0] + U(-0.3, 0.3) * half[0], c[1] - U(0.7, 0.9) * half[1])
    R_fat = rotation_from_euler_deg(U(-10, 10), U(-10, 10), U(-25, 25))
    fat = {}
    for i in range(3):
        offset = np.array([U(-0.6, 0.6) * half[0], -U(0.0, 0.3) * half[1], 0.0]) if i else np.zeros(3)
        semi = np.array([U(9, 13), U(4.5, 6.5), U(2.5, 3.5)]) * (1.0 if i == 0 else U(0.55, 0.8))
        centre = fat_c + offset
        centre[2] = front_point(centre[0], centre[1])[2] - semi[2] * U(0.2, 0.5)
        fat[f"{FAT_PREFIX}_{i + 1}"] = ellipsoid_mesh(centre, semi, R_fat @ rotation_from_euler_deg(0, 0, U(-30, 30)))

    # Two instruments from either side: shafts enter near the lens, tips hover over the gland.
    f = float(calib.left.K[0, 0])
    w, h = calib.image_size
    instruments = {}
    tips = []
    for k, s in enumerate((-1.0, 1.0), start=1):
        # One tip reaches across the gland, the other works at its lateral edge.
        reach = U(0.2, 0.5) if k == 1 else U(0.6, 0.9)
        tip_xy = (c[0] + s * reach * half[0], c[1] + U(-0.3, 0.6) * half[1])
        tip = front_point(*tip_xy) - np.array([0.0, 0.0, U(5.0, 10.0)])
        # The shaft enters from outside the field of view, from the side and below.
        z_back = U(40.0, 55.0)
        back = np.array([s * U(1.05, 1.25) * (w / 2) / f * z_back, U(0.0, 0.9) * (h / 2) / f * z_back, z_back])
        wrist = tip - (tip - back) / np.linalg.norm(tip - back) * 9.0
        for part, mesh in instrument_meshes(back, wrist, rng).items():
            instruments[f"{INSTRUMENT_PREFIX}_{k}_{part}"] = mesh
        tips.append(tip)

    # Compression along the view axis, and a retraction bump under the first instrument's tip.
    bump_c = front_point(tips[0][0], tips[0][1])
    pull = np.array([U(-0.5, 0.5), U(-0.5, 0.5), -1.0])
    pull *= U(1.5, 3.0) / np.linalg.norm(pull)
    deformation = Deformation(
        centre=c,
        compression=float(U(0.02, 0.06)),
        fade_mm=35.0,
        bump_centre=bump_c,
        bump_vector=pull,
        bump_width_mm=float(U(6.0, 9.0)),
    )
    haze = float(U(0.04, 0.09))
    return SurgicalScene(
        deformation,
        {**fat, **instruments},
        haze,
        (0.85, 0.80, 0.78),
        {"fat_centre_cam": fat_c.tolist(), "instrument_tips_cam": [t.tolist() for t in tips], "haze": haze},
    )


def deform_meshes_mri(meshes: dict[str, TriMesh], T_mri_to_camera: np.ndarray, deformation: Deformation) -> dict:
    """Apply the camera-frame *deformation* to LPS meshes (returns new LPS meshes)."""
    T_inv = invert_transform(T_mri_to_camera)
    out = {}
    for name, m in meshes.items():
        moved = deformation(apply_transform(T_mri_to_camera, m.vertices))
        out[name] = TriMesh(apply_transform(T_inv, moved), m.faces)
    return out


def label_classes(label_left: np.ndarray, names: list[str], organ_names) -> np.ndarray:
    """``labels_left.png`` values (:data:`LABEL_VALUES`) from the per-surface label image."""
    lut = np.zeros(len(names) + 1, dtype=np.uint8)  # index 0 ← misses (−1)
    for i, name in enumerate(names):
        if name.startswith(INSTRUMENT_PREFIX):
            lut[i + 1] = LABEL_VALUES["instrument"]
        elif name.startswith(FAT_PREFIX):
            lut[i + 1] = LABEL_VALUES["fat"]
        elif name in organ_names:
            lut[i + 1] = LABEL_VALUES["organ"]
    return lut[label_left.astype(np.int64) + 1]


__all__ = [
    "LABEL_VALUES",
    "Deformation",
    "SurgicalScene",
    "make_surgical_scene",
    "deform_meshes_mri",
    "label_classes",
    "cylinder_mesh",
    "box_mesh",
    "instrument_meshes",
]
