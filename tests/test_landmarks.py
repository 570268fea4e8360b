"""Landmark registration: CSV reading, stereo triangulation of picks, registration.json."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from ralpmr.errors import InputDataError
from ralpmr.io.atomic import to_json
from ralpmr.io.calibration import CameraIntrinsics, StereoCalibration, save_calibration
from ralpmr.projection import project_stereo
from ralpmr.io.point_table import read_point_table
from ralpmr.pipeline.register_case import read_landmarks, register_case_from_landmarks
from ralpmr.stereo.triangulation import epipolar_distance_px, triangulate_pixels
from ralpmr.transforms import (
    R_LPS_TO_CAMERA_PRIOR,
    apply_transform,
    make_transform,
    rotation_angle_deg,
    rotation_from_euler_deg,
)


def endoscope(image_size=(1280, 1024)) -> StereoCalibration:
    """A slightly converged 5 mm-baseline stereo endoscope with barrel distortion."""
    K = np.array([[1100.0, 0.0, 636.0], [0.0, 1102.0, 515.0], [0.0, 0.0, 1.0]])
    R = rotation_from_euler_deg(0.3, -2.5, 0.2)
    centre_right = np.array([5.0, 0.05, 0.0])
    return StereoCalibration(
        image_size, CameraIntrinsics(K, [-0.21, 0.09, 0.0008, -0.0005, 0.0]),
        CameraIntrinsics(K * [[1.005], [1.005], [1.0]], [-0.19, 0.07, 0.0, 0.0003, 0.0]), R, -R @ centre_right,
    )


CAL = endoscope()
#: MRI → camera as in the RALP view: the prior rotation tilted a little, the prostate ~80 mm away.
MRI_CENTRE = np.array([-2.0, 55.0, -30.0])  # ≈ where the prostate sits in LPS
_R = rotation_from_euler_deg(8.0, -5.0, 4.0) @ R_LPS_TO_CAMERA_PRIOR
T_MRI_TO_CAMERA = make_transform(_R, np.array([2.0, -3.0, 80.0]) - _R @ MRI_CENTRE)


def mri_landmarks(rng, n):
    """Landmarks on and around a prostate-sized body (LPS mm)."""
    return MRI_CENTRE + rng.uniform(-1.0, 1.0, size=(n, 3)) * [18.0, 12.0, 15.0]


def camera_points(mri):
    return apply_transform(T_MRI_TO_CAMERA, mri)


def write_csv(path, header, rows, comment=None):
    lines = ([f"# {comment}"] if comment else []) + [",".join(header)]
    lines += [",".join("" if v is None else (v if isinstance(v, str) else f"{v:.6f}") for v in r) for r in rows]
    path.write_text("\n".join(lines) + "\n")
    return path


PIX_HEADER = ["label", "mri_x", "mri_y", "mri_z", "left_u", "left_v", "right_u", "right_v"]


def pixel_rows(mri, cam, rng, noise_px=0.3, labels=None, calib=CAL):
    l = project_stereo(calib, cam, "left") + rng.normal(scale=noise_px, size=(len(cam), 2))
    r = project_stereo(calib, cam, "right") + rng.normal(scale=noise_px, size=(len(cam), 2))
    labels = labels or [f"p{i}" for i in range(len(mri))]
    return [[lab, *m, *a, *b] for lab, m, a, b in zip(labels, mri, l, r)]


def test_triangulation_exact_and_noisy():
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-30, 30, (40, 2)), rng.uniform(50, 130, 40)]
    left, right = project_stereo(CAL, pts, "left"), project_stereo(CAL, pts, "right")
    X, reproj = triangulate_pixels(CAL, left, right)
    np.testing.assert_allclose(X, pts, atol=1e-6)
    assert reproj.max() < 1e-6
    assert epipolar_distance_px(CAL, left, right).max() < 1e-6
    noisy_l = left + rng.normal(scale=0.5, size=left.shape)
    noisy_r = right + rng.normal(scale=0.5, size=right.shape)
    X, reproj = triangulate_pixels(CAL, noisy_l, noisy_r)
    err = np.abs(X - pts)
    # Lateral error is sub-mm; depth error is larger with a 5 mm baseline, as it must be.
    assert np.median(err[:, :2]) < 0.15 and np.median(err[:, 2]) < 1.5
    assert 0.05 < np.median(reproj) < 1.0
    # Optimal triangulation cannot reproject worse than the picks' own noise allows.
    assert reproj.max() < 2.5


def test_csv_reading_rows_labels_and_comments(tmp_path):
    path = tmp_path / "pairs.csv"
    path.write_text(
        "# picked by hand\nlabel, MRI_X, mri_y, mri_z, cam_x, cam_y, cam_z, note\n"
        "apex, 1, 2, 3, 4, 5, 60, first\n\n# a comment line\n"
        "base,7,8,9,10,11,70,\n"
    )
    t = read_point_table(path, required=("mri_x", "mri_y", "mri_z"), optional=("cam_x", "cam_y", "cam_z", "left_u"))
    assert t.rows.tolist() == [3, 6] and t.labels == ["apex", "base"]
    assert "left_u" not in t.columns and t.columns["cam_z"].tolist() == [60.0, 70.0]
    assert t.row_name(1) == "row 6 (base)"
    semi = tmp_path / "semi.csv"
    semi.write_text("mri_x;mri_y;mri_z;cam_x;cam_y;cam_z\n1;2;3;4;5;60\n")
    assert read_point_table(semi, required=("mri_x", "cam_z")).columns["cam_z"].tolist() == [60.0]


@pytest.mark.parametrize("body, match", [
    ("mri_x,mri_y\n1,2\n", "lacks column"),
    ("mri_x,mri_y,mri_z,cam_x,cam_y,cam_z\n1,2,3,4,5,six\n", "row 2: cam_z = 'six' is not a number"),
    ("mri_x,mri_y,mri_z,cam_x,cam_y,cam_z\n1,2,3,4,5,\n", "row 2: give all of cam_x"),
    ("mri_x,mri_y,mri_z,cam_x,cam_y,cam_z,left_u,left_v,right_u,right_v\n1,2,3,4,5,60,1,2,3,4\n", "row 2 gives both"),
    ("mri_x,mri_y,mri_z,cam_x,cam_y,cam_z\n1,2,3,,,\n", "row 2 has neither"),
    ("mri_x,mri_y,mri_z,cam_x,cam_y,cam_z\n", "no landmark rows"),
    ("", "empty"),
    ("mri_x,mri_y,mri_z,cam_x,cam_y,cam_z\n1,2,3,4,5,60\n4,5,6,7,8,70\n", "at least 3"),
    ("mri_x,mri_y,mri_z,cam_x,cam_y,cam_z\n0,0,0,0,0,50\n10,10,10,10,10,60\n20,20,20,20,20,70\n", "collinear"),
])
def test_csv_errors_name_file_and_row(tmp_path, body, match):
    path = tmp_path / "bad.csv"
    path.write_text(body)
    with pytest.raises(InputDataError, match=match) as info:
        read_landmarks(path)
    assert str(path) in str(info.value)


def test_missing_file_and_missing_calibration(tmp_path):
    with pytest.raises(InputDataError, match="not found"):
        read_landmarks(tmp_path / "nope.csv")
    rows = pixel_rows(mri_landmarks(np.random.default_rng(1), 4), camera_points(mri_landmarks(np.random.default_rng(1), 4)),
                      np.random.default_rng(2))
    path = write_csv(tmp_path / "px.csv", PIX_HEADER, rows)
    with pytest.raises(InputDataError, match="calibration is needed"):
        read_landmarks(path)


def test_pixel_outside_image_names_row(tmp_path):
    rng = np.random.default_rng(3)
    mri = mri_landmarks(rng, 5)
    rows = pixel_rows(mri, camera_points(mri), rng)
    rows[3][7] = 1100.0  # right_v beyond the 1024-row image
    path = write_csv(tmp_path / "px.csv", PIX_HEADER, rows)
    with pytest.raises(InputDataError, match=r"row 5 \(p3\): right pixel .* outside the 1280x1024 image"):
        read_landmarks(path, CAL)


def test_inconsistent_pair_names_row(tmp_path):
    rng = np.random.default_rng(4)
    mri = mri_landmarks(rng, 6)
    rows = pixel_rows(mri, camera_points(mri), rng)
    rows[2][7] += 25.0  # the right pick is on another feature: 25 px off the epipolar line
    path = write_csv(tmp_path / "px.csv", PIX_HEADER, rows, comment="one bad right pick")
    with pytest.raises(InputDataError, match=r"row 5 \(p2\).*not the same point.*epipolar line"):
        read_landmarks(path, CAL)


def test_swapped_left_right_columns_are_refused(tmp_path):
    rng = np.random.default_rng(5)
    mri = mri_landmarks(rng, 6)
    rows = pixel_rows(mri, camera_points(mri), rng)
    swapped = [[r[0], *r[1:4], *r[6:8], *r[4:6]] for r in rows]
    path = write_csv(tmp_path / "px.csv", PIX_HEADER, swapped)
    with pytest.raises(InputDataError, match=r"row 2 \(p0\)"):
        read_landmarks(path, CAL)


def test_camera_points_in_metres_are_detected(tmp_path):
    rng = np.random.default_rng(6)
    mri = mri_landmarks(rng, 6)
    cam = camera_points(mri)
    header = ["mri_x", "mri_y", "mri_z", "cam_x", "cam_y", "cam_z"]
    path = write_csv(tmp_path / "m.csv", header, [[*m, *(c / 1000.0)] for m, c in zip(mri, cam)])
    with pytest.raises(InputDataError, match=r"row 2: cam_z = 0\.\d+ mm .*metres"):
        read_landmarks(path)
    # Camera depths plausible in mm but the MRI side in metres: caught by the spread check.
    path = write_csv(tmp_path / "m2.csv", header, [[*(m / 1000.0), *c] for m, c in zip(mri, cam)])
    with pytest.raises(InputDataError, match="MRI points spread 1000x less than the camera points.*metres"):
        read_landmarks(path)


def make_case(tmp_path, tumor=None):
    case = tmp_path / "case"
    (case / "preop").mkdir(parents=True)
    (case / "preop" / "preop.json").write_text(json.dumps({} if tumor is None else {"tumor_centroid_mri": list(tumor)}))
    save_calibration(case / "calibration.json", CAL)
    return case


def test_register_case_from_landmarks_with_outlier(tmp_path):
    rng = np.random.default_rng(7)
    mri = mri_landmarks(rng, 9)
    cam = camera_points(mri)
    rows = pixel_rows(mri, cam, rng, noise_px=0.3)
    rows[4][1] += 14.0  # mri_x of one landmark picked on the wrong structure
    rows = rows[:7] + [[lab, *m, None, None, None, None] for lab, m in zip(["c7", "c8"], mri[7:])]
    header = PIX_HEADER
    path = write_csv(tmp_path / "pairs.csv", header + ["cam_x", "cam_y", "cam_z"],
                     [r[:8] + [None, None, None] for r in rows[:7]] + [r[:4] + [None] * 4 + list(c) for r, c in zip(rows[7:], cam[7:])])
    tumor = MRI_CENTRE + [5.0, 3.0, -4.0]
    case = make_case(tmp_path, tumor)
    result = register_case_from_landmarks(case, path, case / "calibration.json")
    json.loads(to_json(result))  # JSON-clean: no NaN
    assert result["status"] == "ok" and result["method"] == "landmarks"
    assert result["outliers"] == [6]  # the fifth data row is file row 6
    assert result["n_pairs"] == 9 and result["inlier_fraction"] == pytest.approx(8 / 9)
    assert result["reprojection_px"][7] is None and max(result["reprojection_px"][0]) < 1.5
    T = np.asarray(result["T_mri_to_camera"])
    assert rotation_angle_deg(T, T_MRI_TO_CAMERA) < 2.0
    tumor_err = np.linalg.norm(apply_transform(T, tumor) - apply_transform(T_MRI_TO_CAMERA, tumor))
    assert tumor_err < 2.0
    assert 0 < result["expected_tre_mm_at_tumor"] < 3.0
    assert result["fre_rms_mm"] < 1.5 and result["fre_mm"][4] > 10.0
    assert result["mean_residual_mm"] <= result["fre_rms_mm"]


def test_register_cli_landmarks_writes_registration_json(tmp_path, capsys):
    from ralpmr.cli import main as cli_main
    from ralpmr.cli import register as register_cli

    rng = np.random.default_rng(8)
    mri = mri_landmarks(rng, 6)
    path = write_csv(tmp_path / "pairs.csv", PIX_HEADER, pixel_rows(mri, camera_points(mri), rng))
    case = make_case(tmp_path)
    parser = argparse.ArgumentParser()
    register_cli.add_parser(parser.add_subparsers(), cli_main.common_parent())
    out = tmp_path / "registration.json"
    args = parser.parse_args(["register", str(case), "--landmarks", str(path), "-o", str(out)])
    assert args.func(args) == 0
    result = json.loads(out.read_text())
    assert result["status"] == "ok" and result["expected_tre_mm_at_tumor"] is None
    assert rotation_angle_deg(np.asarray(result["T_mri_to_camera"]), T_MRI_TO_CAMERA) < 3.0
    assert capsys.readouterr().out == ""  # quiet by default
    args = parser.parse_args(["register", str(case), "--landmarks", str(path), "-o", str(out), "-v", "--force"])
    assert args.func(args) == 0
    # -v said nothing about the result before; now one line, as `capture -v` and `nudge -v` give
    said = capsys.readouterr().out.strip()
    assert said.startswith("registration ok: mean residual ") and said.endswith(f"-> {out}")
    assert f"{json.loads(out.read_text())['mean_residual_mm']:.2f} mm" in said


def test_similarity_option_estimates_scale(tmp_path):
    rng = np.random.default_rng(9)
    mri = mri_landmarks(rng, 8)
    cam = apply_transform(T_MRI_TO_CAMERA, MRI_CENTRE + 1.08 * (mri - MRI_CENTRE))  # MRI shrunk by 8 %
    header = ["mri_x", "mri_y", "mri_z", "cam_x", "cam_y", "cam_z"]
    path = write_csv(tmp_path / "s.csv", header, [[*m, *c] for m, c in zip(mri, cam)])
    case = make_case(tmp_path)
    result = register_case_from_landmarks(case, path, case / "calibration.json", similarity=True)
    assert result["scale"] == pytest.approx(1.08, abs=1e-6) and result["fre_rms_mm"] < 1e-6


def laparoscope_calibration(folder) -> StereoCalibration:
    """The upstream calibration of the real 1920x1080 stereo laparoscope (``calib.r2l`` is right → left)."""
    from ralpmr.transforms import invert_transform

    load = lambda name: np.loadtxt(folder / name)  # noqa: E731
    T_left_to_right = invert_transform(load("calib.r2l.txt"))
    return StereoCalibration(
        (1920, 1080), CameraIntrinsics(load("calib.left.intrinsic.txt"), load("calib.left.distortion.txt")),
        CameraIntrinsics(load("calib.right.intrinsic.txt"), load("calib.right.distortion.txt")),
        T_left_to_right[:3, :3], T_left_to_right[:3, 3],
    )


@pytest.mark.parametrize("frame", [798, 1095, 1338, 1884, 4848])
def test_real_laparoscope_corners_triangulate_onto_the_board(frame):
    """Real picks: the 140 detected corners of a 3 mm board, 8-13 cm from a 4.8 mm-baseline laparoscope."""
    from conftest import shared
    from ralpmr.register.points import register_points
    from ralpmr.calibrate.robot import board_corner_positions

    folder = shared("laparoscope-stereo-chessboard-14x10")
    cal = laparoscope_calibration(folder)
    left = np.loadtxt(folder / "left" / f"left-{frame}.png.points.txt")
    right = np.loadtxt(folder / "right" / f"right-{frame}.png.points.txt")
    X, reproj = triangulate_pixels(cal, left, right)
    assert np.median(reproj) < 0.35 and reproj.max() < 1.5
    assert np.median(epipolar_distance_px(cal, left, right)) < 0.7
    reg = register_points(board_corner_positions((14, 10), 3.0), X)
    # The corners lie on the printed 3 mm grid to within the stereo depth noise.
    assert reg.outliers.size == 0 and reg.fre_rms_mm < 0.7
    assert reg.scale == pytest.approx(1.0) and 80.0 < np.median(X[:, 2]) < 135.0


def _farthest_points(points, k, rng):
    chosen = [int(rng.integers(len(points)))]
    d = np.linalg.norm(points - points[chosen[0]], axis=1)
    for _ in range(k - 1):
        chosen.append(int(np.argmax(d)))
        d = np.minimum(d, np.linalg.norm(points - points[chosen[-1]], axis=1))
    return points[chosen]


def test_phantom_picked_pixels_recover_T_mri_to_camera(phantom_dir, tmp_path):
    """Landmarks on the phantom's true surfaces, 'picked' as their projections with the true
    calibration plus pixel noise, register back to the phantom's true T_mri_to_camera."""
    from ralpmr.io.calibration import load_calibration
    from ralpmr.register.landmarks import register_landmarks

    truth = json.loads((phantom_dir / "truth" / "truth.json").read_text())
    T_true = np.asarray(truth["T_mri_to_camera"], dtype=float)
    cal = load_calibration(phantom_dir / "case" / "calibration.json")
    rng = np.random.default_rng(11)
    surfaces = [np.load(phantom_dir / "truth" / "surfaces" / f"{organ}.npy")
                for organ in ("prostate", "bladder", "seminal_vesicles")]
    candidates = np.vstack(surfaces)
    cam = apply_transform(T_true, candidates)
    left, right = project_stereo(cal, cam, "left"), project_stereo(cal, cam, "right")
    w, h = cal.image_size
    visible = np.all((left > 20) & (left < [w - 20, h - 20]) & (right > 20) & (right < [w - 20, h - 20]), axis=1)
    visible &= cam[:, 2] > 10
    mri = _farthest_points(candidates[visible], 8, rng)
    cam = apply_transform(T_true, mri)
    rows = pixel_rows(mri + rng.normal(scale=0.4, size=mri.shape), cam, rng, noise_px=0.4, calib=cal)
    # One landmark picked on the wrong structure in both images (epipolar-consistent, 60 px away).
    for col in (4, 6):
        rows[3][col] += 60.0
    path = write_csv(tmp_path / "phantom_pairs.csv", PIX_HEADER, rows)
    tumor = np.asarray(truth["tumor_centroid_mri"], dtype=float)
    result = register_landmarks(read_landmarks(path, cal), tumor_centroid_mri=tumor)
    assert result["status"] == "ok" and result["outliers"] == [5]
    T = np.asarray(result["T_mri_to_camera"])
    assert rotation_angle_deg(T, T_true) < 2.0
    tre = float(np.linalg.norm(apply_transform(T, tumor) - apply_transform(T_true, tumor)))
    assert tre < 2.0
    assert result["expected_tre_mm_at_tumor"] < 2.0


def test_landmark_pairs_work_on_a_parsed_table_without_files():
    from ralpmr.io.point_table import PointTable
    from ralpmr.register.landmarks import landmark_pairs

    rng = np.random.default_rng(11)
    mri = mri_landmarks(rng, 5)
    cam = camera_points(mri)
    columns = {n: v for n, v in zip(["mri_x", "mri_y", "mri_z", "cam_x", "cam_y", "cam_z"], np.hstack([mri, cam]).T)}
    table = PointTable(Path("in-memory.csv"), np.arange(2, 7), [""] * 5, columns)
    pairs = landmark_pairs(table)
    np.testing.assert_array_equal(pairs.camera, cam)
    assert np.isnan(pairs.reprojection_px).all()
    with pytest.raises(InputDataError, match="in-memory.csv: row 2: cam_z"):
        landmark_pairs(PointTable(Path("in-memory.csv"), table.rows, table.labels, {**columns, "cam_z": -cam[:, 2]}))
