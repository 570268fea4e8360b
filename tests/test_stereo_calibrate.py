"""Stereo calibration: pairing, board detection, Zhang + stereo calibration on real data sets."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from conftest import shared
from ralpmr.errors import InputDataError, RalpmrError
from ralpmr.pipeline.calibrate import calibrate_stereo_from_folder, detect_stereo_views, pair_stereo_images
from ralpmr.stereo.calibrate import (
    StereoView,
    board_object_points,
    calibrate_stereo_views,
    find_board_corners,
)

LAPAROSCOPE = "laparoscope-stereo-chessboard-14x10"
XIMEA = "stereo-checkerboard-ximea-9x6"


@pytest.fixture(scope="module")
def laparoscope_views():
    pairs, unpaired = pair_stereo_images(shared(LAPAROSCOPE))
    assert unpaired == []
    return detect_stereo_views(pairs, (14, 10))


@pytest.fixture(scope="module")
def ximea_views():
    pairs, _ = pair_stereo_images(shared(XIMEA) / "images")
    return detect_stereo_views(pairs, (9, 6))


def _touch(p: Path):
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_bytes(b"")


def test_pairing_by_names_in_one_folder(tmp_path):
    for n in ("left01.png", "right01.png", "left_02.jpg", "right_02.jpg", "left03.png", "notes.txt"):
        _touch(tmp_path / n)
    pairs, unpaired = pair_stereo_images(tmp_path)
    assert [(k, l.name, r.name) for k, l, r in pairs] == [("01", "left01.png", "right01.png"), ("02", "left_02.jpg", "right_02.jpg")]
    assert unpaired == [{"view": "left03.png", "reason": "no right image with the same name"}]


def test_pairing_by_sub_folders(tmp_path):
    for n in ("left/0001.png", "right/0001.png", "left/left-7.png", "right/right-7.png", "right/0002.png"):
        _touch(tmp_path / n)
    pairs, unpaired = pair_stereo_images(tmp_path)
    assert [(l.name, r.name) for _, l, r in pairs] == [("0001.png", "0001.png"), ("left-7.png", "right-7.png")]
    assert [u["view"] for u in unpaired] == ["0002.png"]


def test_pairing_errors(tmp_path):
    with pytest.raises(InputDataError, match="not found"):
        pair_stereo_images(tmp_path / "missing")
    _touch(tmp_path / "image.png")
    with pytest.raises(InputDataError, match="no left"):
        pair_stereo_images(tmp_path)


def test_board_object_points_row_major():
    obj = board_object_points((4, 3), 2.5)
    assert obj.shape == (12, 3)
    np.testing.assert_allclose(obj[:5], [[0, 0, 0], [2.5, 0, 0], [5, 0, 0], [7.5, 0, 0], [0, 2.5, 0]])


def test_detection_matches_upstream_corners(laparoscope_views):
    """Our corners agree with the detector output shipped with the data set (same grid, sub-pixel)."""
    view = next(v for v in laparoscope_views.views if v.name == "2520")
    ref = np.loadtxt(view.left_path.with_name(view.left_path.name + ".points.txt"))
    ours = view.left_corners
    err = min(np.median(np.linalg.norm(ours - ref, axis=1)), np.median(np.linalg.norm(ours[::-1] - ref, axis=1)))
    assert err < 1.0


def test_detection_returns_none_without_board():
    rng = np.random.default_rng(0)
    assert find_board_corners((rng.random((240, 320)) * 255).astype(np.uint8), (9, 6)) is None


def test_laparoscope_calibration_matches_reference(laparoscope_views):
    """PROVENANCE reference: left fx 2007.4 fy 2013.9 cx 945.5 cy 619.1, RMS 0.579 / 0.627 / stereo 0.897 px, |T| 4.80 mm."""
    det = laparoscope_views
    assert len(det.views) == 9 and det.image_size == (1920, 1080)
    calib, report = calibrate_stereo_views(det.views, det.image_size, (14, 10), 3.0)
    K = calib.left.K
    assert K[0, 0] == pytest.approx(2007.4, rel=0.01) and K[1, 1] == pytest.approx(2013.9, rel=0.01)
    assert K[0, 2] == pytest.approx(945.5, abs=15) and K[1, 2] == pytest.approx(619.1, abs=15)
    assert calib.right.K[0, 0] == pytest.approx(2030.9, rel=0.01)
    assert report["left_rms_px"] < 0.7 and report["right_rms_px"] < 0.75 and report["rms_px"] < 1.0
    assert calib.baseline_mm == pytest.approx(4.80, abs=0.15)
    np.testing.assert_allclose(calib.T, [-4.628, 0.266, 1.253], atol=0.5)
    # Upstream calib.r2l.txt is right→left: its rotation is our R transposed.
    r2l = np.loadtxt(shared(LAPAROSCOPE) / "calib.r2l.txt")
    angle = np.degrees(np.arccos(np.clip((np.trace(calib.R @ r2l[:3, :3]) - 1) / 2, -1, 1)))
    assert angle < 1.0
    assert report["views_rejected"] == [] and len(report["views_used"]) == 9


def test_ximea_calibration_matches_reference(ximea_views):
    """PROVENANCE reference (square = 1): fx 519.40 / 519.54, cx 315.67 / 326.38, RMS 0.149 / 0.160 / 0.178, T (3.817, -0.103, 0.540)."""
    det = ximea_views
    assert len(det.views) == 25
    calib, report = calibrate_stereo_views(det.views, det.image_size, (9, 6), 1.0)
    assert calib.left.K[0, 0] == pytest.approx(519.40, rel=0.01)
    assert calib.right.K[0, 0] == pytest.approx(519.54, rel=0.01)
    assert calib.left.K[0, 2] == pytest.approx(315.67, abs=3) and calib.right.K[0, 2] == pytest.approx(326.38, abs=3)
    assert report["left_rms_px"] < 0.2 and report["right_rms_px"] < 0.2 and report["rms_px"] < 0.22
    np.testing.assert_allclose(calib.T, [3.817, -0.103, 0.540], atol=0.08)


def test_outlier_view_is_rejected_with_reason(ximea_views):
    det = ximea_views
    rng = np.random.default_rng(1)
    views = list(det.views[:10])
    bad = views[3]
    views[3] = StereoView(bad.name, bad.left_path, bad.right_path, bad.left_corners + rng.normal(0, 3.0, bad.left_corners.shape).astype(np.float32), bad.right_corners)
    calib, report = calibrate_stereo_views(views, det.image_size, (9, 6), 1.0)
    assert [r["view"] for r in report["views_rejected"]] == [bad.name]
    assert "outlier" in report["views_rejected"][0]["reason"] and "left" in report["views_rejected"][0]["reason"]
    assert bad.name not in report["views_used"] and report["rms_px"] < 0.25


def test_too_few_pairs_is_a_clear_error(ximea_views):
    det = ximea_views
    with pytest.raises(RalpmrError, match="only 4 usable stereo view pairs, need at least 5"):
        calibrate_stereo_views(det.views[:4], det.image_size, (9, 6), 1.0)


def test_folder_with_few_boards_found(tmp_path):
    src = shared(XIMEA) / "images"
    for i in ("01", "02", "03"):
        for side in ("left", "right"):
            (tmp_path / f"{side}{i}.jpg").symlink_to(src / f"{side}{i}.jpg")
    with pytest.raises(RalpmrError, match="only 3 stereo pairs") as err:
        calibrate_stereo_from_folder(tmp_path, (9, 6), 24.0)
    assert "inner corners" not in str(err.value)  # the board was found: no hint on its size


def test_a_wrong_board_size_says_what_the_size_counts(tmp_path):
    """The XIMEA 9x6 board calibrated as 8x6 (squares miscounted): no pair has it; the line says how to count."""
    src = shared(XIMEA) / "images"
    for i in ("01", "02", "03", "04", "05", "06"):
        for side in ("left", "right"):
            (tmp_path / f"{side}{i}.jpg").symlink_to(src / f"{side}{i}.jpg")
    with pytest.raises(RalpmrError, match="board 8x6 not found") as err:
        calibrate_stereo_from_folder(tmp_path, (8, 6), 1.0)
    assert "counts inner corners" in str(err.value) and "9x7 squares is 8x6" in str(err.value)


def test_a_calibration_that_fits_no_one_board_is_refused_and_not_written(tmp_path):
    """The XIMEA 9x6 board given as 7x4: five pairs show a 7x4 sub-board, each a different one in each image.

    Before: written with stereo RMS 33.8 px, fx 4945 (true 519) and exit 0, only a baseline warning.
    """
    from ralpmr.cli.main import main

    src = shared(XIMEA) / "images"
    for i in ("02", "06", "10", "12", "17"):  # the pairs where a 7x4 sub-board is found in both images
        for side in ("left", "right"):
            (tmp_path / f"{side}{i}.jpg").symlink_to(src / f"{side}{i}.jpg")
    with pytest.raises(RalpmrError, match=r"stereo RMS reprojection error [\d.]+ px is above 3 px") as err:
        calibrate_stereo_from_folder(tmp_path, (7, 4), 1.0)
    assert "fit no one board (5 of 5 pairs showed a 7x4 board); nothing written; is the board size right?" in str(err.value)
    out = tmp_path / "out" / "calibration.json"
    assert main(["calibrate", str(tmp_path), "--board", "7x4", "--square-mm", "1", "-o", str(out)]) == 1
    assert not out.parent.exists()


def test_unreadable_image_names_the_file(tmp_path):
    (tmp_path / "left01.png").write_bytes(b"not an image")
    (tmp_path / "right01.png").write_bytes(b"not an image")
    with pytest.raises(InputDataError, match="left01.png: unreadable image"):
        calibrate_stereo_from_folder(tmp_path, (9, 6), 24.0)


def test_cli_calibrate_writes_json_and_ros_yaml(tmp_path, capsys):
    from ralpmr.cli.main import main
    from ralpmr.io.calibration import load_calibration

    src = shared(XIMEA) / "images"
    imgs = tmp_path / "imgs"
    imgs.mkdir()
    for i in ("01", "02", "03", "05", "08", "09"):
        for side in ("left", "right"):
            (imgs / f"{side}{i}.jpg").symlink_to(src / f"{side}{i}.jpg")
    out = tmp_path / "out" / "calibration.json"
    rc = main(["calibrate", str(imgs), "--board", "9x6", "--square-mm", "24", "-o", str(out), "--report", str(tmp_path / "rep.json")])
    assert rc == 0
    text = capsys.readouterr().out
    assert "stereo RMS" in text and "views used (6)" in text and "views rejected (0)" in text
    calib = load_calibration(out)
    assert calib.image_size == (640, 512)
    assert calib.baseline_mm == pytest.approx(3.85 * 24, rel=0.05)
    ros = load_calibration(out.parent)  # falls back to calibration.json; read the YAMLs directly too
    from ralpmr.io.calibration import read_ros_camera_info

    yaml_cal = read_ros_camera_info(out.parent / "left.yaml", out.parent / "right.yaml")
    assert yaml_cal.baseline_mm == pytest.approx(calib.baseline_mm, rel=1e-3)
    assert ros.image_size == (640, 512)
    assert json.loads((tmp_path / "rep.json").read_text())["views_used"] == ["01", "02", "03", "05", "08", "09"]
    # -q: errors only (it printed the whole summary anyway); the file is the result
    quiet = tmp_path / "quiet" / "calibration.json"
    assert main(["calibrate", str(imgs), "--board", "9x6", "--square-mm", "24", "-o", str(quiet), "-q"]) == 0
    assert capsys.readouterr().out == "" and load_calibration(quiet).image_size == (640, 512)


def test_cli_bad_board_is_usage_error(tmp_path):
    from ralpmr.cli.main import main

    with pytest.raises(SystemExit) as exc:
        main(["calibrate", str(tmp_path), "--board", "nine", "--square-mm", "3"])
    assert exc.value.code == 2


def test_phantom_calibration_recovers_the_true_one(phantom_dir):
    """The phantom's rendered checkerboard views (9x6, 5 mm) give back its true calibration."""
    import json

    from ralpmr.io.calibration import StereoCalibration

    truth = json.loads((phantom_dir / "truth" / "truth.json").read_text())
    board = truth["board"]
    true = StereoCalibration.from_dict(truth["calibration"])
    calib, report = calibrate_stereo_from_folder(phantom_dir / "case" / "calib", tuple(board["inner_corners"]), board["square_mm"])
    assert report["rms_px"] < 0.3 and report["views_rejected"] == []
    for est, ref in ((calib.left, true.left), (calib.right, true.right)):
        np.testing.assert_allclose(est.K[[0, 1, 0, 1], [0, 1, 2, 2]], ref.K[[0, 1, 0, 1], [0, 1, 2, 2]], atol=3.0)
    assert calib.baseline_mm == pytest.approx(true.baseline_mm, abs=0.05)
    angle = np.degrees(np.arccos(np.clip((np.trace(calib.R @ true.R.T) - 1) / 2, -1, 1)))
    assert angle < 0.1


