"""Fault catalogue — calibration and images (``ralpmr capture``, ``ralpmr calibrate``).

Each fault: exit code, one message line naming the file and the problem, and every
earlier output (the case, its earlier capture) byte-identical afterwards.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from .conftest import assert_fault, cli, snapshot


def _capture(case, *, left=None, right=None, calibration=None, capture_id="new"):
    args = ["capture", case, "--left", left or case / "intraop" / "left.png",
            "--right", right or case / "intraop" / "right.png", "--id", capture_id]
    if calibration is not None:
        args += ["--calibration", calibration]
    return cli(*args)


def _calibration(case, tmp_path, change, name="cal.json"):
    cal = json.loads((case / "calibration.json").read_text())
    change(cal)
    path = tmp_path / name
    path.write_text(json.dumps(cal))
    return path


def _set(path, value):
    def change(cal):
        d = cal
        for k in path[:-1]:
            d = d[k]
        d[path[-1]] = value
    return change


CALIBRATION_FAULTS = {
    # name: (change, message regex)
    "distortion_with_3_coefficients": (_set(["left", "dist"], [0.01, 0.0, 0.0]), "left.dist has 3 coefficients.*4, 5, 8, 12 or 14"),  # row 4
    "distortion_with_6_coefficients": (_set(["right", "dist"], [0.0] * 6), "right.dist has 6 coefficients"),
    "T_zero": (_set(["T"], [0.0, 0.0, 0.0]), "T is zero"),  # row 4
    "R_sheared_det_1": (_set(["R"], [[1, 0.05, 0], [0, 1, 0], [0, 0, 1]]), "R is not a rotation.*sheared"),  # row 5
    "R_reflection": (_set(["R"], [[1, 0, 0], [0, 1, 0], [0, 0, -1]]), "reflection"),
    "R_missing": (lambda cal: cal.pop("R"), "missing key 'R'"),
    "K_negative_focal": (_set(["left", "K"], [[-900, 0, 640], [0, 900, 512], [0, 0, 1]]), "left.K is not a camera matrix"),
    "K_not_3x3": (_set(["right", "K"], [[900, 0, 640], [0, 900, 512]]), "malformed matrix"),
    "image_size_not_the_images": (_set(["image_size"], [640, 512]), "640x512"),
}


@pytest.mark.parametrize("fault", sorted(CALIBRATION_FAULTS))
def test_calibration_fault(fault, fault_case, tmp_path):
    change, says = CALIBRATION_FAULTS[fault]
    cal = _calibration(fault_case, tmp_path, change)
    before = snapshot(fault_case)
    assert_fault(_capture(fault_case, calibration=cal), names=cal if fault != "image_size_not_the_images" else None,
                 says=says, before=before, root=fault_case)


def test_calibration_not_json(fault_case, tmp_path):
    cal = tmp_path / "cal.json"
    cal.write_text('{"image_size": [1280, 1024], "left": ')
    before = snapshot(fault_case)
    assert_fault(_capture(fault_case, calibration=cal), names=cal, says="not readable JSON", before=before,
                 root=fault_case)


def test_calibration_with_nan(fault_case, tmp_path):
    cal = _calibration(fault_case, tmp_path, _set(["T"], [float("nan"), 0, 0]))
    before = snapshot(fault_case)
    assert_fault(_capture(fault_case, calibration=cal), names=cal, says="non-finite", before=before, root=fault_case)


def test_calibration_ros_yaml_without_its_partner(fault_case, tmp_path):
    (tmp_path / "left.yaml").write_text("image_width: 1280\nimage_height: 1024\n")
    before = snapshot(fault_case)
    assert_fault(_capture(fault_case, calibration=tmp_path / "left.yaml"), names=tmp_path / "left.yaml",
                 says="right-camera partner", before=before, root=fault_case)


def test_calibration_missing_from_the_case(fault_case):
    (fault_case / "calibration.json").unlink()
    before = snapshot(fault_case)
    assert_fault(_capture(fault_case), names=fault_case, says="no calibration.json", before=before, root=fault_case)


def test_calibration_implausible_baseline_warns(phantom_dir, tmp_path):  # issue #16 row 9
    truth = json.loads((phantom_dir / "truth" / "truth.json").read_text())
    board = truth["board"]
    cols, rows = board["inner_corners"]
    out = tmp_path / "cal" / "calibration.json"
    r = cli("calibrate", phantom_dir / "case" / "calib", "--board", f"{cols}x{rows}",
            "--square-mm", 10 * board["square_mm"], "-o", out)
    # it still writes the calibration (the images are fine), but says the baseline is not an endoscope's
    assert_fault(r, rc=0, names=out, says=r"baseline \|T\| = \d+\.\d+ mm is outside the 1–20 mm.*square size")
    assert out.is_file()
    baseline = float(np.linalg.norm(json.loads(out.read_text())["T"]))
    assert baseline > 20


def test_image_left_missing(fault_case, tmp_path):
    before = snapshot(fault_case)
    assert_fault(_capture(fault_case, left=tmp_path / "nope.png"), names=tmp_path / "nope.png", says="not found",
                 before=before, root=fault_case)


def test_image_left_corrupt(fault_case, tmp_path):
    bad = tmp_path / "left.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n" + b"garbage" * 100)
    before = snapshot(fault_case)
    assert_fault(_capture(fault_case, left=bad), names=bad, says="unreadable image", before=before, root=fault_case)


def test_image_left_truncated_png(fault_case, tmp_path):
    data = (fault_case / "intraop" / "left.png").read_bytes()
    bad = tmp_path / "left.png"
    bad.write_bytes(data[: len(data) // 3])
    before = snapshot(fault_case)
    assert_fault(_capture(fault_case, left=bad), names=bad, says="unreadable image|truncated", before=before,
                 root=fault_case)


def test_image_right_empty(fault_case, tmp_path):
    bad = tmp_path / "right.png"
    bad.write_bytes(b"")
    before = snapshot(fault_case)
    assert_fault(_capture(fault_case, right=bad), names=bad, says="unreadable image", before=before, root=fault_case)


def test_image_left_wrong_size(fault_case, tmp_path):
    small = cv2.resize(cv2.imread(str(fault_case / "intraop" / "left.png")), (640, 512))
    bad = tmp_path / "left.png"
    cv2.imwrite(str(bad), small)
    before = snapshot(fault_case)
    assert_fault(_capture(fault_case, left=bad), names=bad, says="640x512 but the calibration is for 1280x1024",
                 before=before, root=fault_case)


def test_image_left_is_a_folder(fault_case, tmp_path):
    (tmp_path / "left.png").mkdir()
    before = snapshot(fault_case)
    assert_fault(_capture(fault_case, left=tmp_path / "left.png"), names=tmp_path / "left.png", says="not found",
                 before=before, root=fault_case)


def test_images_replaced_while_the_capture_runs_are_stored_as_decoded(fault_case, tmp_path, monkeypatch):
    # a frame grabber writes the next frame over intraop/left.png while the capture reconstructs:
    # before, the capture stored (and embedded as the scene's texture) the new frame beside the
    # reconstruction, overlay and registration of the old one, and every nudge redrew on it
    import ralpmr.stereo.reconstruct as reconstruct

    left, right = tmp_path / "left.png", tmp_path / "right.png"
    left.write_bytes((fault_case / "intraop" / "left.png").read_bytes())
    right.write_bytes((fault_case / "intraop" / "right.png").read_bytes())
    as_requested = left.read_bytes(), right.read_bytes()
    original = reconstruct.reconstruct_stereo

    def next_frame_arrives(*args, **kwargs):
        next_frame = cv2.flip(cv2.imread(str(left)), 1)
        cv2.imwrite(str(left), next_frame)
        cv2.imwrite(str(right), next_frame)
        return original(*args, **kwargs)

    monkeypatch.setattr(reconstruct, "reconstruct_stereo", next_frame_arrives)
    r = _capture(fault_case, left=left, right=right, capture_id="grabbed")
    assert r.rc in (0, 3), r.err
    folder = fault_case / "captures" / "grabbed"
    assert left.read_bytes() != as_requested[0]  # the files did change under the capture
    assert ((folder / "left.png").read_bytes(), (folder / "right.png").read_bytes()) == as_requested
    glb = (folder / "scene.glb").read_bytes()
    assert as_requested[0] in glb  # the scene's texture is the frame that was reconstructed
