"""Robot-to-camera (slave) calibration: probing board corners and the video route."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from ralpmr.errors import InputDataError
from ralpmr.io.atomic import to_json
from ralpmr.io.calibration import CameraIntrinsics, StereoCalibration, save_calibration
from ralpmr.projection import project_stereo
from ralpmr.calibrate.robot import (
    board_corner_positions,
    board_pose_from_image,
    calibrate_probing,
    calibrate_video,
)
from ralpmr.transforms import (
    apply_transform,
    invert_transform,
    make_transform,
    rotation_angle_deg,
    rotation_from_euler_deg,
)

BOARD = (9, 6)
SQUARE = 4.0


def small_endoscope() -> StereoCalibration:
    """640x512 stereo endoscope, 5 mm baseline, mild barrel distortion."""
    K = np.array([[560.0, 0.0, 322.0], [0.0, 561.0, 254.0], [0.0, 0.0, 1.0]])
    R = rotation_from_euler_deg(0.2, -2.0, 0.1)
    return StereoCalibration((640, 512), CameraIntrinsics(K, [-0.15, 0.05, 0.0005, -0.0003, 0.0]),
                             CameraIntrinsics(K, [-0.14, 0.04, 0.0, 0.0, 0.0]), R, -R @ np.array([5.0, 0.0, 0.0]))


CAL = small_endoscope()
#: Robot (dVRK PSM base, mm) → left camera: an arbitrary but fixed rigid transform.
T_ROBOT_TO_CAMERA = make_transform(rotation_from_euler_deg(160.0, 20.0, -35.0), [-20.0, 45.0, 60.0])


def board_pose(rx=10.0, ry=-8.0, rz=3.0, t=(-16.0, -10.0, 70.0)):
    """A board in front of the camera with its first corner towards the image's top left."""
    return make_transform(rotation_from_euler_deg(rx, ry, rz), t)


def render_board(calib: StereoCalibration, T_board_to_camera: np.ndarray, supersample: int = 2) -> np.ndarray:
    """Image of the checkerboard seen by the left camera, with lens distortion and anti-aliasing."""
    import cv2

    w, h = calib.image_size
    K, dist = calib.left.K, calib.left.dist
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    acc = np.zeros((h, w))
    H = np.c_[T_board_to_camera[:3, 0], T_board_to_camera[:3, 1], T_board_to_camera[:3, 3]]
    Hinv = np.linalg.inv(H)
    offsets = (np.arange(supersample) + 0.5) / supersample - 0.5
    px = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
    centre_xy = cv2.undistortPoints(px, K, dist, None, None, None,
                                    (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 20, 1e-9)).reshape(-1, 2)
    for du in offsets:
        for dv in offsets:
            # Sub-pixel samples: the distortion barely changes across one pixel.
            xy = centre_xy + [du / K[0, 0], dv / K[1, 1]]
            b = np.c_[xy, np.ones(len(xy))] @ Hinv.T
            bx, by = b[:, 0] / b[:, 2], b[:, 1] / b[:, 2]
            inside = (bx > -SQUARE) & (bx < BOARD[0] * SQUARE) & (by > -SQUARE) & (by < BOARD[1] * SQUARE)
            black = ((np.floor(bx / SQUARE) + np.floor(by / SQUARE)) % 2 == 0) & inside
            margin = (bx > -2 * SQUARE) & (bx < (BOARD[0] + 1) * SQUARE) & (by > -2 * SQUARE) & (by < (BOARD[1] + 1) * SQUARE)
            acc += np.where(black, 25.0, np.where(margin, 230.0, 120.0)).reshape(h, w)
    return np.clip(acc / supersample**2, 0, 255).astype(np.uint8)


def probes(T_board_to_camera, corners_idx, rng, noise_mm=0.3):
    board = board_corner_positions(BOARD, SQUARE)[corners_idx]
    cam = apply_transform(T_board_to_camera, board)
    robot = apply_transform(invert_transform(T_ROBOT_TO_CAMERA), cam) + rng.normal(scale=noise_mm, size=board.shape)
    return robot, board


def test_board_corner_positions_follow_opencv_order():
    c = board_corner_positions((3, 2), 5.0)
    np.testing.assert_allclose(c, [[0, 0, 0], [5, 0, 0], [10, 0, 0], [0, 5, 0], [5, 5, 0], [10, 5, 0]])


@pytest.fixture(scope="module")
def board_image():
    return render_board(CAL, board_pose())


