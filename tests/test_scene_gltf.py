"""glTF scene writer: structure, frames, extras, budget, and the Khronos validator."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from ralpmr.io.atomic import atomic_write_bytes
from ralpmr.organs import TUMOR_COLOR, TUMOR_EMISSIVE, organ_color
from ralpmr.scene import SceneBuilder, build_capture_scene, build_planning_scene, read_glb, sanitize_extras
from ralpmr.scene.decimate import allocate_triangle_budget, clean_mesh, cluster_decimate, unique_edges
from ralpmr.scene.display import PREOP_DISPLAY_TRIANGLES, DisplayMeshes, prepare_display_meshes
from ralpmr.scene.glb import accessor_array, pack_glb
from ralpmr.scene.rules import T_CAMERA_TO_GLTF, T_LPS_TO_GLTF
from ralpmr.transforms import R_LPS_TO_CAMERA_PRIOR, apply_transform, make_transform, rotation_from_euler_deg

K_TEST = np.array([[300.0, 0, 160], [0, 300.0, 128], [0, 0, 1]])
VALIDATOR_DIR = Path(__file__).parent / "gltf_validator"

_MODE_POINTS, _MODE_LINES, _MODE_TRIANGLES = 0, 1, 4


def write_glb(sb, path, **kw):
    """Encode *sb* and write *path* as the pipeline does (atomically); the encoding's GlbSummary."""
    atomic_write_bytes(path, sb.to_glb(**kw))
    return sb.last_summary


def uv_sphere(radius=10.0, center=(0.0, 0.0, 0.0), n_lat=24, n_lon=48, scale=(1.0, 1.0, 1.0)):
    """Closed, outward-wound UV sphere (ellipsoid with *scale*) as (V, F)."""
    th = np.linspace(0, np.pi, n_lat + 1)[1:-1]
    ph = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)
    T, P = np.meshgrid(th, ph, indexing="ij")
    ring = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], -1).reshape(-1, 3)
    V = np.vstack([[0, 0, 1], ring, [0, 0, -1]]) * radius * np.asarray(scale) + np.asarray(center)
    F = []
    for j in range(n_lon):
        F.append([0, 1 + j, 1 + (j + 1) % n_lon])
    for i in range(n_lat - 2):
        for j in range(n_lon):
            a = 1 + i * n_lon + j
            b = 1 + i * n_lon + (j + 1) % n_lon
            c = a + n_lon
            d = b + n_lon
            F += [[a, c, b], [b, c, d]]
    last = len(V) - 1
    base = 1 + (n_lat - 2) * n_lon
    for j in range(n_lon):
        F.append([last, base + (j + 1) % n_lon, base + j])
    return V, np.asarray(F)


def organ_set(n_lat=24, n_lon=48):
    """Eight structures around a prostate at the LPS origin (mm)."""
    spec = {
        "prostate": ((0, 0, 0), 18, (1.0, 0.8, 0.9)),
        "tumor_1": ((5, 4, -2), 4, (1, 1, 1)),
        "urethra": ((0, 0, 0), 3, (0.25, 0.25, 2.5)),
        "nvb_left": ((16, 10, 0), 2, (1, 1, 8)),
        "nvb_right": ((-16, 10, 0), 2, (1, 1, 8)),
        "bladder": ((0, -5, 35), 25, (1, 1, 0.8)),
        "seminal_vesicles": ((0, 15, 22), 8, (2.5, 1, 0.6)),
        "rectum": ((0, 30, 0), 14, (1, 1, 3)),
    }
    return {k: uv_sphere(r, c, n_lat, n_lon, s) for k, (c, r, s) in spec.items()}


