"""The capture pipeline on the phantom: outputs, accuracy, never overwriting, failures, nudge."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import threading

import cv2
import numpy as np
import pytest
from conftest import FITTING_MODULES

from ralpmr.case import open_case
from ralpmr.cli.main import main
from ralpmr.errors import CaseError, InputDataError
from ralpmr.pipeline.capture import run_capture
from ralpmr.pipeline.nudge import nudge_capture, revert_capture
from ralpmr.pipeline.preop import run_preop
from ralpmr.scene.glb import read_glb
from ralpmr.transforms import apply_transform, rotation_angle_deg

ORGANS = ["prostate", "tumor_1", "urethra", "nvb_left", "nvb_right"]


@pytest.fixture(scope="module")
def case(phantom_dir, tmp_path_factory):
    """A writable phantom case with pre-op models of the structures the overlay draws."""
    root = tmp_path_factory.mktemp("capture") / "case"
    shutil.copytree(phantom_dir / "case", root, ignore=shutil.ignore_patterns("calib"))
    shutil.copytree(phantom_dir / "truth", root / "truth")
    run_preop(root, organs=ORGANS, write_scene=False)
    return root


def _pair(case):
    return case / "intraop" / "left.png", case / "intraop" / "right.png"


@pytest.fixture(scope="module")
def first_capture(case):
    return run_capture(case, *_pair(case), capture_id="first")


def test_capture_writes_every_output_and_lands_on_the_truth(first_capture, case):
    res = first_capture
    names = {p.name for p in res.folder.iterdir()}
    assert {"left.png", "right.png", "points.ply", "registration.json", "scene.glb", "overlay.png",
            "report.md", "reconstruction.json", "error_histogram.png"} <= names
    reg = json.loads((res.folder / "registration.json").read_text())
    assert reg["status"] == "ok", reg["reason"]
    assert {"reason", "T_mri_to_camera", "mean_residual_mm", "inlier_fraction", "timings_s"} <= set(reg)
    assert {"reconstruct", "register", "scene", "overlay", "total"} <= set(reg["timings_s"])
    truth = json.loads((case / "truth" / "truth.json").read_text())
    T, T_true = np.array(reg["T_mri_to_camera"]), np.array(truth["T_mri_to_camera"])
    assert rotation_angle_deg(T[:3, :3], T_true[:3, :3]) < 2.0
    tumour = np.array(truth["tumor_centroid_mri"])
    assert np.linalg.norm(apply_transform(T, tumour) - apply_transform(T_true, tumour)) < 1.5
    assert reg["mean_residual_mm"] < 1.0


def test_scene_is_in_the_camera_frame_without_patient_identifiers(first_capture):
    gltf, _ = read_glb((first_capture.folder / "scene.glb").read_bytes())
    names = {n.get("name") for n in gltf["nodes"]}
    assert {"camera", "preop", "prostate", "tumor_1", "stereo_surface"} <= names
    text = json.dumps(gltf).lower()
    assert "phantom^" not in text and "patientname" not in text and "patient_id" not in text
    extras = gltf["scenes"][gltf.get("scene", 0)].get("extras") or gltf.get("asset", {}).get("extras", {})
    assert "capture_id" in json.dumps(extras)


def test_overlay_draws_outlines_on_the_left_image(first_capture, case):
    overlay = cv2.imread(str(first_capture.folder / "overlay.png"))
    left = cv2.imread(str(case / "intraop" / "left.png"))
    changed = np.any(np.abs(overlay.astype(int) - left.astype(int)) > 40, axis=2)
    assert 0.002 < changed.mean() < 0.2  # outlines and a legend, not a painted-over image


def test_an_existing_capture_is_never_overwritten(first_capture, case):
    before = (first_capture.folder / "registration.json").read_bytes()
    with pytest.raises(CaseError, match="never overwritten"):
        run_capture(case, *_pair(case), capture_id="first")
    assert (first_capture.folder / "registration.json").read_bytes() == before


def test_a_timestamp_id_taken_at_the_rename_moves_to_the_next_id(case, monkeypatch):
    # another capture of the same millisecond lands while this one writes its last files
    import ralpmr.pipeline.capture as capture
    import ralpmr.pipeline.write as write

    monkeypatch.setattr(capture, "new_capture_id", lambda: "20261213T071502.123Z")
    landed = case / "captures" / "20261213T071502.123Z"
    real = write.write_new_capture

    def and_another_lands(tmp, files, *, then=None):
        real(tmp, files, then=then)
        if not landed.exists():
            landed.mkdir()
            (landed / "registration.json").write_text("{}")

    monkeypatch.setattr(write, "write_new_capture", and_another_lands)
    res = run_capture(case, *_pair(case))
    assert res.capture_id == "20261213T071502.123Z-2" and res.folder.name == res.capture_id
    reg = json.loads((res.folder / "registration.json").read_text())
    assert reg["capture_id"] == res.capture_id and reg["status"] == "ok"
    assert {"left.png", "points.ply", "scene.glb", "overlay.png", "report.md"} <= {p.name for p in res.folder.iterdir()}
    assert (landed / "registration.json").read_text() == "{}"  # the other capture is untouched
    assert not [p for p in (case / "captures").iterdir() if p.name.startswith(".")]


def test_two_captures_at_once_get_two_complete_folders(case):
    results, errors = [], []

    def go():
        try:
            results.append(run_capture(case, *_pair(case)))
        except Exception as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=go) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    folders = {r.folder for r in results}
    assert len(folders) == 2
    for f in folders:
        assert (f / "registration.json").is_file() and (f / "scene.glb").is_file()


def test_a_capture_killed_half_way_leaves_no_complete_looking_folder(case, monkeypatch):
    import ralpmr.pipeline.record as record

    write = record._write_file

    def killed(folder, name, data):
        if name == "points.ply":  # in the background, while the registration runs
            raise KeyboardInterrupt
        return write(folder, name, data)

    monkeypatch.setattr(record, "_write_file", killed)
    with pytest.raises(KeyboardInterrupt):
        run_capture(case, *_pair(case), capture_id="killed")
    assert not (case / "captures" / "killed").exists()
    assert not [p for p in (case / "captures").iterdir() if p.name.startswith(".killed")]


_CAPTURE_IN_A_FRESH_PROCESS = """
import json, sys
from ralpmr.cli.main import main
rc = main(sys.argv[2:])
print(json.dumps({"rc": rc, "loaded": [m for m in json.loads(sys.argv[1]) if m in sys.modules]}))
"""


def test_a_fresh_capture_imports_none_of_the_preop_fitting_code(first_capture, case):
    left, right = _pair(case)
    args = ["capture", str(case), "--left", str(left), "--right", str(right), "--id", "fresh-process"]
    proc = subprocess.run(
        [sys.executable, "-c", _CAPTURE_IN_A_FRESH_PROCESS, json.dumps(FITTING_MODULES), *args],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert json.loads(proc.stdout.strip().splitlines()[-1]) == {"rc": 0, "loaded": []}
    assert (case / "captures" / "fresh-process" / "registration.json").is_file()


def test_calibration_that_does_not_match_is_an_error_before_any_work(case, tmp_path):
    cal = json.loads((case / "calibration.json").read_text())
    cal["image_size"] = [640, 512]
    (tmp_path / "c.json").write_text(json.dumps(cal))
    with pytest.raises(InputDataError, match="640"):
        run_capture(case, *_pair(case), tmp_path / "c.json", capture_id="wrongcal")
    assert not (case / "captures" / "wrongcal").exists()


def test_capture_without_preop_says_run_preop_first(phantom_dir, tmp_path):
    shutil.copytree(phantom_dir / "case" / "intraop", tmp_path / "c" / "intraop")
    shutil.copy(phantom_dir / "case" / "calibration.json", tmp_path / "c")
    with pytest.raises(CaseError, match="ralpmr preop"):
        run_capture(tmp_path / "c", *_pair(tmp_path / "c"))


@pytest.mark.parametrize("level, noise", [(128, 2.0), (3, 1.5)], ids=["grey", "black"])
def test_a_blank_pair_fails_naming_its_images_and_registers_nothing(level, noise, case, tmp_path, capsys):
    # before: SGBM matched ~200 points of sensor noise, and the reason was "prostate not visible: only 0.0 % of
    # the image shows tissue (the rest is instruments, fat or no stereo match)", naming no image
    rng = np.random.default_rng(0)
    shape = cv2.imread(str(case / "intraop" / "left.png")).shape
    for name in ("cap_l.png", "cap_r.png"):
        cv2.imwrite(str(tmp_path / name), np.clip(level + rng.normal(0, noise, shape), 0, 255).astype(np.uint8))
    capture_id = f"blank-{level}"
    rc = main(["capture", str(case), "--left", str(tmp_path / "cap_l.png"), "--right", str(tmp_path / "cap_r.png"),
               "--id", capture_id, "-q"])
    assert rc == 3
    reg = json.loads((case / "captures" / capture_id / "registration.json").read_text())
    assert reg["status"] == "failed" and reg["reason"].startswith(
        "cap_l.png (left image) and cap_r.png (right image) are blank (grey std ")
    assert "is the lens covered (blood, tissue) or the camera dark?" in reg["reason"] and str(tmp_path) not in reg["reason"]
    assert np.array_equal(reg["T_mri_to_camera"], np.eye(4).tolist())  # no pose from the noise
    assert f"registration failed: {reg['reason']}" in capsys.readouterr().err


def test_blood_on_the_lens_gives_a_banner_not_outlines(case, tmp_path, capsys):
    left = cv2.imread(str(case / "intraop" / "left.png"))
    h, w = left.shape[:2]
    smear = left.copy()
    cv2.circle(smear, (w // 2, h // 2), int(0.3 * h), (20, 20, 150), -1)
    smear = cv2.GaussianBlur(smear, (0, 0), 25)
    cv2.imwrite(str(tmp_path / "left.png"), smear)
    rc = main(["capture", str(case), "--left", str(tmp_path / "left.png"), "--right", str(case / "intraop" / "right.png"),
               "--id", "blood"])
    assert rc == 3
    assert "registration failed" in capsys.readouterr().err
    reg = json.loads((case / "captures" / "blood" / "registration.json").read_text())
    assert reg["status"] == "failed" and reg["reason"]
    overlay = cv2.imread(str(case / "captures" / "blood" / "overlay.png"))
    assert overlay[: h // 12, :, 2].mean() > 150  # the red banner across the top


def test_nudge_keeps_the_automatic_result_and_the_history(first_capture, case):
    folder = first_capture.folder
    auto = json.loads((folder / "registration.json").read_text())
    reg = nudge_capture(case, "first", rotate_deg=(0, 0, 3), translate_mm=(1, 0, 0), user="surgeon").to_json()
    T_auto, T_new = np.array(auto["T_mri_to_camera"]), np.array(reg["T_mri_to_camera"])
    assert rotation_angle_deg(T_new[:3, :3], T_auto[:3, :3]) == pytest.approx(3.0, abs=1e-6)
    assert reg["T_mri_to_camera_auto"] == auto["T_mri_to_camera"]
    assert reg["history"][-1]["user"] == "surgeon" and reg["history"][-1]["action"] == "nudge"
    assert (folder / "scene_auto.glb").is_file() and (folder / "overlay_auto.png").is_file()
    # a landmark (or colleague's) registration can replace the transform
    (folder.parent / "given.json").write_text(json.dumps({"T_mri_to_camera": auto["T_mri_to_camera"]}))
    back = nudge_capture(case, "first", registration_path=folder.parent / "given.json").to_json()
    np.testing.assert_allclose(back["T_mri_to_camera"], auto["T_mri_to_camera"])
    assert len(back["history"]) == 3


def _numbers(reg):
    return {k: reg.get(k) for k in ("mean_residual_mm", "median_residual_mm", "p95_residual_mm", "inlier_fraction")}


@pytest.fixture
def fresh_capture(case):
    """A new automatic capture of the module's case (nudge tests change their capture)."""
    import uuid

    return run_capture(case, *_pair(case), capture_id=f"n{uuid.uuid4().hex[:8]}")