def test_board_pose_from_rendered_image(board_image):
    T_true = board_pose()
    img = board_image
    pose = board_pose_from_image(img, CAL, BOARD, SQUARE, source="synthetic.png")
    assert pose.reprojection_rms_px < 0.3
    assert rotation_angle_deg(pose.T_board_to_camera, T_true) < 0.5
    assert np.linalg.norm(pose.T_board_to_camera[:3, 3] - T_true[:3, 3]) < 0.5
    expected_origin = project_stereo(CAL, T_true[:3, 3][None], "left")[0]
    assert np.linalg.norm(np.asarray(pose.origin_px) - expected_origin) < 0.5
    with pytest.raises(InputDataError, match="synthetic.png: no 9x6 inner-corner checkerboard"):
        board_pose_from_image(np.full_like(img, 128), CAL, BOARD, SQUARE, source="synthetic.png")
    with pytest.raises(InputDataError, match="calibration is for 640x512"):
        board_pose_from_image(img[:500], CAL, BOARD, SQUARE)


def test_board_origin_follows_the_black_corner_not_the_detection_order():
    T_true = board_pose(rz=183.0, t=(16.0, 10.0, 72.0))  # board turned over: origin at the image's bottom right
    pose = board_pose_from_image(render_board(CAL, T_true), CAL, BOARD, SQUARE)
    assert pose.origin_by_colour
    assert rotation_angle_deg(pose.T_board_to_camera, T_true) < 0.5
    assert np.linalg.norm(pose.T_board_to_camera[:3, 3] - T_true[:3, 3]) < 0.5


def test_probing_single_view_with_one_bad_touch():
    rng = np.random.default_rng(0)
    T_b2c = board_pose()
    idx = [0, 4, 8, 22, 26, 45, 49, 53]
    robot, board = probes(T_b2c, idx, rng)
    robot[3] += [6.0, -7.0, 3.0]  # the tip slipped off corner 22
    cal = calibrate_probing(robot, board, board_to_camera=T_b2c)
    assert cal.errors_frame == "camera"
    assert np.flatnonzero(~cal.inliers).tolist() == [3]
    assert rotation_angle_deg(cal.T_robot_to_camera, T_ROBOT_TO_CAMERA) < 1.0
    centre = apply_transform(T_b2c, board.mean(axis=0))
    robot_centre = apply_transform(invert_transform(T_ROBOT_TO_CAMERA), centre)
    assert np.linalg.norm(apply_transform(cal.T_robot_to_camera, robot_centre) - centre) < 0.5
    T_r2b = cal.T_robot_to_board[0]
    assert rotation_angle_deg(T_r2b, invert_transform(T_b2c) @ T_ROBOT_TO_CAMERA) < 1.0
    d = cal.to_dict(rows=list(range(2, 10)))
    json.loads(to_json(d))
    assert d["outliers"] == [5] and d["status"] == "ok" and d["rms_error_mm"] < 1.0 and d["errors_mm"][3] > 5.0


def test_probing_board_frame_only_and_views():
    rng = np.random.default_rng(1)
    T_b2c = board_pose()
    robot, board = probes(T_b2c, [0, 8, 45, 53, 20], rng, noise_mm=0.0)
    cal = calibrate_probing(robot, board)
    assert cal.T_robot_to_camera is None and cal.errors_frame == "board"
    np.testing.assert_allclose(cal.T_robot_to_board[0], invert_transform(T_b2c) @ T_ROBOT_TO_CAMERA, atol=1e-8)
    # The paper's protocol: several board placements, at least four touches each.
    poses = {0: board_pose(), 1: board_pose(25, 5, -10, (-10, -15, 80)), 2: board_pose(-5, 20, 8, (-20, -5, 65))}
    robots, boards, views = [], [], []
    for v, T in poses.items():
        r, b = probes(T, [0, 8, 45, 53], rng, noise_mm=0.3)
        robots.append(r), boards.append(b), views.extend([v] * 4)
    robot, board = np.vstack(robots), np.vstack(boards)
    cal = calibrate_probing(robot, board, board_to_camera=poses, views=views)
    assert sorted(cal.T_robot_to_board) == [0, 1, 2]
    assert rotation_angle_deg(cal.T_robot_to_camera, T_ROBOT_TO_CAMERA) < 1.0 and cal.rms_error_mm < 1.0
    with pytest.raises(InputDataError, match="board moved between views"):
        calibrate_probing(robot, board, views=views)
    with pytest.raises(InputDataError, match="no board pose for view 2"):
        calibrate_probing(robot, board, board_to_camera={0: poses[0], 1: poses[1]}, views=views)
    with pytest.raises(InputDataError, match="metres instead of mm"):
        calibrate_probing(robot / 1000.0, board, board_to_camera=poses, views=views)


