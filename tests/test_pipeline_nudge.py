"""``ralpmr.pipeline.nudge`` from the scene prior: the manual alignment of a failed capture (pipeline and CLI).

The capture is made to fail by the pipeline itself (acceptance limits no fit meets), so its scene has no
structures and its ``registration.json`` holds the rejected pose, as a failed surgical capture's does.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from conftest import make_failed_capture

from ralpmr.cli.main import main
from ralpmr.errors import CaseError, InputDataError
from ralpmr.io.ply import read_ply
from ralpmr.pipeline.nudge import SCENE_PRIOR, nudge_capture, revert_capture, scene_prior_pose
from ralpmr.scene.glb import read_glb
from ralpmr.transforms import R_LPS_TO_CAMERA_PRIOR, apply_transform, make_transform, rotation_angle_deg


@pytest.fixture(scope="module")
def case(viewer_cases, tmp_path_factory):
    """A writable copy of the viewer's demo case with one capture, ``failed``, made to fail."""
    root = tmp_path_factory.mktemp("nudge-prior") / "demo"
    shutil.copytree(viewer_cases / "demo", root, symlinks=True)
    make_failed_capture(root, "failed")
    return root


def _copy(case, capture: str) -> str:
    """A fresh copy of the failed capture (the tests change theirs)."""
    shutil.copytree(case / "captures" / "failed", case / "captures" / capture, symlinks=True)
    return capture


def _reg(case, capture: str) -> dict:
    return json.loads((case / "captures" / capture / "registration.json").read_text())


def _structures(path) -> list[str]:
    gltf, _ = read_glb(path.read_bytes())
    preop = next(n for n in gltf["nodes"] if n.get("name") == "preop")
    return [gltf["nodes"][i]["name"] for i in preop.get("children", [])]


def test_the_scene_prior_is_the_view_prior_placed_on_the_tissue_not_the_rejected_pose(case):
    reg = _reg(case, "failed")
    T_prior = scene_prior_pose(case, "failed")
    np.testing.assert_allclose(T_prior[:3, :3], R_LPS_TO_CAMERA_PRIOR, atol=1e-12)  # the prior fixes the rotation
    np.testing.assert_array_equal(T_prior, scene_prior_pose(case, "failed"))  # the same start every time
    T_rejected = np.array(reg["T_mri_to_camera"])
    assert rotation_angle_deg(T_prior[:3, :3], T_rejected[:3, :3]) > 0.1
    # placed on the data: the prostate lands within a few mm of where it is (the phantom's truth)
    prostate = read_ply(case / "preop" / "points" / "prostate.ply")["vertices"].mean(axis=0)
    T_true = np.array(json.loads((case / "truth" / "truth.json").read_text())["T_mri_to_camera"])
    gap = np.linalg.norm(apply_transform(T_prior, prostate[None])[0] - apply_transform(T_true, prostate[None])[0])
    assert gap < 10.0, gap


def test_a_failed_capture_aligned_from_the_prior_is_a_correction_in_a_new_revision(case):
    capture = _copy(case, "aligned")
    folder = case / "captures" / capture
    before = _reg(case, capture)
    auto_scene = (folder / "scene_auto.glb").read_bytes()
    assert _structures(folder / "scene.glb") == []  # a failed capture's scene draws nothing pose-dependent
    T_prior = scene_prior_pose(case, capture)
    T_corr = make_transform(np.eye(3), np.array([1.5, -0.5, 2.0]))
    reg = nudge_capture(
        case, capture, T_correction=T_corr, from_prior=True, user="surgeon", source="viewer", base_entry=0
    ).to_json()
    assert reg == _reg(case, capture)
    entry = reg["history"][-1]
    assert [h["action"] for h in reg["history"]] == ["automatic", "nudge"]
    assert entry["source"] == "viewer" and entry["user"] == "surgeon" and entry["time_utc"]
    assert entry["started_from"] == SCENE_PRIOR
    np.testing.assert_allclose(entry["T_start_mri_to_camera"], T_prior, atol=1e-9)
    np.testing.assert_allclose(reg["T_mri_to_camera"], T_corr @ T_prior, atol=1e-9)  # not applied to the rejected pose
    # recorded as every manual correction is: ok, the automatic result (failed, its reason, its pose) kept
    assert (reg["status"], reg["reason"]) == ("ok", "manually corrected")
    assert (reg["status_auto"], reg["reason_auto"]) == ("failed", before["reason"])
    np.testing.assert_allclose(reg["T_mri_to_camera_auto"], before["T_mri_to_camera"])
    # a new revision with the structures; the automatic one untouched
    assert (folder / "scene.glb").resolve().parent.name == "0001"
    assert "prostate" in _structures(folder / "scene.glb")
    assert (folder / "scene_auto.glb").read_bytes() == auto_scene
    assert json.loads((folder / "revisions" / "0000" / "registration.json").read_text()) == before
    report = (folder / "report.md").read_text()
    assert "**Registration: ok** — manually corrected" in report
    assert f"The automatic registration **failed** ({before['reason']})" in report
    # undo to the rejected automatic entry stays refused; a page still showing entry 0 cannot save over entry 1
    with pytest.raises(CaseError, match="automatic registration, which failed"):
        revert_capture(case, capture, 0, source="viewer")
    with pytest.raises(CaseError, match="changed since this correction was started"):
        nudge_capture(case, capture, T_correction=T_corr, from_prior=True, source="viewer", base_entry=0)
    assert not (folder / "revisions" / "0002").exists()