def test_a_zero_nudge_changes_no_number_and_no_pixel(fresh_capture, case):
    folder = fresh_capture.folder
    auto = json.loads((folder / "registration.json").read_text())
    reg = nudge_capture(case, fresh_capture.capture_id).to_json()
    assert reg["T_mri_to_camera"] == auto["T_mri_to_camera"]
    assert _numbers(reg) == _numbers(auto)
    assert reg["truth_errors"] == auto["truth_errors"]
    np.testing.assert_array_equal(cv2.imread(str(folder / "overlay.png")), cv2.imread(str(folder / "overlay_auto.png")))


def test_a_nudged_scene_keeps_every_node_of_the_automatic_one(fresh_capture, case):
    nudge_capture(case, fresh_capture.capture_id, rotate_deg=(0, 2, 0))
    auto_gltf, _ = read_glb((fresh_capture.folder / "scene_auto.glb").read_bytes())
    gltf, _ = read_glb((fresh_capture.folder / "scene.glb").read_bytes())
    auto_nodes = sorted(n.get("name") for n in auto_gltf["nodes"])
    assert "stereo_surface" in auto_nodes
    assert sorted(n.get("name") for n in gltf["nodes"]) == auto_nodes


def test_revert_is_a_new_entry_restoring_the_automatic_transform(fresh_capture, case):
    auto = json.loads((fresh_capture.folder / "registration.json").read_text())
    nudge_capture(case, fresh_capture.capture_id, translate_mm=(2, 0, 0), user="a")
    reg = revert_capture(case, fresh_capture.capture_id, 0, user="b", source="viewer").to_json()
    assert reg["T_mri_to_camera"] == auto["T_mri_to_camera"] and _numbers(reg) == _numbers(auto)
    hist = open_case(case).open_capture(fresh_capture.capture_id).history()
    assert [h["action"] for h in hist] == ["automatic", "nudge", "revert"]
    assert hist[-1]["source"] == "viewer" and hist[-1]["user"] == "b" and hist[-1]["reverted_to_entry"] == 0
    assert {"time_utc", "user", "action", "source", "T_mri_to_camera"} <= set(hist[1])
    with pytest.raises(InputDataError, match="entry 7"):
        revert_capture(case, fresh_capture.capture_id, 7)


