"""2-D overlay: projection, silhouettes of known spheres, failure banner, PNG writing."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from ralpmr.organs import organ_color
from ralpmr.projection import project_points
from ralpmr.scene.images import encode_png
from ralpmr.scene.overlay import edge_topology, render_overlay, silhouette_contours, silhouette_mask

W, H = 1280, 1024
K = np.array([[1100.0, 0.0, 640.0], [0.0, 1100.0, 512.0], [0.0, 0.0, 1.0]])
DIST = np.array([-0.18, 0.04, 0.0008, -0.0006, 0.0])


def icosphere(radius, center, subdivisions=4):
    """Closed triangulated sphere (V, F)."""
    t = (1 + 5**0.5) / 2
    V = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t], [0, -1, -t],
                  [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], float)
    F = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
                  [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
                  [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]])
    for _ in range(subdivisions):
        edges = {}
        V = list(V)

        def mid(a, b):
            key = (min(a, b), max(a, b))
            if key not in edges:
                edges[key] = len(V)
                V.append((V[a] + V[b]) / 2)
            return edges[key]

        newF = []
        for a, b, c in F:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            newF += [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
        V, F = np.asarray(V), np.asarray(newF)
    V = V / np.linalg.norm(V, axis=1, keepdims=True)
    return V * radius + np.asarray(center, float), F


def sphere_rim_pixels(center, radius, K, dist, n=4000):
    """Exact projected silhouette of a sphere: the circle of tangency, projected."""
    C = np.asarray(center, float)
    d = np.linalg.norm(C)
    u = C / d
    a = np.cross(u, [1.0, 0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(u, a)
    rho = radius * np.sqrt(d * d - radius * radius) / d
    th = np.linspace(0, 2 * np.pi, n, endpoint=False)
    rim = C - u * (radius * radius / d) + rho * (np.cos(th)[:, None] * a + np.sin(th)[:, None] * b)
    return project_points(rim, K, dist)


def nearest(a, b):
    from scipy.spatial import cKDTree

    return cKDTree(b).query(a)[0]


def test_sphere_outline_lands_on_the_true_silhouette():
    center, radius = np.array([18.0, -9.0, 95.0]), 11.0
    V, F = icosphere(radius, center, subdivisions=4)  # 5120 faces, ~0.9 mm edges
    rim = sphere_rim_pixels(center, radius, K, DIST)
    contours = silhouette_contours(V, F, K, DIST, (W, H))
    assert len(contours) == 1
    c = contours[0].astype(float)
    d = nearest(c, rim)
    # The polygonal sphere lies inside the true one by <0.1 mm (~1 px); pixel contours add <=1 px.
    assert d.mean() < 1.0 and d.max() < 2.0
    # The outline closes around the whole rim (no missing arcs).
    drawn = np.zeros((H, W), np.uint8)
    cv2.drawContours(drawn, [contours[0].reshape(-1, 1, 2).astype(np.int32)], -1, 255, 1)
    ys, xs = np.nonzero(drawn)
    assert nearest(rim, np.column_stack([xs, ys]).astype(float)).max() < 1.5
    # The faces' topology, made once per pre-op, gives the same outline.
    assert all(np.array_equal(a, b) for a, b in zip(contours, silhouette_contours(V, F, K, DIST, (W, H), edge_topology(F))))
    # Drawn in the prostate's colour, on the rim.
    img = np.full((H, W, 3), 60, np.uint8)
    out = render_overlay(img, {"prostate": (V, F)}, K, DIST, legend=False)
    colour = np.array([round(255 * v) for v in organ_color("prostate")[:3]])
    ys, xs = np.nonzero(np.abs(out.astype(int) - colour).sum(axis=2) < 40)
    assert len(xs) > 500
    assert nearest(np.column_stack([xs, ys]).astype(float), rim).max() < 3.0
    # Mask area matches the projected disc area.
    mask = silhouette_mask(V, F, K, DIST, (W, H))
    area_rim = cv2.contourArea(rim.astype(np.float32))
    assert mask.sum() == pytest.approx(area_rim, rel=0.03)


def test_overlapping_triangles_make_a_union_not_xor():
    # Two overlapping squares (as triangle pairs), in one mesh: the overlap must be inside.
    z = 100.0
    sq = lambda x0, y0, s: np.array([[x0, y0, z], [x0 + s, y0, z], [x0 + s, y0 + s, z], [x0, y0 + s, z]])
    V = np.vstack([sq(-10, -10, 12), sq(-4, -4, 12)])
    F = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    mask = silhouette_mask(V, F, K, None, (W, H))
    overlap_centre = project_points([[-1.0, -1.0, z]], K, None)[0].round().astype(int)
    assert mask[overlap_centre[1], overlap_centre[0]]
    expected = (12 * 12 * 2 - 6 * 6) * (1100 / z) ** 2
    assert mask.sum() == pytest.approx(expected, rel=0.03)
    assert len(silhouette_contours(V, F, K, None, (W, H))) == 1


def test_partly_behind_and_covering_meshes():
    V, F = icosphere(30.0, (0.0, 0.0, 10.0), subdivisions=3)  # camera inside/behind: z in -20..40
    contours = silhouette_contours(V, F, K, DIST, (W, H))  # no crash, only front triangles used
    assert all(np.isfinite(c).all() for c in contours)
    # A topology of all the faces is not used for the front ones alone.
    with_topology = silhouette_contours(V, F, K, DIST, (W, H), edge_topology(F))
    assert len(with_topology) == len(contours) and all(np.array_equal(a, b) for a, b in zip(contours, with_topology))
    V2, F2 = icosphere(50.0, (0.0, 0.0, 0.0), subdivisions=3)
    V2 = V2 * [1, 1, 0.2] + [0, 0, 60]  # a wall filling the whole view
    mask = silhouette_mask(V2, F2, K, DIST, (W, H))
    assert mask.all()
    img = np.full((H, W, 3), 60, np.uint8)
    out = render_overlay(img, {"prostate": (V2, F2)}, K, DIST, legend=False)
    # The outline runs outside the image: nothing drawn along the image edges.
    np.testing.assert_array_equal(out, img)
    behind = icosphere(5.0, (0.0, 0.0, -40.0), subdivisions=2)
    assert silhouette_contours(*behind, K, DIST, (W, H)) == []


def test_overlay_structures_colours_and_legend():
    img = np.full((H, W, 3), 60, np.uint8)
    organs = {
        "prostate": icosphere(12.0, (0.0, 0.0, 90.0)),
        "tumor_1": icosphere(3.0, (4.0, 3.0, 80.0), 3),
        "nvb_left": icosphere(2.0, (16.0, 0.0, 92.0), 3),
        "urethra": icosphere(1.5, (0.0, 0.0, 80.0), 3),
        "bladder": icosphere(25.0, (0.0, 40.0, 110.0), 3),  # not outlined by default
    }
    out = render_overlay(img, organs, K, DIST)
    assert out.shape == img.shape and out.dtype == np.uint8
    assert (img == 60).all()  # input untouched

    def count(colour):
        c = np.array([round(255 * v) for v in colour[:3]])
        return int((np.abs(out.astype(int) - c).sum(axis=2) < 30).sum())

    for organ in ("prostate", "tumor_1", "nvb_left", "urethra"):
        assert count(organ_color(organ)) > 50, organ
    assert count(organ_color("bladder")) < 20
    # The tumour outline sits around its projected centre.
    tc = project_points([[4.0, 3.0, 80.0]], K, DIST)[0]
    red = np.array([round(255 * v) for v in organ_color("tumor_1")[:3]])
    bare = render_overlay(img, organs, K, DIST, legend=False)
    ys, xs = np.nonzero(np.abs(bare.astype(int) - red).sum(axis=2) < 30)
    assert abs(xs.mean() - tc[0]) < 5 and abs(ys.mean() - tc[1]) < 5
    # Legend: darkened box with white text in the top-left corner.
    corner = out[5:120, 5:300]
    assert (corner > 200).all(axis=2).sum() > 100
    assert (bare[5:120, 5:300] == 60).all()


def test_failure_banner():
    img = np.full((H, W, 3), 60, np.uint8)
    organs = {"prostate": icosphere(12.0, (0.0, 0.0, 90.0))}
    out = render_overlay(img, organs, K, DIST, status="failed", reason="inlier fraction 0.12 < 0.30 — too few points")
    band = out[: H // 12]
    red = np.all(band == (220, 20, 20), axis=2).mean()
    white = np.all(band > 200, axis=2).mean()
    assert red > 0.7 and white > 0.02  # red band with white text
    colour = np.array([round(255 * v) for v in organ_color("prostate")[:3]])
    assert not (np.abs(out.astype(int) - colour).sum(axis=2) < 30).any()  # no outlines on failure
    assert np.all(out[H // 2, :3] == (220, 20, 20))  # red frame
    long_reason = "x" * 2000
    out2 = render_overlay(img, organs, K, DIST, status="failed", reason=long_reason)
    assert out2.shape == img.shape


def test_encode_png_roundtrip():
    rng = np.random.default_rng(2)
    img = rng.integers(0, 255, (64, 80, 3), dtype=np.uint8)
    data = encode_png(img)
    back = cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(back, img)
    gray = render_overlay(img[:, :, 0], {}, K, None)
    assert gray.shape == (64, 80, 3)
    with pytest.raises(ValueError, match="RGB"):
        render_overlay(np.zeros((5, 5, 7)), {}, K, None)


def test_phantom_outlines_contain_the_rendered_organs(phantom_dir):
    """On the phantom, the true meshes' silhouettes cover exactly what its renderer drew."""
    import json

    from ralpmr.io.calibration import StereoCalibration
    from ralpmr.transforms import apply_transform, transform_from_list

    truth = json.loads((phantom_dir / "truth" / "truth.json").read_text())
    calib = StereoCalibration.from_dict(truth["calibration"])
    T = transform_from_list(truth["T_mri_to_camera"])
    labels = np.load(phantom_dir / "truth" / "label_left.npy")
    names = truth["label_left_names"]
    left = cv2.cvtColor(cv2.imread(str(phantom_dir / "case" / "intraop" / "left.png")), cv2.COLOR_BGR2RGB)
    meshes = {}
    for organ in ("prostate", "urethra", "nvb_left", "nvb_right", "tumor_1"):
        z = np.load(phantom_dir / "truth" / "meshes" / f"{organ}.npz")
        meshes[organ] = (apply_transform(T, z["vertices"]), z["faces"])
    w, h = calib.image_size
    checked = 0
    for organ, (V, F) in meshes.items():
        mask = silhouette_mask(V, F, calib.left.K, calib.left.dist, (w, h))
        visible = labels == names.index(organ)
        if visible.sum() < 500:
            continue  # hidden (e.g. the tumour inside the gland)
        core = cv2.erode(visible.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        assert mask[core].mean() > 0.999, organ  # every visible pixel is inside the outline
        checked += 1
    assert checked >= 3
    prostate = silhouette_mask(*meshes["prostate"], calib.left.K, calib.left.dist, (w, h))
    # Not too big either: inside the prostate's outline there is organ (the prostate, or what
    # lies in front of it), not the surrounding tissue bed, but for boundary pixels.
    assert (labels[prostate] == names.index("tissue")).mean() < 0.005
    out = render_overlay(left, meshes, calib.left.K, calib.left.dist)
    assert out.shape == left.shape and not np.array_equal(out, left)
