import numpy as np
import pytest

from ralpmr.errors import InputDataError
from ralpmr.io.ply import read_ply, write_ply


def test_points_with_colors_and_normals(tmp_path):
    rng = np.random.default_rng(0)
    v = rng.normal(size=(100, 3)) * 20
    c = rng.integers(0, 255, size=(100, 3), dtype=np.uint8)
    n = rng.normal(size=(100, 3))
    write_ply(tmp_path / "p.ply", v, colors=c, normals=n)
    d = read_ply(tmp_path / "p.ply")
    np.testing.assert_allclose(d["vertices"], v, atol=1e-4)
    np.testing.assert_array_equal(d["colors"], c)
    np.testing.assert_allclose(d["normals"], n, atol=1e-5)
    assert d["faces"] is None


def test_mesh(tmp_path):
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    write_ply(tmp_path / "m.ply", v, faces=f)
    d = read_ply(tmp_path / "m.ply")
    np.testing.assert_array_equal(d["faces"], f)


def test_bad_files(tmp_path):
    with pytest.raises(InputDataError, match="no such"):
        read_ply(tmp_path / "missing.ply")
    (tmp_path / "bad.ply").write_bytes(b"garbage")
    with pytest.raises(InputDataError, match="bad.ply"):
        read_ply(tmp_path / "bad.ply")


def test_fast_path_agrees_with_trimesh(tmp_path):
    import trimesh

    rng = np.random.default_rng(2)
    v = rng.normal(size=(50, 3))
    f = rng.integers(0, 50, size=(30, 3))
    c = rng.integers(0, 255, size=(50, 3), dtype=np.uint8)
    write_ply(tmp_path / "m.ply", v, faces=f, colors=c)
    d = read_ply(tmp_path / "m.ply")
    t = trimesh.load(tmp_path / "m.ply", process=False)
    np.testing.assert_allclose(d["vertices"], t.vertices, atol=1e-6)
    np.testing.assert_array_equal(d["faces"], t.faces)


def test_ascii_ply_goes_through_trimesh(tmp_path):
    (tmp_path / "a.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                                    "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
                                    "0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    d = read_ply(tmp_path / "a.ply")
    assert d["vertices"].shape == (3, 3) and d["faces"].tolist() == [[0, 1, 2]]


def test_garbled_faces_and_coordinates_are_named(tmp_path):
    # a garbled binary PLY still parses: before, its faces indexed vertices it does not have
    # (an IndexError far away) and NaN coordinates went on into the registration
    V = np.random.default_rng(0).normal(size=(10, 3))
    F = np.array([[0, 1, 2], [2, 3, 4]])
    bad_faces = tmp_path / "faces.ply"
    write_ply(bad_faces, V, F + np.array([[0, 0, 0], [0, 0, 90]]))
    with pytest.raises(InputDataError, match=r"faces\.ply: 1 faces index vertices the file does not have"):
        read_ply(bad_faces)
    V[3] = np.nan
    nan = tmp_path / "nan.ply"
    write_ply(nan, V)
    with pytest.raises(InputDataError, match=r"nan\.ply: 1 vertices are not finite"):
        read_ply(nan)
    ascii_path = tmp_path / "ascii.ply"
    ascii_path.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                          "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
                          "0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n")
    with pytest.raises(InputDataError, match="ascii.ply: 1 faces index"):
        read_ply(ascii_path)