def test_T_correction_is_applied_on_the_left(fresh_capture, case):
    auto = np.array(json.loads((fresh_capture.folder / "registration.json").read_text())["T_mri_to_camera"])
    T_corr = np.eye(4)
    T_corr[:3, 3] = [0.5, -1.0, 2.0]
    reg = nudge_capture(case, fresh_capture.capture_id, T_correction=T_corr, source="viewer").to_json()
    np.testing.assert_allclose(reg["T_mri_to_camera"], T_corr @ auto, atol=1e-12)
    with pytest.raises(InputDataError, match="not a rigid transform"):
        nudge_capture(case, fresh_capture.capture_id, T_correction=np.diag([2.0, 1, 1, 1]))


def test_concurrent_nudges_are_serialised_and_both_land_in_order(fresh_capture, case):
    errors = []

    def go(dx):
        try:
            nudge_capture(case, fresh_capture.capture_id, translate_mm=(dx, 0, 0))
        except Exception as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=go, args=(dx,)) for dx in (1.0, 2.0)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    hist = open_case(case).open_capture(fresh_capture.capture_id).history()
    assert [h["action"] for h in hist] == ["automatic", "nudge", "nudge"]
    assert sorted(h["translate_mm"][0] for h in hist[1:]) == [1.0, 2.0]
    # the second nudge started from the first one's result: the total shift is 3 mm
    auto = np.array(hist[0]["T_mri_to_camera"])
    assert np.linalg.norm(np.array(hist[-1]["T_mri_to_camera"])[:3, 3] - auto[:3, 3]) == pytest.approx(3.0, abs=1e-9)


