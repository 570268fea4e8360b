"""Stereo reconstruction pipeline: accuracy on the phantom and real data, outputs, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import shared

from ralpmr.errors import InputDataError
from ralpmr.io.calibration import CameraIntrinsics, StereoCalibration, load_calibration, save_calibration
from ralpmr.io.images import load_stereo_pair
from ralpmr.pipeline.write import write_reconstruction
from ralpmr.stereo.reconstruct import (
    ReconstructionParams,
    reconstruct_stereo,
)

OPENCAS = "opencas-stereo-liver-ct"
HAMLYN = "hamlyn-stereo-heart-phantom"


@pytest.fixture(scope="module")
def phantom_pair(phantom_dir):
    case = phantom_dir / "case"
    calib = load_calibration(case / "calibration.json")
    left, right = load_stereo_pair(case / "intraop" / "left.png", case / "intraop" / "right.png", calib)
    return calib, left, right, np.load(phantom_dir / "truth" / "depth_left.npy")


@pytest.fixture(scope="module")
def phantom_rec(phantom_pair):
    calib, left, right, _ = phantom_pair
    return reconstruct_stereo(left, right, calib)


def depth_errors(rec, depth):
    px = rec.pixels.astype(int)
    e = np.abs(rec.points[:, 2] - depth[px[:, 1], px[:, 0]])
    return e[np.isfinite(e)]


def smear(img: np.ndarray, center, radius: int) -> np.ndarray:
    """Blood on the lens: a large, strongly blurred red blob blended into the image (sensor noise on top)."""
    h, w = img.shape[:2]
    k = 8  # blur at 1/8 size: the same look, a fraction of the time
    blob = np.zeros((h // k, w // k), np.float32)
    cv2.circle(blob, (center[0] // k, center[1] // k), radius // k, 1.0, -1)
    blob = cv2.resize(cv2.GaussianBlur(blob, (0, 0), radius / 4 / k), (w, h))[..., None]
    small = cv2.resize(img, (w // k, h // k), interpolation=cv2.INTER_AREA).astype(np.float32)
    blurred = cv2.resize(cv2.GaussianBlur(small, (0, 0), 25 / k), (w, h))
    mix = 0.5 * blurred + 0.5 * np.array([120, 10, 10], np.float32)
    out = img * (1 - blob) + mix * blob + np.random.default_rng(0).normal(0, 2, img.shape)
    return np.clip(out, 0, 255).astype(np.uint8)


# ----------------------------------------------------------------------------- phantom


def test_phantom_depth_accuracy_meets_targets(phantom_pair, phantom_rec):
    """Issue 4 targets: median |depth error| ≤ 0.4 mm, p95 ≤ 2 mm, 10k–40k points and a mesh."""
    *_, depth = phantom_pair
    rec = phantom_rec
    e = depth_errors(rec, depth)
    assert len(e) == len(rec.points)
    assert np.median(e) <= 0.4
    assert np.percentile(e, 95) <= 2.0
    assert np.mean(e < 1.0) >= 0.9
    assert 10_000 <= len(rec.points) <= 40_000
    assert len(rec.faces) >= len(rec.points)  # a connected surface has ≈ 2 triangles per point
    assert rec.valid_fraction > 0.6 and rec.warnings == []


def test_points_are_in_the_left_unrectified_frame(phantom_pair, phantom_rec):
    """Projecting the points with the left camera's own K and distortion lands on their pixels."""
    calib, left, *_ = phantom_pair
    rec = phantom_rec
    proj, _ = cv2.projectPoints(rec.points, np.zeros(3), np.zeros(3), calib.left.K, calib.left.dist)
    assert np.max(np.abs(proj.reshape(-1, 2) - rec.pixels)) < 0.05
    np.testing.assert_array_equal(rec.colors, left[rec.pixels[:, 1].astype(int), rec.pixels[:, 0].astype(int)])
    np.testing.assert_allclose(rec.uv, (rec.pixels + 0.5) / np.array(calib.image_size), atol=1e-12)
    assert rec.uv.min() >= 0 and rec.uv.max() <= 1