def tool_track(rng, n=15):
    """Tool-point positions in the robot frame spread over the camera's view (mm)."""
    cam = np.c_[rng.uniform(-20, 20, (n, 2)), rng.uniform(55, 100, n)]
    return apply_transform(invert_transform(T_ROBOT_TO_CAMERA), cam), cam


def test_video_calibration_with_outlier():
    from ralpmr.stereo.triangulation import triangulate_pixels

    rng = np.random.default_rng(2)
    robot, cam = tool_track(rng)
    left = project_stereo(CAL, cam, "left") + rng.normal(scale=0.3, size=(len(cam), 2))
    right = project_stereo(CAL, cam, "right") + rng.normal(scale=0.3, size=(len(cam), 2))
    left[6] += [40.0, 0.0]  # the wrong joint picked in both images (epipolar-consistent, but elsewhere)
    right[6] += [40.0, 0.0]
    X, reproj = triangulate_pixels(CAL, left, right)
    cal = calibrate_video(robot, X)
    assert np.flatnonzero(~cal.inliers).tolist() == [6]
    assert rotation_angle_deg(cal.T_robot_to_camera, T_ROBOT_TO_CAMERA) < 1.5
    centre = cam.mean(axis=0)
    err = np.linalg.norm(apply_transform(cal.T_robot_to_camera, apply_transform(invert_transform(T_ROBOT_TO_CAMERA), centre)) - centre)
    assert err < 0.7
    assert cal.rms_error_mm < 1.5


def _parser():
    from ralpmr.cli import calibrate_robot
    from ralpmr.cli import main as cli_main

    parser = argparse.ArgumentParser()
    calibrate_robot.add_parser(parser.add_subparsers(), cli_main.common_parent())
    return parser


def _run(argv):
    args = _parser().parse_args(argv)
    return args.func(args)


def test_cli_probe_with_board_image(tmp_path, board_image):
    import cv2

    rng = np.random.default_rng(3)
    T_b2c = board_pose()
    cv2.imwrite(str(tmp_path / "left_00.png"), board_image)
    save_calibration(tmp_path / "calibration.json", CAL)
    idx = np.array([0, 4, 8, 27, 31, 45, 49, 53])
    robot, _ = probes(T_b2c, idx, rng)
    lines = ["# dVRK PSM1 tip, metres", "label,robot_x,robot_y,robot_z,board_col,board_row"]
    lines += [f"c{k},{r[0] / 1000:.7f},{r[1] / 1000:.7f},{r[2] / 1000:.7f},{k % BOARD[0]},{k // BOARD[0]}" for k, r in zip(idx, robot)]
    csv_path = tmp_path / "probes.csv"
    csv_path.write_text("\n".join(lines) + "\n")
    out = tmp_path / "robot.json"
    base = ["calibrate-robot", "probe", str(csv_path), "--board-image", str(tmp_path / "left_00.png"),
            "--calibration", str(tmp_path / "calibration.json"), "--board", "9x6", "--square-mm", str(SQUARE), "-o", str(out)]
    with pytest.raises(InputDataError, match="try --robot-units m"):
        _run(base)
    assert _run(base + ["--robot-units", "m"]) == 0
    d = json.loads(out.read_text())
    assert d["method"] == "probe" and d["n_pairs"] == 8 and d["rows"][0] == 3 and d["outliers"] == []
    assert rotation_angle_deg(np.asarray(d["T_robot_to_camera"]), T_ROBOT_TO_CAMERA) < 1.5
    assert d["rms_error_mm"] < 1.0 and d["board_poses"]["0"]["reprojection_rms_px"] < 0.3
    # The same with the pose given as a file, and the square by its old name (--square).
    (tmp_path / "pose.json").write_text(json.dumps({"T_board_to_camera": T_b2c.tolist()}))
    assert _run(["calibrate-robot", "probe", str(csv_path), "--board-pose", str(tmp_path / "pose.json"),
                 "--square", str(SQUARE), "--robot-units", "m", "-o", str(out)]) == 0
    assert rotation_angle_deg(np.asarray(json.loads(out.read_text())["T_robot_to_camera"]), T_ROBOT_TO_CAMERA) < 1.0
    with pytest.raises(InputDataError, match="need --square-mm"):
        _run(["calibrate-robot", "probe", str(csv_path), "-o", str(out)])