def test_a_plain_nudge_of_a_failed_capture_is_refused_not_saved_as_ok(case, capsys):
    """Its pose is the one the registration rejected and nothing drew: a 1° turn of it was saved as 'ok'."""
    capture = _copy(case, "plain")
    folder = case / "captures" / capture
    before = (folder / "registration.json").read_text()
    assert not np.array_equal(json.loads(before)["T_mri_to_camera"], np.eye(4))  # a pose, not "no pose"
    with pytest.raises(CaseError, match="its pose was rejected.*--from-prior"):
        nudge_capture(case, capture, rotate_deg=(0, 0, 1))
    assert main(["nudge", str(case), capture, "--rotate-deg", "0", "0", "1"]) == 1
    assert "registration failed" in capsys.readouterr().err
    assert (folder / "registration.json").read_text() == before and not (folder / "revisions" / "0001").exists()
    # once aligned from the prior it is the surgeon's pose: a plain nudge corrects that one
    nudge_capture(case, capture, from_prior=True)
    assert nudge_capture(case, capture, rotate_deg=(0, 0, 1)).to_json()["status"] == "ok"


def test_a_prior_start_and_a_given_registration_are_not_both_a_start(case, tmp_path):
    given = tmp_path / "given.json"
    given.write_text(json.dumps({"T_mri_to_camera": np.eye(4).tolist()}))
    with pytest.raises(InputDataError, match="not both"):
        nudge_capture(case, "failed", from_prior=True, registration_path=given)
    assert _reg(case, "failed")["status"] == "failed"


def test_a_capture_without_tissue_points_has_no_prior_to_start_from(case):
    from ralpmr.io.digest import file_sha256
    from ralpmr.io.ply import write_ply

    capture = _copy(case, "no-points")
    points = case / "captures" / capture / "points.ply"
    points.unlink()  # a link into the capture's first revision's files: replace, never write through it
    write_ply(points, np.array([[0.0, 0.0, 50.0]]))
    reg = (case / "captures" / capture / "registration.json").resolve()  # as the capture would have recorded it
    reg.write_text(json.dumps({**json.loads(reg.read_text()), "points_sha256": file_sha256(points)}))
    with pytest.raises(CaseError, match="nothing to place the scene prior on"):
        nudge_capture(case, capture, from_prior=True)
    assert _reg(case, capture)["status"] == "failed"


def test_ralpmr_nudge_from_prior_aligns_a_failed_capture_and_says_so_in_help(case, capsys):
    capture = _copy(case, "cli")
    T_prior = scene_prior_pose(case, capture)
    assert main(["nudge", str(case), capture, "--from-prior", "--translate-mm", "2", "0", "0", "--user", "dr a"]) == 0
    reg = _reg(case, capture)
    assert reg["status"] == "ok" and reg["history"][-1]["source"] == "cli"
    assert reg["history"][-1]["started_from"] == SCENE_PRIOR and reg["history"][-1]["user"] == "dr a"
    np.testing.assert_allclose(np.array(reg["T_mri_to_camera"])[:3, 3], T_prior[:3, 3] + [2, 0, 0], atol=1e-9)
    with pytest.raises(SystemExit) as usage:
        main(["nudge", str(case), capture, "--from-prior", "--use-registration", "x.json"])
    assert usage.value.code == 2
    with pytest.raises(SystemExit):
        main(["nudge", "--help"])
    assert "--from-prior" in capsys.readouterr().out