def test_result_fields_and_timings(phantom_rec):
    rec = phantom_rec
    n = len(rec.points)
    assert rec.points.shape == (n, 3) and rec.colors.shape == (n, 3) and rec.colors.dtype == np.uint8
    assert rec.pixels.shape == (n, 2) and rec.uv.shape == (n, 2)
    assert rec.faces.ndim == 2 and rec.faces.shape[1] == 3 and rec.faces.max() < n
    assert set(rec.timings_s) == {"quality", "rectify", "disparity", "reproject", "cleanup", "mesh", "total"}
    c = rec.counts
    assert c["grid"] >= c["matched"] >= c["depth_threshold"] >= c["support_filter"] >= c["dbscan"] == n
    lo, hi = rec.disparity_range_px
    assert -160 <= lo < hi <= 160


def test_the_mesh_made_afterwards_is_the_same(phantom_pair, phantom_rec):
    """What the capture does (points first, mesh beside the registration) gives the same record."""
    from ralpmr.stereo.reconstruct import mesh_surface

    calib, left, right, _ = phantom_pair
    points_only = reconstruct_stereo(left, right, calib, mesh=False)
    assert len(points_only.faces) == 0 and "faces" not in points_only.counts and "mesh" not in points_only.timings_s
    np.testing.assert_array_equal(points_only.points, phantom_rec.points)
    meshed = mesh_surface(points_only)
    np.testing.assert_array_equal(meshed.faces, phantom_rec.faces)
    np.testing.assert_array_equal(meshed.uv, phantom_rec.uv)
    assert meshed.counts == phantom_rec.counts and list(meshed.timings_s) == list(phantom_rec.timings_s)
    assert len(points_only.faces) == 0  # not changed


def test_full_range_search_agrees_with_adaptive_range(phantom_pair, phantom_rec):
    calib, left, right, depth = phantom_pair
    rec = reconstruct_stereo(left, right, calib, ReconstructionParams(adaptive_range=False))
    assert rec.disparity_range_px[0] <= -160 and rec.disparity_range_px[1] >= 150
    assert abs(np.median(depth_errors(rec, depth)) - np.median(depth_errors(phantom_rec, depth))) < 0.05


def test_write_reconstruction_outputs(tmp_path, phantom_pair, phantom_rec):
    from ralpmr.io.ply import read_ply
    from ralpmr.scene.glb import read_glb

    calib, left, *_ = phantom_pair
    rec = phantom_rec
    paths = write_reconstruction(tmp_path / "out", rec, left)
    ply = read_ply(paths["points"])
    assert len(ply["vertices"]) == len(rec.points)
    np.testing.assert_allclose(ply["vertices"], rec.points, atol=1e-3)
    np.testing.assert_array_equal(ply["colors"], rec.colors)
    gltf, _ = read_glb(paths["surface"].read_bytes())
    assert "KHR_materials_unlit" in gltf.get("extensionsUsed", [])
    assert gltf["images"] and gltf["textures"]
    assert "TEXCOORD_0" in gltf["meshes"][0]["primitives"][0]["attributes"]
    summary = json.loads(paths["json"].read_text())
    assert summary["n_points"] == len(rec.points) and summary["n_faces"] == len(rec.faces)
    assert summary["warnings"] == [] and 0 < summary["valid_fraction"] <= 1
    assert set(summary["timings_s"]) >= {"disparity", "cleanup", "mesh", "total", "write"}
    assert not [p for p in (tmp_path / "out").iterdir() if p.name.startswith(".")]


def test_cli_reconstruct(tmp_path, phantom_dir):
    from ralpmr.cli.main import main

    case = phantom_dir / "case"
    out = tmp_path / "rec"
    rc = main(["reconstruct", "--left", str(case / "intraop" / "left.png"), "--right", str(case / "intraop" / "right.png"),
               "--calibration", str(case / "calibration.json"), "-o", str(out), "-q"])
    assert rc == 0
    assert {p.name for p in out.iterdir()} >= {"points.ply", "surface.glb", "reconstruction.json"}
    summary = json.loads((out / "reconstruction.json").read_text())
    assert summary["inputs"]["left"].endswith("left.png") and summary["n_points"] > 10_000