def test_nudge_refuses_an_id_that_leaves_the_case(fresh_capture, case, tmp_path):
    other = tmp_path / "other"
    shutil.copytree(case, other, symlinks=True, ignore=shutil.ignore_patterns("mri", "intraop", "truth"))
    before = (other / "captures" / fresh_capture.capture_id / "registration.json").read_bytes()
    bad = f"../../{other.name}/captures/{fresh_capture.capture_id}"
    with pytest.raises(InputDataError, match="plain folder name"):
        nudge_capture(case, bad)
    assert (other / "captures" / fresh_capture.capture_id / "registration.json").read_bytes() == before


def test_every_capture_scene_carries_the_endoscope_camera(first_capture, case):
    """Capture and nudge both render through scene_glb: check the written scene and a re-render."""
    from ralpmr.io.calibration import load_calibration
    from ralpmr.pipeline.records import load_preop
    from ralpmr.pipeline.render import scene_glb

    calib = load_calibration(case / "calibration.json")
    preop = load_preop(case / "preop")
    left = cv2.cvtColor(cv2.imread(str(first_capture.folder / "left.png")), cv2.COLOR_BGR2RGB)
    rerendered = scene_glb(preop, np.eye(4), calib)
    for gltf, _ in (read_glb((first_capture.folder / "scene.glb").read_bytes()), read_glb(rerendered)):
        node = next(n for n in gltf["nodes"] if n.get("name") == "endoscope")
        cam = gltf["cameras"][node["camera"]]["perspective"]
        h, w = left.shape[:2]
        assert cam["yfov"] == pytest.approx(2 * np.arctan2(h / 2, calib.left.K[1, 1]))
        assert cam["aspectRatio"] == pytest.approx(w / h)
        np.testing.assert_allclose(node["extras"]["K"], calib.left.K)
        assert node["extras"]["image_size"] == [w, h]


