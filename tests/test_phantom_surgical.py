"""``ralpmr phantom --scene surgical``: instruments, fat, deformation and their truth."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from ralpmr.phantom.shapes import TriMesh
from ralpmr.phantom.surgical import (
    LABEL_VALUES,
    Deformation,
    cylinder_mesh,
    deform_meshes_mri,
    label_classes,
    make_surgical_scene,
)
from ralpmr.transforms import apply_transform


def _truth(d):
    return json.loads((d / "truth" / "truth.json").read_text())


def test_labels_show_organ_instrument_fat_and_other(surgical_dir):
    labels = cv2.imread(str(surgical_dir / "truth" / "labels_left.png"), cv2.IMREAD_GRAYSCALE)
    truth = _truth(surgical_dir)
    assert truth["scene"] == "surgical" and truth["label_values"] == LABEL_VALUES
    assert labels.shape == (512, 640)  # half resolution
    frac = {k: float(np.mean(labels == v)) for k, v in LABEL_VALUES.items()}
    assert 0.05 < frac["instrument"] < 0.4 and 0.01 < frac["fat"] < 0.2 and frac["organ"] > 0.1
    # the classes are the per-surface labels, grouped
    lab = np.load(surgical_dir / "truth" / "label_left.npy")
    names = truth["label_left_names"]
    inst = np.isin(lab, [i for i, n in enumerate(names) if n.startswith("instrument")])
    assert np.array_equal(inst, labels == LABEL_VALUES["instrument"])
    prostate = lab == names.index("prostate")
    assert np.all(labels[prostate] == LABEL_VALUES["organ"])


def test_instruments_float_well_in_front_of_the_tissue(surgical_dir):
    labels = cv2.imread(str(surgical_dir / "truth" / "labels_left.png"), cv2.IMREAD_GRAYSCALE)
    depth = np.load(surgical_dir / "truth" / "depth_left.npy")
    z_inst = depth[labels == LABEL_VALUES["instrument"]]
    z_tissue = depth[labels == LABEL_VALUES["organ"]]
    assert np.median(z_inst) < np.median(z_tissue) - 10.0


def test_tumour_is_displaced_by_the_deformation(surgical_dir):
    truth = _truth(surgical_dir)
    T = np.asarray(truth["T_mri_to_camera"])
    rigid = apply_transform(T, np.asarray(truth["tumor_centroid_mri"]))
    moved = np.asarray(truth["tumor_centroid_camera"])
    assert 0.02 < np.linalg.norm(moved - rigid) < 5.0
    d = truth["deformation"]
    assert 0.02 <= d["compression"] <= 0.06 and 1.5 <= np.linalg.norm(d["bump_vector_mm"]) <= 3.0
    # the rendered surfaces are the deformed ones
    for name in ("prostate", "fat_1", "instrument_1_shaft"):
        pts = np.load(surgical_dir / "truth" / "intraop_surfaces" / f"{name}.npy")
        assert pts.shape[1] == 3 and np.all(pts[:, 2] > 0)


def test_the_pre_op_mri_is_the_undeformed_anatomy(surgical_dir, phantom_dir):
    """Same seed, same case: the surgical scene only changes the intra-op views."""
    a, b = _truth(surgical_dir), _truth(phantom_dir)
    assert a["tumor_centroid_mri"] == b["tumor_centroid_mri"]
    Ta, Tb = np.asarray(a["T_mri_to_camera"]), np.asarray(b["T_mri_to_camera"])
    # the same view, the endoscope moved closer along its axis for the dissection
    assert np.allclose(Ta[:3, :3], Tb[:3, :3]) and np.allclose(Ta[:2, 3], Tb[:2, 3])
    c = np.asarray(a["prostate_center_mri"])
    assert 58.0 <= apply_transform(Ta, c)[2] <= 70.0 < apply_transform(Tb, c)[2]
    assert b["scene"] == "clean" and "tumor_centroid_camera" not in b
    labels = cv2.imread(str(phantom_dir / "truth" / "labels_left.png"), cv2.IMREAD_GRAYSCALE)
    assert set(np.unique(labels)) <= {LABEL_VALUES["other"], LABEL_VALUES["organ"]}


def test_same_rng_same_scene_and_deformation_is_smooth():
    V = np.random.default_rng(0).normal(size=(500, 3)) * [18, 14, 12] + [0, 0, 80]
    prostate = TriMesh(V, np.zeros((0, 3), int))

    class _Cam:
        K = np.array([[1100.0, 0, 640], [0, 1100, 512], [0, 0, 1]])

    class _Calib:
        left = _Cam()
        image_size = (1280, 1024)

    a = make_surgical_scene(prostate, _Calib(), np.random.default_rng(5))
    b = make_surgical_scene(prostate, _Calib(), np.random.default_rng(5))
    assert a.extra_meshes_cam.keys() == b.extra_meshes_cam.keys()
    for k in a.extra_meshes_cam:
        assert np.array_equal(a.extra_meshes_cam[k].vertices, b.extra_meshes_cam[k].vertices)
    D = a.deformation
    far = D.centre[None] + np.array([[200.0, 0.0, 0.0]])
    assert np.abs(D.displacement(far)).max() < 1e-3  # local to the gland
    # bounded and smooth: neighbouring points move alike
    p = V[:100]
    u, u2 = D.displacement(p), D.displacement(p + 0.1)
    assert np.abs(u).max() < 6.0 and np.abs(u - u2).max() < 0.1
    # an LPS mesh deformed through the camera frame comes back in LPS
    T = np.eye(4)
    T[:3, 3] = [1, 2, 3]
    out = deform_meshes_mri({"x": TriMesh(p, np.zeros((0, 3), int))}, T, D)
    assert np.allclose(apply_transform(T, out["x"].vertices), D(apply_transform(T, p)))


def test_cylinder_is_closed_and_outward():
    from ralpmr.geometry import mesh_centroid

    m = cylinder_mesh(np.zeros(3), np.array([0.0, 0.0, 10.0]), 4.0)
    a, b, c = (m.vertices[m.faces[:, i]] for i in range(3))
    volume = np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0
    assert volume == pytest.approx(np.pi * 16 * 10, rel=0.02)  # positive: outward winding
    assert np.allclose(mesh_centroid(m.vertices, m.faces), [0, 0, 5], atol=1e-6)


def test_label_classes_maps_surfaces():
    lab = np.array([[-1, 0, 1, 2, 3]])
    out = label_classes(lab, ["tissue", "prostate", "fat_1", "instrument_2_jaw_a"], {"prostate"})
    assert out.tolist() == [[0, 0, 1, 3, 2]]


def test_cli_rejects_bad_scene_and_scale(tmp_path, capsys):
    from ralpmr.cli.main import main

    with pytest.raises(SystemExit) as exc:
        main(["phantom", str(tmp_path / "p"), "--scene", "messy"])
    assert exc.value.code == 2
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:  # a usage error (2), like --scene's, no longer exit 1 after parsing
        main(["phantom", str(tmp_path / "p"), "--image-scale", "3"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "argument --image-scale: expected a number at least 0.2 and at most 1, got '3'" in err
