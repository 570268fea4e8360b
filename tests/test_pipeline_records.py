"""The typed records: a registration.json round-trips unchanged; Preop carries the pre-op arrays."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ralpmr.io.atomic import to_json
from ralpmr.pipeline.records import Preop, Registration, history_entry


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