@pytest.mark.parametrize("command", [["calibrate", "IMAGES", "--square-mm", "5"], ["calibrate-robot", "probe", "P.csv"]])
def test_a_bad_board_is_the_same_usage_error_in_both_commands(command, capsys):
    from ralpmr.cli.main import main

    with pytest.raises(SystemExit) as exc:
        main([*command, "--board", "9y6"])
    assert exc.value.code == 2
    assert "--board: board must be COLSxROWS inner corners, e.g. 14x10 (got '9y6')" in capsys.readouterr().err


@pytest.mark.parametrize("square", ["-5", "0", "nan", "five"])
@pytest.mark.parametrize(
    "command",
    [["calibrate", "IMAGES", "--board", "9x6", "--square-mm"], ["calibrate-robot", "probe", "P.csv", "--square-mm"],
     ["calibrate-robot", "probe", "P.csv", "--square"]],
)
def test_a_square_that_is_not_a_positive_size_is_a_usage_error(command, square, capsys):
    """A negative square turned the probe board frame by 180° and still reported status ok."""
    from ralpmr.cli.main import main

    with pytest.raises(SystemExit) as exc:
        main([*command, square])
    assert exc.value.code == 2
    assert "square size must be a" in capsys.readouterr().err


def test_cli_video_from_pixels(tmp_path):
    rng = np.random.default_rng(4)
    robot, cam = tool_track(rng, 10)
    left = project_stereo(CAL, cam, "left") + rng.normal(scale=0.3, size=(len(cam), 2))
    right = project_stereo(CAL, cam, "right") + rng.normal(scale=0.3, size=(len(cam), 2))
    save_calibration(tmp_path / "calibration.json", CAL)
    lines = ["robot_x,robot_y,robot_z,left_u,left_v,right_u,right_v"]
    lines += [",".join(f"{v:.4f}" for v in (*r, *a, *b)) for r, a, b in zip(robot, left, right)]
    csv_path = tmp_path / "tool.csv"
    csv_path.write_text("\n".join(lines) + "\n")
    out = tmp_path / "robot.json"
    assert _run(["calibrate-robot", "video", str(csv_path), "--calibration", str(tmp_path / "calibration.json"), "-o", str(out)]) == 0
    d = json.loads(out.read_text())
    assert d["method"] == "video" and d["status"] == "ok" and len(d["reprojection_px"]) == 10
    assert rotation_angle_deg(np.asarray(d["T_robot_to_camera"]), T_ROBOT_TO_CAMERA) < 2.0
    cells = lines[4].split(",")
    lines[4] = ",".join(cells[:6] + [f"{float(cells[6]) + 30:.4f}"])  # right_v 30 px off the epipolar line
    csv_path.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputDataError, match="row 5: the left and right pixels are not the same point"):
        _run(["calibrate-robot", "video", str(csv_path), "--calibration", str(tmp_path / "calibration.json"), "-o", str(out)])
    with pytest.raises(InputDataError, match="--calibration C is needed"):
        _run(["calibrate-robot", "video", str(csv_path), "-o", str(out)])


def test_board_pose_on_a_real_laparoscope_image():
    """Real 1920x1080 laparoscope frame of a 14x10, 3 mm board: PnP pose against stereo triangulation."""
    import cv2
    from conftest import shared
    from scipy.spatial import cKDTree
    from test_landmarks import laparoscope_calibration

    from ralpmr.stereo.triangulation import triangulate_pixels

    folder = shared("laparoscope-stereo-chessboard-14x10")
    cal = laparoscope_calibration(folder)
    frame = 1095
    left_pose = board_pose_from_image(cv2.imread(str(folder / "left" / f"left-{frame}.png")), cal, (14, 10), 3.0)
    right_pose = board_pose_from_image(cv2.imread(str(folder / "right" / f"right-{frame}.png")), cal, (14, 10), 3.0,
                                       camera="right")
    assert left_pose.reprojection_rms_px < 1.0 and not left_pose.origin_by_colour  # 14 + 10 even: ends alike
    X, _ = triangulate_pixels(cal, np.loadtxt(folder / "left" / f"left-{frame}.png.points.txt"),
                              np.loadtxt(folder / "right" / f"right-{frame}.png.points.txt"))
    model = board_corner_positions((14, 10), 3.0)
    for pose in (left_pose, right_pose):
        corners = apply_transform(pose.T_board_to_camera, model)
        assert np.mean(cKDTree(X).query(corners)[0]) < 1.0  # mm, at ~12 cm
    # Both cameras see the same board pose once the right one is carried into the left frame.
    assert rotation_angle_deg(left_pose.T_board_to_camera, right_pose.T_board_to_camera) < 2.0
    assert np.linalg.norm(left_pose.T_board_to_camera[:3, 3] - right_pose.T_board_to_camera[:3, 3]) < 2.0