def grid_surface(nx=120, ny=100, K=None, size=(320, 256), z0=90.0):
    """A textured stereo-like surface: a depth map on an image grid, with uv and an image."""
    w, h = size
    K = np.array([[300.0, 0, w / 2], [0, 300.0, h / 2], [0, 0, 1]]) if K is None else K
    xs = (np.arange(nx) + 0.5) * w / nx
    ys = (np.arange(ny) + 0.5) * h / ny
    X, Y = np.meshgrid(xs, ys)
    Z = z0 + 4 * np.sin(X / 25) * np.cos(Y / 30)
    V = np.stack([(X - K[0, 2]) * Z / K[0, 0], (Y - K[1, 2]) * Z / K[1, 1], Z], -1).reshape(-1, 3)
    uv = np.stack([X / w, Y / h], -1).reshape(-1, 2)
    idx = np.arange(nx * ny).reshape(ny, nx)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    F = np.concatenate([np.stack([a, c, b], 1), np.stack([b, c, d], 1)])
    yy, xx = np.mgrid[0:h, 0:w]
    img = np.stack([(xx * 255 // w), (yy * 255 // h), ((xx + yy) % 256)], -1).astype(np.uint8)
    return V, F, uv, img


def T_prior(distance=80.0):
    return make_transform(rotation_from_euler_deg(5, -3, 2) @ R_LPS_TO_CAMERA_PRIOR, [1.0, -2.0, distance])


def node_matrix(node) -> np.ndarray:
    return np.asarray(node["matrix"]).reshape(4, 4).T if "matrix" in node else np.eye(4)


def world_matrices(gltf) -> dict[int, np.ndarray]:
    out = {}

    def walk(i, M):
        W = M @ node_matrix(gltf["nodes"][i])
        out[i] = W
        for c in gltf["nodes"][i].get("children", []):
            walk(c, W)

    for r in gltf["scenes"][gltf.get("scene", 0)]["nodes"]:
        walk(r, np.eye(4))
    return out


def by_name(gltf) -> dict[str, int]:
    return {n["name"]: i for i, n in enumerate(gltf["nodes"])}


def primitive(gltf, node_index):
    return gltf["meshes"][gltf["nodes"][node_index]["mesh"]]["primitives"][0]


def count_triangles(gltf) -> int:
    n = 0
    for m in gltf["meshes"]:
        for p in m["primitives"]:
            if p.get("mode", 4) == _MODE_TRIANGLES:
                n += gltf["accessors"][p["indices"]]["count"] // 3
    return n


@pytest.fixture(scope="module")
def capture_glb(tmp_path_factory):
    organs = organ_set()
    surface = grid_surface()
    T = T_prior()
    K = np.array([[300.0, 0, 160], [0, 300.0, 128], [0, 0, 1]])
    extras = {"case_id": "demo-001", "capture_id": "20261213T070000Z", "time": "2026-12-13T07:00:00Z",
              "PatientName": "Doe^John", "details": {"patient_id": "PX-0042", "operator": "ok"}}
    sb = build_capture_scene(organs, T, surface, extras, camera_matrix=K)
    path = tmp_path_factory.mktemp("scene") / "scene.glb"
    summary = write_glb(sb, path)
    return {"path": path, "organs": organs, "surface": surface, "T": T, "summary": summary, "builder": sb}


def test_glb_header_and_asset(capture_glb):
    data = capture_glb["path"].read_bytes()
    assert data[:4] == b"glTF"
    gltf, bin_data = read_glb(data)
    assert gltf["asset"]["version"] == "2.0"
    assert len(bin_data) >= gltf["buffers"][0]["byteLength"]
    for view in gltf["bufferViews"]:
        assert view["byteOffset"] % 4 == 0
        assert view["byteOffset"] + view["byteLength"] <= gltf["buffers"][0]["byteLength"]
    assert capture_glb["summary"].n_bytes == len(data)


def test_capture_scene_frames(capture_glb):
    gltf, bin_data = read_glb(capture_glb["path"].read_bytes())
    names = by_name(gltf)
    roots = gltf["scenes"][0]["nodes"]
    assert gltf["nodes"][roots[0]]["name"] == "camera"
    np.testing.assert_allclose(node_matrix(gltf["nodes"][names["camera"]]), T_CAMERA_TO_GLTF)
    np.testing.assert_allclose(node_matrix(gltf["nodes"][names["preop"]]), capture_glb["T"], atol=1e-12)
    assert names["preop"] in gltf["nodes"][names["camera"]]["children"]
    # Structures are children of preop and keep their LPS coordinates in the file.
    W = world_matrices(gltf)
    for organ in capture_glb["organs"]:
        assert names[organ] in gltf["nodes"][names["preop"]]["children"]
    prim = primitive(gltf, names["tumor_1"])
    P = accessor_array(gltf, bin_data, prim["attributes"]["POSITION"]).astype(float)
    V_lps = capture_glb["organs"]["tumor_1"][0]
    np.testing.assert_allclose(np.sort(P, axis=0), np.sort(V_lps, axis=0), atol=1e-4)
    # World (glTF metres, y-up) = flip . T_mri_to_camera . LPS: checks column-major matrices.
    expected = apply_transform(T_CAMERA_TO_GLTF @ capture_glb["T"], P)
    np.testing.assert_allclose(apply_transform(W[names["tumor_1"]], P), expected, atol=1e-9)
    # A point straight ahead of the camera ends up in front of a glTF viewer at the origin (-Z).
    cam_point = apply_transform(capture_glb["T"], V_lps.mean(axis=0))
    assert cam_point[2] > 0
    assert apply_transform(T_CAMERA_TO_GLTF, cam_point)[2] < 0
    # The endoscope camera sits at the origin, unscaled, looking down -Z.
    cam_node = gltf["nodes"][names["endoscope"]]
    assert "camera" in cam_node and "matrix" not in cam_node
    yfov = gltf["cameras"][cam_node["camera"]]["perspective"]["yfov"]
    assert yfov == pytest.approx(2 * np.arctan(128 / 300.0))
    # Looking through the glTF camera (-Z forward, +Y up) shows what the endoscope saw.
    Xw = apply_transform(W[names["tumor_1"]], P)
    f = 128 / np.tan(yfov / 2)
    seen = np.column_stack([160 + f * Xw[:, 0] / -Xw[:, 2], 128 - f * Xw[:, 1] / -Xw[:, 2]])
    X_cam = apply_transform(capture_glb["T"], P)
    pinhole = np.column_stack([160 + 300 * X_cam[:, 0] / X_cam[:, 2], 128 + 300 * X_cam[:, 1] / X_cam[:, 2]])
    np.testing.assert_allclose(seen, pinhole, atol=1e-6)


def test_prostate_is_lines_and_tumour_unmistakable(capture_glb):
    gltf, bin_data = read_glb(capture_glb["path"].read_bytes())
    names = by_name(gltf)
    prim = primitive(gltf, names["prostate"])
    assert prim["mode"] == _MODE_LINES
    idx = accessor_array(gltf, bin_data, prim["indices"]).reshape(-1, 2)
    pairs = {tuple(sorted(e)) for e in idx.tolist()}
    assert len(pairs) == len(idx)  # each edge once
    tumour = gltf["materials"][primitive(gltf, names["tumor_1"])["material"]]
    r, g, b, a = tumour["pbrMetallicRoughness"]["baseColorFactor"]
    assert a == 1.0 and tumour.get("alphaMode", "OPAQUE") == "OPAQUE"
    assert r == 1.0 and g <= 0.1 and b <= 0.1
    assert (r, g, b, a) == pytest.approx(TUMOR_COLOR)  # the scene's colours are the organ table's
    assert tumour["emissiveFactor"] == pytest.approx(TUMOR_EMISSIVE) and tumour["emissiveFactor"][0] > 0.5
    for organ in ("bladder", "rectum", "seminal_vesicles"):
        mat = gltf["materials"][primitive(gltf, names[organ])["material"]]
        assert mat["pbrMetallicRoughness"]["baseColorFactor"] == pytest.approx(organ_color(organ))
    blended = [m for m in gltf["materials"] if m.get("alphaMode") == "BLEND"]
    assert {m["name"] for m in blended} >= {"bladder", "rectum", "seminal_vesicles"}
    assert all(m["doubleSided"] for m in blended)
    colours = {tuple(m["pbrMetallicRoughness"].get("baseColorFactor", [1, 1, 1, 1])[:3])
               for m in gltf["materials"] if m["name"] in capture_glb["organs"]}
    assert len(colours) == len(capture_glb["organs"])  # distinct colours
    for organ in ("tumor_1", "bladder", "urethra"):
        p = primitive(gltf, names[organ])
        assert p["mode"] == _MODE_TRIANGLES
        N = accessor_array(gltf, bin_data, p["attributes"]["NORMAL"]).astype(float)
        np.testing.assert_allclose(np.linalg.norm(N, axis=1), 1.0, atol=1e-5)


def test_surface_textured_unlit(capture_glb):
    import cv2

    gltf, bin_data = read_glb(capture_glb["path"].read_bytes())
    names = by_name(gltf)
    assert "KHR_materials_unlit" in gltf["extensionsUsed"]
    prim = primitive(gltf, names["stereo_surface"])
    mat = gltf["materials"][prim["material"]]
    assert "KHR_materials_unlit" in mat["extensions"]
    tex = gltf["textures"][mat["pbrMetallicRoughness"]["baseColorTexture"]["index"]]
    image = gltf["images"][tex["source"]]
    assert image["mimeType"] == "image/png"
    view = gltf["bufferViews"][image["bufferView"]]
    png = bin_data[view["byteOffset"] : view["byteOffset"] + view["byteLength"]]
    decoded = cv2.cvtColor(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(decoded, capture_glb["surface"][3])  # PNG is lossless, channel order kept
    uv = accessor_array(gltf, bin_data, prim["attributes"]["TEXCOORD_0"])
    assert uv.min() >= 0 and uv.max() <= 1
    # The surface hangs directly under the camera root: its vertices are camera mm.
    assert names["stereo_surface"] in gltf["nodes"][names["camera"]]["children"]
    P = accessor_array(gltf, bin_data, prim["attributes"]["POSITION"])
    assert 80 < P[:, 2].min() and P[:, 2].max() < 100


def test_extras_have_no_patient_data(capture_glb):
    data = capture_glb["path"].read_bytes()
    gltf, _ = read_glb(data)
    extras = gltf["scenes"][0]["extras"]
    assert extras["case_id"] == "demo-001" and extras["capture_id"] == "20261213T070000Z"
    assert extras["software"].startswith("ralpmr ")
    assert extras["details"] == {"operator": "ok"}
    text = json.dumps(gltf).lower()
    assert "patient" not in text and "doe^john" not in text and "px-0042" not in text
    assert b"Doe^John" not in data and b"PX-0042" not in data


def test_sanitize_extras_types():
    out = sanitize_extras({"a": np.float32(1.5), "b": np.arange(3), "c": float("nan"), "Patient_Birth": 1,
                           "list": [{"patientID": 1, "k": np.int64(2)}], "p": Path("/x")})
    assert out == {"a": 1.5, "b": [0, 1, 2], "c": None, "list": [{"k": 2}], "p": "/x"}
    json.dumps(out, allow_nan=False)


def test_triangle_budget_decimates_large_input(tmp_path):
    organs = organ_set(n_lat=90, n_lon=180)  # 8 x ~32k triangles
    surface = grid_surface(nx=300, ny=240)  # ~143k triangles
    n_in = sum(len(F) for _, F in organs.values()) + len(surface[1])
    assert n_in > 300_000
    sb = build_capture_scene(organs, T_prior(), surface, {"case_id": "big"}, camera_matrix=K_TEST)
    summary = write_glb(sb, tmp_path / "big.glb", max_triangles=125_000)
    gltf, bin_data = read_glb((tmp_path / "big.glb").read_bytes())
    n_out = count_triangles(gltf)
    assert n_out <= 125_000
    assert n_out == summary.triangles
    assert n_out > 0.8 * 125_000 - 3000  # used most of the budget, didn't over-decimate
    # The pre-op structures come at display resolution (their share of the budget), the surface gets the rest.
    assert set(summary.decimated) == {"stereo_surface"}
    bladder = gltf["accessors"][primitive(gltf, by_name(gltf)["bladder"])["indices"]]["count"] // 3
    assert bladder < len(organs["bladder"][1])
    assert gltf["scenes"][0]["extras"]["decimated"]["stereo_surface"][1] == summary.decimated["stereo_surface"][1]
    # Decimated texture coordinates still belong to their vertices (kept vertices are original ones).
    names = by_name(gltf)
    prim = primitive(gltf, names["stereo_surface"])
    P = accessor_array(gltf, bin_data, prim["attributes"]["POSITION"]).astype(float)
    uv = accessor_array(gltf, bin_data, prim["attributes"]["TEXCOORD_0"]).astype(float)
    w, h = 320, 256
    X, Y = uv[:, 0] * w, uv[:, 1] * h
    np.testing.assert_allclose(P[:, 0], (X - 160) * P[:, 2] / 300, atol=1e-3)
    np.testing.assert_allclose(P[:, 1], (Y - 128) * P[:, 2] / 300, atol=1e-3)
    # No limit: nothing decimated.
    full = SceneBuilder()
    full.add_mesh("m", *organs["bladder"], (1, 1, 1, 1))
    full.to_glb(max_triangles=None)
    assert full.last_summary.decimated == {}


def test_cluster_decimate_keeps_shape():
    V, F = uv_sphere(20.0, n_lat=80, n_lon=160)
    for target in (20_000, 5_000, 800):
        V2, F2, kept = cluster_decimate(V, F, target)
        assert 0.8 * target <= len(F2) <= target
        np.testing.assert_array_equal(V2, V[kept])
        r = np.linalg.norm(V2, axis=1)
        np.testing.assert_allclose(r, 20.0, atol=1e-9)  # vertices stay on the surface
        # Signed volume (outward winding preserved) close to the sphere's.
        vol = np.einsum("ij,ij->i", V2[F2[:, 0]], np.cross(V2[F2[:, 1]], V2[F2[:, 2]])).sum() / 6
        assert vol == pytest.approx(4 / 3 * np.pi * 20**3, rel=0.03)
    V3, F3, _ = cluster_decimate(V, F, 10 ** 9)
    assert len(F3) == len(F)


def test_budget_allocation():
    t = allocate_triangle_budget({"a": 100_000, "b": 50_000, "c": 10}, 120_000)
    assert 119_990 <= sum(t.values()) <= 120_000
    assert t["a"] == pytest.approx(2 * t["b"], abs=2) and t["c"] < 10  # proportional
    assert allocate_triangle_budget({"a": 10}, 100) == {"a": 10}


def test_clean_mesh_and_edges():
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 5, 5], [1, 1, 0]], float)
    F = np.array([[0, 1, 2], [2, 1, 0], [0, 0, 1], [1, 4, 2]])
    V2, F2, kept = clean_mesh(V, F)
    assert kept.tolist() == [0, 1, 2, 4]  # unreferenced vertex 3 dropped
    assert F2.tolist() == [[0, 1, 2], [1, 3, 2]]  # duplicate (either winding) and degenerate dropped
    assert sorted(map(tuple, unique_edges(F2).tolist())) == [(0, 1), (0, 2), (1, 2), (1, 3), (2, 3)]


def test_points_and_nodes(tmp_path):
    sb = SceneBuilder({"capture_id": "x"})
    root = sb.add_node("root", matrix=np.diag([0.001, 0.001, 0.001, 1.0]))
    pts = np.random.default_rng(0).normal(size=(500, 3))
    sb.add_points("points", pts, colors=np.tile([0.2, 0.4, 0.6], (500, 1)), parent=root)
    sb.add_mesh("tri", [[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]], (0, 1, 0), parent=root)
    summary = write_glb(sb, tmp_path / "p.glb")
    assert [p.name for p in tmp_path.iterdir()] == ["p.glb"]  # atomic write leaves no temp file
    gltf, bin_data = read_glb((tmp_path / "p.glb").read_bytes())
    names = by_name(gltf)
    prim = primitive(gltf, names["points"])
    assert prim["mode"] == _MODE_POINTS and summary.points == 500
    C = accessor_array(gltf, bin_data, prim["attributes"]["COLOR_0"])
    assert C.dtype == np.uint8 and C[0].tolist() == [51, 102, 153, 255]
    assert gltf["nodes"][names["root"]]["children"] == [names["points"], names["tri"]]


def test_bad_input_is_refused():
    sb = SceneBuilder()
    with pytest.raises(ValueError, match="vertices"):
        sb.add_mesh("m", np.zeros((3, 2)), [[0, 1, 2]], (1, 0, 0, 1))
    with pytest.raises(ValueError, match="out of range"):
        sb.add_mesh("m", np.zeros((3, 3)), [[0, 1, 3]], (1, 0, 0, 1))
    with pytest.raises(ValueError, match="color"):
        sb.add_mesh("m", np.eye(3), [[0, 1, 2]], (2, 0, 0, 1))
    with pytest.raises(ValueError, match="NaN"):
        sb.add_mesh("m", [[0, 0, np.nan], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]], (1, 0, 0))
    with pytest.raises(ValueError, match="uv"):
        sb.add_textured_mesh("s", np.eye(3), [[0, 1, 2]], np.zeros((2, 2)), np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(ValueError, match="PNG nor JPEG"):
        sb.add_textured_mesh("s", np.eye(3), [[0, 1, 2]], np.zeros((3, 2)), b"not an image")
    with pytest.raises(ValueError, match="parent"):
        sb.add_node("n", parent=7)
    with pytest.raises(ValueError, match="4x4"):
        build_capture_scene({}, np.eye(3), camera_matrix=K_TEST)
    with pytest.raises(TypeError, match="camera_matrix"):
        build_capture_scene({}, np.eye(4))  # every capture scene has the endoscope camera
    with pytest.raises(ValueError, match="not a GLB"):
        read_glb(b"\0" * 40)


def test_empty_mesh_becomes_empty_node():
    sb = SceneBuilder()
    sb.add_mesh("empty", np.zeros((0, 3)), np.zeros((0, 3), int), (1, 1, 1, 1))
    gltf, _ = read_glb(sb.to_glb())
    assert gltf["nodes"][0]["name"] == "empty" and "mesh" not in gltf["nodes"][0]


def test_texture_bytes_pass_through():
    import cv2

    V, F, uv, img = grid_surface(nx=20, ny=16)
    ok, jpg = cv2.imencode(".jpg", img)
    K = np.array([[300.0, 0, 100], [0, 300.0, 100], [0, 0, 1]])
    sb = build_capture_scene({}, np.eye(4), (V, F, uv, jpg.tobytes()), camera_matrix=K)
    gltf, bin_data = read_glb(sb.to_glb())
    # The aspect ratio comes from the JPEG's own header (320x256), not from K.
    assert gltf["cameras"][0]["perspective"]["aspectRatio"] == pytest.approx(320 / 256)
    image = gltf["images"][0]
    assert image["mimeType"] == "image/jpeg"
    view = gltf["bufferViews"][image["bufferView"]]
    assert bin_data[view["byteOffset"] : view["byteOffset"] + view["byteLength"]] == jpg.tobytes()


def test_planning_scene(tmp_path):
    organs = organ_set(n_lat=16, n_lon=32)
    sb = build_planning_scene(organs, {"case_id": "demo-001", "patient_name": "X"})
    write_glb(sb, tmp_path / "planning.glb")
    gltf, _ = read_glb((tmp_path / "planning.glb").read_bytes())
    names = by_name(gltf)
    M = node_matrix(gltf["nodes"][names["mri"]])
    np.testing.assert_allclose(M, T_LPS_TO_GLTF)
    R = M[:3, :3] / 0.001
    assert np.linalg.det(R) == pytest.approx(1.0)  # a rotation: viewers can decompose it to TRS
    np.testing.assert_allclose(R @ [0, 0, 1], [0, 1, 0])  # superior is up
    assert primitive(gltf, names["prostate"])["mode"] == _MODE_LINES
    assert "patient_name" not in gltf["scenes"][0]["extras"]


def _validate(path: Path) -> dict:
    node = shutil.which("node")
    if node is None:
        pytest.skip("node is not installed (needed for the Khronos glTF validator)")
    if not (VALIDATOR_DIR / "node_modules" / "gltf-validator").exists():
        pytest.skip("gltf-validator not installed: run `npm ci` in tests/gltf_validator")
    proc = subprocess.run([node, str(VALIDATOR_DIR / "validate.mjs"), str(path)], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode in (0, 1), proc.stderr
    return json.loads(proc.stdout)


def _issues(report) -> str:
    return json.dumps([m for m in report["issues"]["messages"] if m["severity"] <= 1], indent=1)


def test_khronos_validator_capture_scene(capture_glb):
    report = _validate(capture_glb["path"])
    assert report["issues"]["numErrors"] == 0, _issues(report)
    assert report["issues"]["numWarnings"] == 0, _issues(report)
    assert "KHR_materials_unlit" in report["info"]["extensionsUsed"]


def test_khronos_validator_decimated_and_planning_scenes(tmp_path):
    organs = organ_set(n_lat=60, n_lon=120)
    sb = build_capture_scene(organs, T_prior(), grid_surface(nx=200, ny=160), {"case_id": "v"}, camera_matrix=K_TEST)
    write_glb(sb, tmp_path / "small_budget.glb", max_triangles=20_000)
    assert sb.last_summary.triangles <= 20_000
    planning = build_planning_scene(organs, {"case_id": "v"})
    planning.add_points("points", np.random.default_rng(1).normal(size=(100, 3)), np.ones((100, 3)))
    write_glb(planning, tmp_path / "planning.glb")
    write_glb(SceneBuilder({"case_id": "v"}), tmp_path / "empty.glb")
    for name in ("small_budget.glb", "planning.glb", "empty.glb"):
        report = _validate(tmp_path / name)
        assert report["issues"]["numErrors"] == 0, _issues(report)
        assert report["issues"]["numWarnings"] == 0, _issues(report)


def test_khronos_validator_catches_a_broken_file(tmp_path):
    """The harness itself: a GLB with a wrong POSITION bound must be reported."""
    sb = SceneBuilder()
    sb.add_mesh("tri", [[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]], (0, 1, 0))
    gltf, bin_data = read_glb(sb.to_glb())
    gltf["accessors"][0]["max"] = [5.0, 5.0, 5.0]
    (tmp_path / "broken.glb").write_bytes(pack_glb(gltf, [bin_data]))
    report = _validate(tmp_path / "broken.glb")
    assert report["issues"]["numErrors"] >= 1
    assert any(m["code"] == "ACCESSOR_MAX_MISMATCH" for m in report["issues"]["messages"])


def test_phantom_capture_scene(phantom_dir, tmp_path):
    """The phantom's true organ meshes (~250k triangles) and a surface from its depth map."""
    from ralpmr.io.calibration import StereoCalibration
    from ralpmr.transforms import transform_from_list

    truth = json.loads((phantom_dir / "truth" / "truth.json").read_text())
    calib = StereoCalibration.from_dict(truth["calibration"])
    meshes = {}
    for f in sorted((phantom_dir / "truth" / "meshes").glob("*.npz")):
        if f.stem != "tissue":
            z = np.load(f)
            meshes[f.stem] = (z["vertices"], z["faces"])
    depth = np.load(phantom_dir / "truth" / "depth_left.npy")
    step = 8
    ys, xs = np.mgrid[0 : depth.shape[0] : step, 0 : depth.shape[1] : step]
    Z = depth[ys, xs]
    import cv2

    w, h = calib.image_size
    pix = np.stack([xs, ys], -1).reshape(-1, 1, 2).astype(float)
    norm = cv2.undistortPoints(pix, calib.left.K, calib.left.dist).reshape(ys.shape + (2,))
    V = np.concatenate([norm * Z[..., None], Z[..., None]], axis=-1).reshape(-1, 3)
    uv = np.stack([(xs + 0.5) / w, (ys + 0.5) / h], -1).reshape(-1, 2)
    ny, nx = ys.shape
    idx = np.arange(nx * ny).reshape(ny, nx)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    F = np.concatenate([np.stack([a, c, b], 1), np.stack([b, c, d], 1)])
    ok = np.isfinite(V).all(axis=1)
    F = F[ok[F].all(axis=1)]
    V = np.where(ok[:, None], V, 0.0)
    left_png = (phantom_dir / "case" / "intraop" / "left.png").read_bytes()
    T = transform_from_list(truth["T_mri_to_camera"])
    sb = build_capture_scene(meshes, T, (V, F, uv, left_png), {"case_id": "phantom", "capture_id": "t"},
                             camera_matrix=calib.left.K)
    summary = write_glb(sb, tmp_path / "scene.glb")
    assert sum(len(f) for _, f in meshes.values()) > 125_000 and summary.triangles <= 125_000
    gltf, _ = read_glb((tmp_path / "scene.glb").read_bytes())
    assert gltf["images"][0]["mimeType"] == "image/png"
    report = _validate(tmp_path / "scene.glb")
    assert report["issues"]["numErrors"] == 0, _issues(report)


def test_display_meshes_made_once_give_the_same_scene(tmp_path):
    """Pre-op's stored display meshes and the raw models give the same capture scene, within the budget."""
    organs = organ_set(n_lat=90, n_lon=180)  # 8 x ~32k triangles: decimated
    display = prepare_display_meshes(organs)
    solid = sum(len(F) for name, (_, F) in display.meshes.items() if name != "prostate")  # not the wireframe
    assert solid <= PREOP_DISPLAY_TRIANGLES and len(display.meshes["prostate"][1]) <= 3_000
    assert set(display.normals) == set(organs) - {"prostate"}
    stored = DisplayMeshes.from_npz(display.to_npz_bytes())
    for k, (V, F) in display.meshes.items():
        np.testing.assert_array_equal(stored.meshes[k][0], V)
        np.testing.assert_array_equal(stored.meshes[k][1], F)
    surface = grid_surface(nx=300, ny=240)
    extras = {"case_id": "d", "created_utc": "2026-12-17T00:00:00Z"}
    from_models = build_capture_scene(organs, T_prior(), surface, extras, camera_matrix=K_TEST).to_glb()
    sb = build_capture_scene(stored, T_prior(), surface, extras, camera_matrix=K_TEST)
    assert sb.to_glb() == from_models
    summary = sb.last_summary
    assert summary.triangles <= 125_000 and set(summary.decimated) == {"stereo_surface"}  # pre-op kept as stored
    gltf, _ = read_glb(from_models)
    assert "endoscope" in by_name(gltf)
    with pytest.raises(ValueError, match="display-meshes"):
        DisplayMeshes.from_npz(_npz_without_format())


def test_a_scene_encoded_before_its_pose_gives_the_same_bytes():
    """prepare() while the pose is unknown, then the pose and a point cloud: the bytes of one go."""
    from ralpmr.scene.masked import add_masked_points
    from ralpmr.scene.rules import set_capture_pose

    organs, surface = organ_set(n_lat=30, n_lon=60), grid_surface(nx=120, ny=100)
    extras = {"case_id": "d", "created_utc": "2026-12-17T00:00:00Z"}
    points = np.array([[0.0, 0.0, 50.0], [3.0, 1.0, 60.0]])
    at_once = build_capture_scene(organs, T_prior(), surface, extras, camera_matrix=K_TEST)
    add_masked_points(at_once, points)
    early = build_capture_scene(organs, np.eye(4), surface, extras, camera_matrix=K_TEST)
    early.prepare()
    set_capture_pose(early, T_prior())
    add_masked_points(early, points)
    assert early.to_glb() == at_once.to_glb() and early.to_glb() == at_once.to_glb()  # twice: prepared work kept
    gltf, _ = read_glb(early.to_glb())
    preop = gltf["nodes"][by_name(gltf)["preop"]]
    assert np.allclose(np.asarray(preop["matrix"]).reshape(4, 4).T, T_prior())
    assert np.allclose(preop["extras"]["T_mri_to_camera"], T_prior())
    early.add_mesh("late", [[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]], (1, 0, 0, 1))  # the budget changes
    late = read_glb(early.to_glb())[0]
    assert "late" in by_name(late) and len(late["meshes"]) == len(gltf["meshes"]) + 1


def _npz_without_format() -> bytes:
    import io

    out = io.BytesIO()
    np.savez(out, x=np.zeros(3))
    return out.getvalue()