def _board_image(shift_px: int = 0) -> np.ndarray:
    """A clean 10×7-square board (9×6 inner corners, 20 px squares) on white, moved left by *shift_px*."""
    img = np.full((240, 320), 255, np.uint8)
    for r in range(7):
        for c in range(10):
            if (r + c) % 2 == 0:
                y, x = 50 + 20 * r, 60 + 20 * c - shift_px
                img[y : y + 20, x : x + 20] = 0
    return img


def test_board_views_from_images_in_memory():
    """The detection works on arrays: the paths only name the views, the right corners follow the shift."""
    from ralpmr.stereo.calibrate import detect_board_views

    left, right, blank = _board_image(), _board_image(shift_px=12), np.full((240, 320), 255, np.uint8)
    pairs = [("a", Path("left-a.png"), Path("right-a.png"), left, right), ("b", Path("l-b"), Path("r-b"), left, blank)]
    det = detect_board_views(pairs, (9, 6))
    assert [v.name for v in det.views] == ["a"] and det.image_size == (320, 240)
    assert det.views[0].left_path == Path("left-a.png")
    np.testing.assert_allclose(det.views[0].left_corners - det.views[0].right_corners, [[12, 0]] * 54, atol=0.3)
    assert det.rejected == [{"view": "b", "reason": "board 9x6 not found in the right image"}]
    with pytest.raises(InputDataError, match=r"right-a\.png: left image left-a\.png is 320x240 but right is 300x240"):
        detect_board_views([("a", Path("left-a.png"), Path("right-a.png"), left, right[:, :300])], (9, 6))
