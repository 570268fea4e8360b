"""The capture on a surgical view: scene understanding, honest status, masked regions shown."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from ralpmr.phantom.surgical import LABEL_VALUES
from ralpmr.pipeline.capture import run_capture
from ralpmr.pipeline.preop import run_preop
from ralpmr.scene.glb import read_glb
from ralpmr.transforms import apply_transform, rotation_angle_deg

ORGANS = ["prostate", "tumor_1", "bladder", "urethra"]


@pytest.fixture(scope="module")
def capture(surgical_dir, tmp_path_factory):
    root = tmp_path_factory.mktemp("surgical") / "case"
    shutil.copytree(surgical_dir / "case", root)
    shutil.copytree(surgical_dir / "truth", root / "truth")
    run_preop(root, organs=ORGANS, write_scene=False)
    res = run_capture(root, root / "intraop" / "left.png", root / "intraop" / "right.png", capture_id="s1")
    return root, res


def test_registration_reports_confidence_and_what_was_masked(capture):
    root, res = capture
    reg = json.loads((res.folder / "registration.json").read_text())
    assert reg["status"] in ("ok", "failed") and "T_mri_to_camera" in reg
    assert 0.0 <= reg["confidence"] <= 1.0 and reg["predicted_tre_mm"] > 0
    su = reg["scene_understanding"]
    assert su["masked_fraction"]["instrument"] > 0.05 and su["masked_fraction"]["fat"] > 0.01
    assert 0 < su["n_masked"] < su["n_points"]
    assert {"bladder", "urethra"} <= set(su["context_structures"])
    report = (res.folder / "report.md").read_text()
    assert "confidence" in report and "predicted_tre_mm" in report


def test_an_ok_status_is_right_at_the_displaced_tumour(capture):
    """The status must not lie: ok means within 5° and 3 mm of the truth (the displaced tumour)."""
    root, res = capture
    reg = json.loads((res.folder / "registration.json").read_text())
    truth = json.loads((root / "truth" / "truth.json").read_text())
    T = np.asarray(reg["T_mri_to_camera"])
    T_true = np.asarray(truth["T_mri_to_camera"])
    rot = rotation_angle_deg(T[:3, :3], T_true[:3, :3])
    tre = np.linalg.norm(
        apply_transform(T, np.asarray(truth["tumor_centroid_mri"])) - np.asarray(truth["tumor_centroid_camera"])
    )
    if reg["status"] == "ok":
        assert rot <= 5.0 and tre <= 3.0
        assert reg["predicted_tre_mm"] <= 3.0
    else:
        assert reg["reason"]
    # the prediction bounds the error it predicts (it is ~ a 90 % bound; this case is inside it)
    assert tre <= reg["predicted_tre_mm"]


def test_reconstruct_then_register_masks_as_capture_does(capture, tmp_path):
    """The documented path reconstruct → register: the left image reconstruct recorded is segmented, so the
    status covers the view as capture's does (unmasked, 6 of 7 surgical views were ok at 9–21° off)."""
    from ralpmr.cli.main import main

    root, res = capture
    left, right = root / "intraop" / "left.png", root / "intraop" / "right.png"
    rec = tmp_path / "rec"
    assert main(["reconstruct", "--left", str(left), "--right", str(right), "--calibration",
                 str(root / "calibration.json"), "-o", str(rec), "-q"]) == 0
    out = tmp_path / "registration.json"
    rc = main(["register", str(root), "--points", str(rec / "points.ply"), "-o", str(out), "-q"])
    reg = json.loads(out.read_text())
    assert rc == (0 if reg["status"] == "ok" else 3)
    assert reg["inputs"]["left"] == str(left)
    su = reg["scene_understanding"]
    assert su["masked_fraction"]["instrument"] > 0.05 and su["n_deformed"] > 0
    captured = json.loads((res.folder / "registration.json").read_text())
    assert reg["status"] == captured["status"]
    T, T_capture = np.asarray(reg["T_mri_to_camera"]), np.asarray(captured["T_mri_to_camera"])
    assert rotation_angle_deg(T[:3, :3], T_capture[:3, :3]) < 2.0  # the points went through a float32 PLY
    # --unmasked: every point fitted, as before (no scene understanding)
    main(["register", str(root), "--points", str(rec / "points.ply"), "--unmasked", "-o", str(out), "-q", "--force"])
    assert "scene_understanding" not in json.loads(out.read_text())


def test_masked_regions_are_shown_in_overlay_and_scene(capture):
    root, res = capture
    overlay = cv2.cvtColor(cv2.imread(str(res.folder / "overlay.png")), cv2.COLOR_BGR2RGB).astype(int)
    left = cv2.cvtColor(cv2.imread(str(root / "intraop" / "left.png")), cv2.COLOR_BGR2RGB).astype(int)
    labels = cv2.imread(str(root / "truth" / "labels_left.png"), cv2.IMREAD_GRAYSCALE)
    inst = labels == LABEL_VALUES["instrument"]
    # tinted towards the instrument colour (mint green): blue rises over red inside the mask
    shift = (overlay[..., 2] - overlay[..., 0]) - (left[..., 2] - left[..., 0])
    assert np.median(shift[inst]) > 20
    gltf, _ = read_glb((res.folder / "scene.glb").read_bytes())
    assert "masked_points" in {n.get("name") for n in gltf["nodes"]}


def test_a_zero_nudge_of_a_surgical_capture_redraws_its_masks(capture):
    """The instruments, fat and deformed tissue stay tinted after a correction (they used to vanish)."""
    from ralpmr.pipeline.nudge import nudge_capture

    root, res = capture
    status = json.loads((res.folder / "registration.json").read_text())["status"]
    nudge_capture(root, "s1", from_prior=status == "failed")  # a failed pose is not corrected, only replaced
    assert (res.folder / "revisions" / "0001").is_dir()
    nudged = cv2.cvtColor(cv2.imread(str(res.folder / "overlay.png")), cv2.COLOR_BGR2RGB).astype(int)
    left = cv2.cvtColor(cv2.imread(str(root / "intraop" / "left.png")), cv2.COLOR_BGR2RGB).astype(int)
    inst = cv2.imread(str(root / "truth" / "labels_left.png"), cv2.IMREAD_GRAYSCALE) == LABEL_VALUES["instrument"]
    shift = (nudged[..., 2] - nudged[..., 0]) - (left[..., 2] - left[..., 0])
    assert np.median(shift[inst]) > 20
    if status == "ok":  # a failed one gets its outlines and loses its banner: then only the masks are the same
        auto = cv2.cvtColor(cv2.imread(str(res.folder / "overlay_auto.png")), cv2.COLOR_BGR2RGB).astype(int)
        np.testing.assert_array_equal(nudged, auto)


def test_a_nudged_surgical_scene_keeps_the_masked_points(capture):
    """Runs last: it changes the module's capture (a nudge makes a new revision)."""
    from ralpmr.pipeline.nudge import nudge_capture

    root, res = capture
    status = json.loads((res.folder / "registration.json").read_text())["status"]
    nudge_capture(root, "s1", translate_mm=(0.5, 0, 0), from_prior=status == "failed")
    auto, _ = read_glb((res.folder / "scene_auto.glb").read_bytes())
    nudged, _ = read_glb((res.folder / "scene.glb").read_bytes())
    names = {n.get("name") for n in auto["nodes"]}
    # every node of the automatic scene (the organs too, once the surgeon placed them by hand)
    assert "masked_points" in names and names <= {n.get("name") for n in nudged["nodes"]}
