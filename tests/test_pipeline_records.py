"""The typed records: a registration.json round-trips unchanged; Preop carries the pre-op arrays and reads back."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ralpmr.errors import InputDataError
from ralpmr.io.atomic import to_json
from ralpmr.io.ply import write_ply
from ralpmr.phantom.shapes import icosphere
from ralpmr.pipeline.records import Preop, Registration, history_entry, load_preop, read_display
from ralpmr.scene.display import DISPLAY_MESHES_NAME, prepare_display_meshes


def _doc() -> dict:
    T = np.eye(4)
    T[:3, 3] = [1.5, -2.25, 120.0]
    return {
        "status": "ok",
        "reason": "",
        "T_mri_to_camera": T.tolist(),
        "mean_residual_mm": 0.41,
        "inlier_fraction": 0.93,
        "confidence": None,  # present and null stays present and null
        "fit": {"mean_residual_mm": 0.39},
        "timings_s": {"load": 0.01, "total": 0.9},
        "capture_id": "20261217T100000.000Z",
        "history": [history_entry("automatic", T, user="dr a", source="cli")],
    }


def test_a_registration_json_round_trips_to_the_same_document_and_bytes():
    doc = _doc()
    reg = Registration.from_json(doc)
    assert reg.to_json() == doc and list(reg.to_json()) == list(doc)
    text = to_json(reg.to_json())
    assert to_json(Registration.from_json(json.loads(text)).to_json()) == text
    assert reg.ok and reg.capture_id == doc["capture_id"] and reg.mean_residual_mm == 0.41
    np.testing.assert_array_equal(reg.T_mri_to_camera, np.array(doc["T_mri_to_camera"]))


def test_the_written_registration_json_reads_back_identical(viewer_cases):
    text = (viewer_cases / "demo" / "captures" / "first" / "registration.json").read_text()
    assert to_json(Registration.from_json(json.loads(text)).to_json()) == text


def test_updated_keeps_key_order_and_leaves_the_original_alone():
    reg = Registration.from_json(_doc())
    new = reg.updated(mean_residual_mm=0.5, status="failed", reason="lost", served={"queue_s": 0.1})
    keys = list(new.to_json())
    assert keys[: len(_doc())] == list(_doc()) and keys[-1] == "served"
    assert new.mean_residual_mm == 0.5 and new.status == "failed" and not new.ok
    assert reg.mean_residual_mm == 0.41 and reg.ok  # frozen: a change is a new record
    with pytest.raises(AttributeError):
        reg.status = "x"  # type: ignore[misc]


def test_a_failed_registration_without_transform_draws_identity():
    reg = Registration.from_json({"status": "failed", "reason": "no tissue", "T_mri_to_camera": None})
    assert reg.T_mri_to_camera is None and np.array_equal(reg.T, np.eye(4))
    assert reg.to_json() == {"status": "failed", "reason": "no tissue", "T_mri_to_camera": None}
    with pytest.raises(ValueError, match="4x4"):
        Registration.from_json({"status": "ok", "T_mri_to_camera": [[1, 0], [0, 1]]})


def test_preop_names_its_prostate_and_tumours():
    P = np.random.default_rng(0).normal(size=(10, 3))
    faces = np.array([[0, 1, 2]])
    preop = Preop(
        meta={"organs": {}},
        meshes={"prostate": (P, faces), "tumor_2": (P, faces), "tumor_1": (P, faces)},
        points={"prostate": P},
        normals={"prostate": -P},
    )
    assert preop.prostate_points is P and np.array_equal(preop.prostate_normals, -P)
    assert preop.tumours == ["tumor_1", "tumor_2"]


def _preop_folder(d, organs=("prostate", "urethra")):
    """A minimal ``preop/``: ``preop.json``, each organ's model and points, the display meshes."""
    V, F = icosphere(2)
    meshes = {o: (V * (20.0 + 5 * i), F) for i, o in enumerate(organs)}
    for o, (v, f) in meshes.items():
        write_ply(d / "models" / f"{o}.ply", v, f)
        write_ply(d / "points" / f"{o}.ply", v[::3], normals=V[::3])
    (d / "preop.json").write_text(json.dumps({"case_id": "t", "organs": {o: {} for o in organs}}))
    (d / DISPLAY_MESHES_NAME).write_bytes(prepare_display_meshes(meshes).to_npz_bytes())
    return meshes


def test_load_preop_reads_models_points_and_display_meshes(tmp_path):
    meshes = _preop_folder(tmp_path)
    preop = load_preop(tmp_path)
    assert preop.meta["case_id"] == "t" and preop.preop_dir == tmp_path
    for o, (V, F) in meshes.items():
        np.testing.assert_allclose(preop.meshes[o][0], V, atol=1e-5)  # PLY stores float32
        np.testing.assert_array_equal(preop.meshes[o][1], F)
        np.testing.assert_allclose(preop.points[o], V[::3], atol=1e-5)
        np.testing.assert_allclose(preop.normals[o], icosphere(2)[0][::3], atol=1e-6)
    assert preop.display is not None and set(preop.display.meshes) == set(meshes)
    assert preop.scene_meshes is preop.display


def test_display_meshes_absent_or_unreadable_fall_back_to_the_models(tmp_path):
    _preop_folder(tmp_path)
    (tmp_path / DISPLAY_MESHES_NAME).write_bytes(b"not an npz")
    assert read_display(tmp_path) is None
    (tmp_path / DISPLAY_MESHES_NAME).unlink()
    preop = load_preop(tmp_path)
    assert preop.display is None and preop.scene_meshes is preop.meshes


def test_load_preop_names_the_file_and_the_problem(tmp_path):
    with pytest.raises(InputDataError, match="no preop.json: run `ralpmr preop CASE` first"):
        load_preop(tmp_path)
    _preop_folder(tmp_path, organs=("urethra",))
    with pytest.raises(InputDataError, match="lists no prostate model") as err:
        load_preop(tmp_path)
    assert "preop.json" in str(err.value)
    _preop_folder(tmp_path)
    V, _ = icosphere(1)
    write_ply(tmp_path / "models" / "prostate.ply", V)  # a point cloud where a mesh belongs
    with pytest.raises(InputDataError, match="model PLY has no faces") as err:
        load_preop(tmp_path)
    assert "prostate.ply" in str(err.value)