def test_report_links_only_files_that_exist(first_capture, case):
    import re

    from ralpmr.pipeline.records import Registration
    from ralpmr.pipeline.report import report_markdown

    text = (first_capture.folder / "report.md").read_text()
    links = re.findall(r"\]\(([^)]+)\)", text)
    assert "error_histogram.png" in links and "overlay.png" in links
    assert all((first_capture.folder / link).is_file() for link in links)
    # a capture without residuals has no histogram: its report must not link one
    reg = Registration.from_json(json.loads((first_capture.folder / "registration.json").read_text()))
    md = report_markdown("x", reg, {}, files={"overlay.png", "scene.glb"})
    assert "error_histogram.png" not in md and "overlay.png" in md


def test_report_shows_the_inlier_fraction_the_gate_counts_with_context():
    """A surgical capture's prostate-only inlier fraction is under the 0.3 gate while it is ok:
    the report must also show the count the gate used (``diagnostics.inlier_fraction_with_context``)."""
    from ralpmr.pipeline.records import Registration
    from ralpmr.pipeline.report import report_markdown

    doc = {"status": "ok", "inlier_fraction": 0.225, "diagnostics": {"inlier_fraction_with_context": 0.757}}
    md = report_markdown("x", Registration.from_json(doc), {})
    assert "| inlier_fraction | 0.225  |" in md and "| inlier_fraction_with_context | 0.757  |" in md
    # and which points each counts: 0.225 next to 0.757 read as "the context adds 0.53" (QA)
    assert "inlier_fraction: every stereo point" in md and "the count the failure gate" in md
    without = report_markdown("x", Registration.from_json({"status": "ok", "inlier_fraction": 0.9}), {})
    assert "with_context" not in without


def test_a_capture_keeps_what_rebuilds_its_scene(first_capture, case):
    folder = first_capture.folder
    with np.load(folder / "surface.npz") as z:
        assert len(z["faces"]) > 0 and z["vertices"].shape[1] == 3 and len(z["uv"]) == len(z["vertices"])
    cal = json.loads((folder / "calibration.json").read_text())
    assert cal["T"] == json.loads((case / "calibration.json").read_text())["T"]
    assert (folder / "current").is_symlink() and (folder / "scene.glb").resolve().parent.parent.name == "revisions"
    assert (folder / "scene_auto.glb").resolve().parent.name == "0000"


def test_a_capture_whose_registration_found_no_pose_is_not_nudged_from_the_identity(case):
    """'prostate not visible' keeps the identity; a nudge from it was saved as 'ok' with the MRI at its LPS
    coordinates as camera mm.  It needs a starting transform (``--use-registration``), which still works."""
    left, right = _pair(case)
    res = run_capture(case, right, left, capture_id="swapped")  # the pair swapped: no stereo match, no pose
    reg = json.loads((res.folder / "registration.json").read_text())
    assert reg["status"] == "failed" and np.array_equal(reg["T_mri_to_camera"], np.eye(4))
    with pytest.raises(CaseError, match="found no pose"):
        nudge_capture(case, "swapped", rotate_deg=(0, 0, 1))
    assert not (res.folder / "revisions" / "0001").exists()
    given = res.folder.parent / "given_for_swapped.json"
    given.write_text(json.dumps({"T_mri_to_camera": json.loads((case / "truth" / "truth.json").read_text())["T_mri_to_camera"]}))
    assert nudge_capture(case, "swapped", registration_path=given).to_json()["status"] == "ok"
    assert nudge_capture(case, "swapped", rotate_deg=(0, 0, 1)).to_json()["status"] == "ok"  # now it has one
    # undo back to the failed automatic entry restored the identity and called it ok, drawn as aligned
    with pytest.raises(CaseError, match="automatic registration, which failed"):
        revert_capture(case, "swapped", 0)
    assert not (res.folder / "revisions" / "0003").exists()
    assert revert_capture(case, "swapped", 1).to_json()["status"] == "ok"  # to a correction: as before