def _reconstruct_cli(case, out, *extra):
    from ralpmr.cli.main import main

    return main(["reconstruct", "--left", str(case / "intraop" / "left.png"), "--right", str(case / "intraop" / "right.png"),
                 "--calibration", str(case / "calibration.json"), "-o", str(out), "-q", *extra])


def test_cli_reconstruct_refuses_an_existing_folder_unless_forced(tmp_path, phantom_dir, capsys):
    case, out = phantom_dir / "case", tmp_path / "rec"
    out.mkdir()  # an empty folder is simply filled
    assert _reconstruct_cli(case, out) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    capsys.readouterr()
    assert _reconstruct_cli(case, out) == 1
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and f"{out}: already exists and is not empty (use --force" in err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert _reconstruct_cli(case, out, "--force") == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rec"]  # nothing hidden left beside it
    (out / "notes.txt").write_text("mine")
    assert _reconstruct_cli(case, out, "--force") == 1
    assert "notes.txt" in capsys.readouterr().err and (out / "notes.txt").exists()


def test_cli_a_mask_of_another_size_names_its_file(tmp_path, phantom_dir, capsys):
    cv2.imwrite(str(tmp_path / "small_mask.png"), np.full((100, 120), 255, np.uint8))
    assert _reconstruct_cli(phantom_dir / "case", tmp_path / "rec", "--mask", str(tmp_path / "small_mask.png")) == 1
    err = capsys.readouterr().err.strip()
    assert "small_mask.png: image is 120x100 but the calibration is for 1280x1024" in err and "\n" not in err
    assert not (tmp_path / "rec").exists()


def test_write_reconstruction_failing_halfway_leaves_nothing(tmp_path, phantom_pair, phantom_rec, monkeypatch):
    import errno

    import ralpmr.pipeline.write as write
    from ralpmr.errors import OutputError

    _, left, *_ = phantom_pair
    with pytest.raises(ValueError):  # an undecodable texture: refused before anything is written
        write_reconstruction(tmp_path / "bad", phantom_rec, b"not an image")
    old = write_reconstruction(tmp_path / "old", phantom_rec, left)
    before = {k: p.read_bytes() for k, p in old.items()}

    def disk_full(*args, **kwargs):  # points.ply and surface.glb are written by then
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(write, "reconstruction_json", disk_full)
    for out, replace in ((tmp_path / "new", False), (tmp_path / "old", True)):
        with pytest.raises(OutputError, match="no space left"):
            write_reconstruction(out, phantom_rec, left, replace=replace)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old"]
    assert {k: p.read_bytes() for k, p in old.items()} == before


# ----------------------------------------------------------------------------- bad input


def test_size_mismatch_names_both_sizes(tmp_path, phantom_dir):
    case = phantom_dir / "case"
    calib = load_calibration(case / "calibration.json")
    small = tmp_path / "left_small.png"
    cv2.imwrite(str(small), cv2.resize(cv2.imread(str(case / "intraop" / "left.png")), (640, 512)))
    with pytest.raises(InputDataError, match=r"left_small\.png: image is 640x512 but the calibration is for 1280x1024"):
        load_stereo_pair(small, case / "intraop" / "right.png", calib)


def test_unreadable_image_names_the_file(tmp_path, phantom_dir):
    case = phantom_dir / "case"
    calib = load_calibration(case / "calibration.json")
    bad = tmp_path / "right.png"
    bad.write_bytes(b"\x89PNG garbage")
    with pytest.raises(InputDataError, match=r"right\.png: unreadable image"):
        load_stereo_pair(case / "intraop" / "left.png", bad, calib)
    with pytest.raises(InputDataError, match="not found"):
        load_stereo_pair(tmp_path / "nope.png", bad, calib)