def test_phantom_probing_with_board_images(phantom_dir, tmp_path):
    """The paper's protocol on the phantom's rendered calibration views: the board in three placements,
    four touched corners each (one touch slips), board poses found from the left images."""
    truth = json.loads((phantom_dir / "truth" / "truth.json").read_text())
    if "board_poses" not in truth:
        pytest.skip("phantom truth has no board_poses")
    board = tuple(truth["board"]["inner_corners"])
    square = float(truth["board"]["square_mm"])
    views = truth["board_poses"][:3]
    rng = np.random.default_rng(12)
    model = board_corner_positions(board, square)
    cols, rows = board
    touched = [0, cols - 1, (rows - 1) * cols, rows * cols - 1]  # the four outer inner corners
    lines = ["label,view,robot_x,robot_y,robot_z,board_col,board_row"]
    for v, pose in enumerate(views):
        cam = apply_transform(np.asarray(pose["T_board_to_left"]), model[touched])
        robot = apply_transform(invert_transform(T_ROBOT_TO_CAMERA), cam) + rng.normal(scale=0.3, size=cam.shape)
        if v == 1:
            robot[2] += [0.0, 8.0, -5.0]  # the tip slipped
        lines += [f"v{v}c{k},{v},{r[0] / 1000:.7f},{r[1] / 1000:.7f},{r[2] / 1000:.7f},{k % cols},{k // cols}"
                  for k, r in zip(touched, robot)]
    csv_path = tmp_path / "probes.csv"
    csv_path.write_text("\n".join(lines) + "\n")
    out = tmp_path / "robot.json"
    images = [str(phantom_dir / "case" / pose["image"]) for pose in views]
    argv = ["calibrate-robot", "probe", str(csv_path), "--calibration", str(phantom_dir / "case" / "calibration.json"),
            "--board", f"{cols}x{rows}", "--square-mm", str(square), "--robot-units", "m", "-o", str(out)]
    for img in images:
        argv += ["--board-image", img]
    assert _run(argv) == 0
    d = json.loads(out.read_text())
    assert d["outliers"] == [8]  # view 1, third touch: file row 2 + 4 + 2
    assert sorted(d["T_robot_to_board"]) == ["0", "1", "2"]
    T = np.asarray(d["T_robot_to_camera"])
    assert rotation_angle_deg(T, T_ROBOT_TO_CAMERA) < 1.0
    for v, pose in enumerate(views):
        assert rotation_angle_deg(np.asarray(d["board_poses"][str(v)]["T_board_to_camera"]), np.asarray(pose["T_board_to_left"])) < 0.2
    centre = apply_transform(np.asarray(views[0]["T_board_to_left"]), model.mean(axis=0))
    robot_centre = apply_transform(invert_transform(T_ROBOT_TO_CAMERA), centre)
    assert np.linalg.norm(apply_transform(T, robot_centre) - centre) < 1.0
    assert d["rms_error_mm"] < 1.0


def test_board_image_errors_name_the_file(tmp_path):
    from ralpmr.pipeline.calibrate_robot import board_poses_from_images

    save_calibration(tmp_path / "calibration.json", CAL)
    (tmp_path / "bad.png").write_bytes(b"not an image")
    for name, says in (("nope.png", "image file not found"), ("bad.png", "unreadable image")):
        with pytest.raises(InputDataError, match=rf"{name}: {says}"):
            board_poses_from_images([tmp_path / name], tmp_path / "calibration.json", "9x6", SQUARE)


def test_board_images_without_what_they_need_name_all_of_it_in_the_library_too(tmp_path):
    # the CLI's usage error and the library's check are one list (the library named one missing option at a time)
    from ralpmr.pipeline.calibrate_robot import board_poses_from_images

    with pytest.raises(InputDataError, match="needs --calibration C, --board COLSxROWS, --square-mm S to find"):
        board_poses_from_images([tmp_path / "left_00.png"], None, None, None)