def test_cli_bad_input_is_one_line_error(tmp_path, phantom_dir, capsys):
    from ralpmr.cli.main import main

    case = phantom_dir / "case"
    bad = tmp_path / "left.png"
    bad.write_text("not an image")
    rc = main(["reconstruct", "--left", str(bad), "--right", str(case / "intraop" / "right.png"),
               "--calibration", str(case / "calibration.json"), "-o", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and "\n" not in err and "left.png: unreadable image" in err


@pytest.mark.parametrize("kind", ["blank", "saturated"])
def test_blank_or_saturated_image_finishes_with_warning(tmp_path, phantom_pair, kind):
    calib, left, right, _ = phantom_pair
    bad = np.zeros_like(left) if kind == "blank" else np.clip(left.astype(int) * 4, 0, 255).astype(np.uint8)
    rec = reconstruct_stereo(bad, right, calib)
    assert f"image_{kind}" in rec.warnings and "low_valid_fraction" in rec.warnings
    assert rec.valid_fraction < 0.1
    paths = write_reconstruction(tmp_path, rec, bad)
    summary = json.loads(paths["json"].read_text())
    assert f"image_{kind}" in summary["warnings"] and summary["valid_fraction"] < 0.1


@pytest.mark.parametrize("side", ["left", "right"])
def test_smeared_lens_finishes_with_warning(tmp_path, phantom_pair, phantom_rec, side):
    calib, left, right, depth = phantom_pair
    if side == "left":
        rec = reconstruct_stereo(smear(left, (640, 512), 300), right, calib)
    else:
        rec = reconstruct_stereo(left, smear(right, (600, 450), 300), calib)
    assert "image_smeared" in rec.warnings
    assert rec.quality[side]["smeared"] and not rec.quality["right" if side == "left" else "left"]["smeared"]
    assert rec.valid_fraction < phantom_rec.valid_fraction - 0.05
    # What is kept outside the smear is still right.
    assert np.median(depth_errors(rec, depth)) < 0.5
    summary = json.loads(write_reconstruction(tmp_path, rec, left)["json"].read_text())
    assert "image_smeared" in summary["warnings"]


def test_both_blank_gives_empty_result(phantom_pair, tmp_path):
    calib, left, right, _ = phantom_pair
    rec = reconstruct_stereo(np.zeros_like(left), np.zeros_like(right), calib)
    assert len(rec.points) == 0 and len(rec.faces) == 0 and rec.valid_fraction == 0
    assert {"image_blank", "low_valid_fraction", "no_points"} <= set(rec.warnings)
    paths = write_reconstruction(tmp_path, rec, left)
    assert json.loads(paths["json"].read_text())["n_points"] == 0


def test_array_size_mismatch_raises(phantom_pair):
    calib, left, right, _ = phantom_pair
    with pytest.raises(InputDataError, match="640x512 but the calibration is for 1280x1024"):
        reconstruct_stereo(cv2.resize(left, (640, 512)), right, calib)


# ----------------------------------------------------------------------------- real data


def _txt_calibration(folder: Path, size, k_left, k_right, d_left, d_right, extrinsic) -> StereoCalibration:
    T = np.loadtxt(folder / extrinsic)
    return StereoCalibration(size, CameraIntrinsics(np.loadtxt(folder / k_left), np.loadtxt(folder / d_left)),
                             CameraIntrinsics(np.loadtxt(folder / k_right), np.loadtxt(folder / d_right)), T[:3, :3], T[:3, 3])


def _bare_sgbm_points(left, right, calib, step):
    """Bare OpenCV SGBM: full-res rectify, SGBM −160..160 (block 5), every *step*-th left pixel, no clean-up."""
    from ralpmr.stereo.rectify import compute_rectification, sample_grid

    rect = compute_rectification(calib, 1.0)
    gl, gr = (cv2.cvtColor(cv2.remap(im, *maps, cv2.INTER_LINEAR), cv2.COLOR_RGB2GRAY)
              for im, maps in ((left, rect.maps_left), (right, rect.maps_right)))
    b = 5
    sgbm = cv2.StereoSGBM_create(minDisparity=-160, numDisparities=320, blockSize=b, P1=8 * b * b, P2=32 * b * b,
                                 disp12MaxDiff=1, uniquenessRatio=10, speckleWindowSize=100, speckleRange=32,
                                 mode=cv2.STEREO_SGBM_MODE_SGBM)
    disp = sgbm.compute(gl, gr).astype(np.float32) / 16.0
    disp[disp < -160] = np.nan
    pixels, rectified = sample_grid(calib, rect, step)
    cols = len(np.arange(step // 2, calib.image_size[0], step))
    d = cv2.remap(disp, rectified[:, 0].reshape(-1, cols), rectified[:, 1].reshape(-1, cols), cv2.INTER_NEAREST).ravel()
    ok = np.isfinite(d) & (d > 0)
    hom = np.column_stack([rectified[ok].astype(float), d[ok], np.ones(ok.sum())]) @ rect.Q.T
    return (hom[:, :3] / hom[:, 3:4]) @ rect.R1, pixels[ok]


def test_opencas_liver_raw_pair_without_a_mask_matches_bare_sgbm(tmp_path):
    """Real laparoscope pair of an ex-vivo liver, run as a user runs it: the CLI, the raw pair, no mask.

    The CT surface is already in the left camera frame.  The providers' evaluation mask only
    scores (points whose pixel lies inside it), for ours and a bare OpenCV SGBM alike.
    """
    from scipy.spatial import cKDTree

    from ralpmr.cli.main import main
    from ralpmr.io.ply import read_ply
    from ralpmr.projection import project_points

    d = shared(OPENCAS) / "Stereo_SD_d_complete_22"
    p = "Stereo_SD_d_complete_22_"
    calib = _txt_calibration(d, (720, 576), "calib.left.intrinsics.txt", "calib.right.intrinsics.txt",
                             "calib.left.distortion.txt", "calib.right.distortion.txt", "calib.l2r.txt")
    save_calibration(tmp_path / "calibration.json", calib)
    rc = main(["reconstruct", "--left", str(d / f"{p}IMG_left.bmp"), "--right", str(d / f"{p}IMG_right.bmp"),
               "--calibration", str(tmp_path / "calibration.json"), "-o", str(tmp_path / "out"), "-q"])
    assert rc == 0
    points = read_ply(tmp_path / "out" / "points.ply")["vertices"].astype(float)
    summary = json.loads((tmp_path / "out" / "reconstruction.json").read_text())
    organ = cv2.imread(str(d / f"{p}MASK_eval_inverted.png"), cv2.IMREAD_GRAYSCALE) > 127  # scoring only
    ct = cKDTree(np.loadtxt(d / f"{p}CT_cut.xyz"))

    def score(pts, px):
        finite = np.all(np.isfinite(px), axis=1) & np.all(np.isfinite(pts), axis=1)
        pts, px = pts[finite], px[finite]
        ij = np.clip(np.round(px).astype(int), 0, [719, 575])
        inside = organ[ij[:, 1], ij[:, 0]]
        dist, _ = ct.query(pts[inside])
        return int(inside.sum()), float(np.median(dist)), float(np.percentile(dist, 95))

    n_ours, med_ours, p95_ours = score(points, project_points(points, calib.left.K, calib.left.dist))
    left, right = load_stereo_pair(d / f"{p}IMG_left.bmp", d / f"{p}IMG_right.bmp", calib)
    n_sgbm, med_sgbm, p95_sgbm = score(*_bare_sgbm_points(left, right, calib, summary["counts"]["step_px"]))
    # measured: ours 905 points, median 0.73, p95 1.56 mm; bare SGBM 948, 0.68 / 1.54 mm
    assert p95_ours <= 2.0 and p95_ours <= p95_sgbm + 0.1 and med_ours < 1.0
    assert n_ours >= 0.8 * n_sgbm


def test_hamlyn_heart_phantom_runs(tmp_path):
    d = shared(HAMLYN)
    calib = _txt_calibration(d, (360, 288), "calib.left.intrinsic.txt", "calib.right.intrinsic.txt",
                             "calib.left.distortion.txt", "calib.right.distortion.txt", "calib.l2r.4x4")
    save_calibration(tmp_path / "calibration.json", calib)
    from ralpmr.cli.main import main

    rc = main(["reconstruct", "--left", str(d / "f7_dynamic_deint_L_0100.png"), "--right", str(d / "f7_dynamic_deint_R_0100.png"),
               "--calibration", str(tmp_path / "calibration.json"), "-o", str(tmp_path / "out"), "-q",
               "--mask", str(d / "f7_dynamic_deint_mask_0100.png"), "--step", "1"])
    assert rc == 0
    summary = json.loads((tmp_path / "out" / "reconstruction.json").read_text())
    # upstream OpenCV SGBM with this mask: 6000–8000 points at every pixel
    assert 4000 < summary["n_points"] < 12000 and summary["n_faces"] > summary["n_points"]
    from ralpmr.io.ply import read_ply

    z = read_ply(tmp_path / "out" / "points.ply")["vertices"][:, 2]
    assert 20 < np.median(z) < 200


def test_hamlyn_unmasked_step_1_says_when_the_grid_is_coarsened(tmp_path, capsys):
    """Every pixel of the unmasked Hamlyn pair would match > 40,000 points: the grid is coarsened, and the user told."""
    d = shared(HAMLYN)
    calib = _txt_calibration(d, (360, 288), "calib.left.intrinsic.txt", "calib.right.intrinsic.txt",
                             "calib.left.distortion.txt", "calib.right.distortion.txt", "calib.l2r.4x4")
    save_calibration(tmp_path / "calibration.json", calib)
    from ralpmr.cli.main import main

    rc = main(["reconstruct", "--left", str(d / "f7_dynamic_deint_L_0100.png"), "--right", str(d / "f7_dynamic_deint_R_0100.png"),
               "--calibration", str(tmp_path / "calibration.json"), "-o", str(tmp_path / "out"), "--step", "1"])
    assert rc == 0
    summary = json.loads((tmp_path / "out" / "reconstruction.json").read_text())
    step = summary["counts"]["step_px"]
    assert step > 1  # measured: step 2, 11,455 points (--max-points 0: 41,334)
    assert f"grid step {step} px instead of --step 1: more than --max-points 40000" in capsys.readouterr().out


def test_a_dark_red_left_image_is_named_with_what_is_wrong(tmp_path, capsys):
    """Blood on the left lens: the real Hamlyn right image beside an all dark-red left one."""
    d = shared(HAMLYN)
    calib = _txt_calibration(d, (360, 288), "calib.left.intrinsic.txt", "calib.right.intrinsic.txt",
                             "calib.left.distortion.txt", "calib.right.distortion.txt", "calib.l2r.4x4")
    save_calibration(tmp_path / "calibration.json", calib)
    red = np.zeros((288, 360, 3), np.uint8)
    red[..., 2] = 70  # BGR: dark red
    cv2.imwrite(str(tmp_path / "blood.png"), red)
    from ralpmr.cli.main import main

    rc = main(["reconstruct", "--left", str(tmp_path / "blood.png"), "--right", str(d / "f7_dynamic_deint_R_0100.png"),
               "--calibration", str(tmp_path / "calibration.json"), "-o", str(tmp_path / "out")])
    assert rc == 0  # documented: a bad image still gives a result, with its warning
    err = capsys.readouterr().err
    assert f"warning: {tmp_path / 'blood.png'} (left image) is blank (grey std 0.0)" in err
    assert "(right image)" not in err
    assert "image_blank" in json.loads((tmp_path / "out" / "reconstruction.json").read_text())["warnings"]


@pytest.mark.parametrize("max_points", [0, -1])
def test_a_max_points_below_one_is_refused_not_a_nan_grid_step(max_points):
    # `ralpmr reconstruct --max-points -1` ended in "ValueError: cannot convert float NaN to integer" and a traceback
    with pytest.raises(ValueError, match="max_points must be >= 1 or None"):
        ReconstructionParams(max_points=max_points)
    assert ReconstructionParams(max_points=None).max_points is None
