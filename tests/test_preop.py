"""The pre-op pipeline on the phantom: every organ, the accuracy targets, outputs, bad input, reruns."""

from __future__ import annotations

import json
import logging
import shutil

import numpy as np
import pydicom
import pytest
import trimesh
from conftest import shared

from ralpmr.case import open_case
from ralpmr.errors import InputDataError, RalpmrError
from ralpmr.pipeline.preop import run_preop
from ralpmr.pipeline.records import load_preop
from ralpmr.pipeline.structures import preop_inputs_sha256
from ralpmr.shape.metrics import symmetric_surface_distance

PHANTOM_ORGANS = {"prostate", "bladder", "rectum", "seminal_vesicles", "urethra", "nvb_left", "nvb_right", "tumor_1"}


@pytest.fixture(scope="module")
def full_run(phantom_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("preop") / "preop"
    summary = run_preop(phantom_dir / "case", out, reuse=False)
    return summary, out


@pytest.fixture()
def mri_copy(phantom_dir, tmp_path):
    """A writable copy of the phantom case (MRI only) to break in various ways."""
    case = tmp_path / "case"
    shutil.copytree(phantom_dir / "case" / "mri", case / "mri")
    return case


@pytest.mark.slow  # shares one full 8-organ run (~15 s)
def test_every_phantom_organ_is_modelled(full_run):
    summary, out = full_run
    assert set(summary["organs"]) == PHANTOM_ORGANS
    assert summary["errors"] == {}
    for organ, info in summary["organs"].items():
        assert info["method"] in ("hybrid", "poisson")
        assert info["fit_error_mm"]["mean"] < 0.3, organ
        assert info["n_contour_points"] > 100
        mesh = trimesh.load(out / "models" / f"{organ}.ply", process=False)
        assert len(mesh.faces) > 500
    for organ in ("urethra", "nvb_left", "nvb_right"):
        assert summary["organs"][organ]["method"] == "poisson" and summary["organs"][organ]["n_params"] is None


@pytest.mark.slow  # shares one full 8-organ run (~15 s)
def test_prostate_targets(full_run, phantom_dir):
    summary, out = full_run
    info = summary["organs"]["prostate"]
    assert info["method"] == "hybrid" and info["n_params"] <= 300
    assert info["fit_error_mm"]["mean"] <= 0.30
    assert info["seconds"] > 0  # its size is a figure of benchmarks/shape_fit.py: timed assertions make CI flaky
    pre = load_preop(out)
    V, F = pre.meshes["prostate"]
    assert trimesh.Trimesh(V, F, process=False).is_watertight
    truth = np.load(phantom_dir / "truth" / "surfaces" / "prostate.npy")
    assert symmetric_surface_distance(V, F, truth)["mean"] <= 0.5


@pytest.mark.slow  # shares one full 8-organ run (~15 s)
def test_centroids_and_registration_points(full_run, phantom_dir):
    summary, out = full_run
    truth = json.loads((phantom_dir / "truth" / "truth.json").read_text())
    assert np.linalg.norm(np.subtract(summary["tumor_centroid_mri"], truth["tumor_centroid_mri"])) < 0.5
    assert np.linalg.norm(np.subtract(summary["prostate_center_mri"], truth["prostate_center_mri"])) < 0.5
    pre = load_preop(out)
    P, N = pre.points["prostate"], pre.normals["prostate"]
    assert len(P) > 1000 and P.shape == N.shape
    assert np.allclose(np.linalg.norm(N, axis=1), 1.0, atol=1e-3)
    outward = np.einsum("ij,ij->i", N, P - np.asarray(summary["prostate_center_mri"]))
    assert (outward > 0).mean() > 0.97
    for organ in PHANTOM_ORGANS:
        assert organ in pre.meshes and len(pre.points[organ]) > 50


@pytest.mark.slow  # shares one full 8-organ run (~15 s)
def test_outputs_carry_no_patient_identity(full_run, phantom_dir):
    summary, out = full_run
    ds = pydicom.dcmread(phantom_dir / "case" / "mri" / "rtstruct.dcm", stop_before_pixels=True)
    name, pid = str(ds.PatientName).encode(), str(ds.PatientID).encode()
    for f in out.rglob("*"):
        if f.is_file():
            data = f.read_bytes()
            assert name not in data and pid not in data, f
    assert summary["inputs_sha256"] == preop_inputs_sha256(phantom_dir / "case")
    from ralpmr.scene.glb import read_glb

    gltf, _ = read_glb((out / "scene.glb").read_bytes())
    names = {n.get("name") for n in gltf["nodes"]}
    assert {"prostate", "tumor_1", "nvb_left"} <= names


def test_no_prostate_roi_names_the_rois_present(mri_copy):
    rs = mri_copy / "mri" / "rtstruct.dcm"
    ds = pydicom.dcmread(rs)
    for roi in ds.StructureSetROISequence:
        if roi.ROIName == "Prostate":
            roi.ROIName = "Gland_X"
    ds.save_as(rs)
    with pytest.raises(RalpmrError) as exc:
        run_preop(mri_copy)
    msg = str(exc.value)
    assert "no prostate ROI" in msg and "'Gland_X'" in msg and "'Bladder'" in msg and "\n" not in msg
    assert not (mri_copy / "preop").exists()
    # ... and case.json's roi_map fixes it
    (mri_copy / "case.json").write_text(json.dumps({"roi_map": {"gland_x": "prostate"}}))
    summary = run_preop(mri_copy, organs=["prostate"], write_scene=False)
    assert summary["organs"]["prostate"]["roi_name"] == "Gland_X"


def test_roi_on_one_slice_is_an_error_for_that_roi_only(mri_copy):
    rs = mri_copy / "mri" / "rtstruct.dcm"
    ds = pydicom.dcmread(rs)
    for name in ("Bladder", "Lesion1"):
        number = next(r.ROINumber for r in ds.StructureSetROISequence if r.ROIName == name)
        rc = next(r for r in ds.ROIContourSequence if r.ReferencedROINumber == number)
        rc.ContourSequence = pydicom.sequence.Sequence([rc.ContourSequence[len(rc.ContourSequence) // 2]])
    ds.save_as(rs)
    summary = run_preop(mri_copy, organs=["prostate", "bladder", "tumor_1", "nvb_left"], write_scene=False)
    assert set(summary["organs"]) == {"prostate", "nvb_left"}
    assert "ROI 'Bladder'" in summary["errors"]["bladder"] and "1 slice" in summary["errors"]["bladder"]
    assert "ROI 'Lesion1'" in summary["errors"]["tumor_1"]
    assert len(summary["tumor_centroid_mri"]) == 3  # still located, from its one contour
    saved = json.loads((mri_copy / "preop" / "preop.json").read_text())
    assert saved["errors"] == summary["errors"]


def test_frame_of_reference_mismatch_is_an_error(mri_copy):
    rs = mri_copy / "mri" / "rtstruct.dcm"
    ds = pydicom.dcmread(rs)
    other = pydicom.uid.generate_uid()
    ds.ReferencedFrameOfReferenceSequence[0].FrameOfReferenceUID = other
    for roi in ds.StructureSetROISequence:
        roi.ReferencedFrameOfReferenceUID = other
    ds.save_as(rs)
    with pytest.raises(InputDataError, match="frame of reference"):
        run_preop(mri_copy)


def test_junk_files_are_skipped_with_a_warning_and_reruns_replace_atomically(mri_copy, caplog):
    (mri_copy / "mri" / "DICOMDIR.txt.bak").write_bytes(b"\x00junk")
    (mri_copy / "mri" / "sub").mkdir()
    (mri_copy / "mri" / "sub" / "broken.dcm").write_bytes(b"\x00" * 132)
    with caplog.at_level(logging.WARNING, logger="ralpmr"):
        first = run_preop(mri_copy, organs=["prostate"], write_scene=False)
    assert any("DICOMDIR.txt.bak" in r.getMessage() for r in caplog.records)
    assert any("broken.dcm" in r.getMessage() for r in caplog.records)
    assert run_preop(mri_copy, organs=["prostate"], write_scene=False)["cached"] is True
    (mri_copy / "case.json").write_text(json.dumps({"roi_map": {"Bladder": "ignore"}}))
    marker = mri_copy / "preop" / "models" / "stale.ply"
    marker.write_bytes(b"old")
    second = run_preop(mri_copy, organs=["prostate"], write_scene=False)
    assert "cached" not in second and second["inputs_sha256"] != first["inputs_sha256"]
    assert not marker.exists()  # the folder was replaced as a whole
    leftovers = [p.name for p in mri_copy.iterdir() if p.name.startswith(".")]
    assert leftovers == []
    # a failing rerun leaves the previous outputs untouched
    (mri_copy / "case.json").write_text(json.dumps({"roi_map": {"Prostate": "ignore"}}))
    with pytest.raises(RalpmrError):
        run_preop(mri_copy)
    assert json.loads((mri_copy / "preop" / "preop.json").read_text())["inputs_sha256"] == second["inputs_sha256"]


def test_nifti_label_case(tmp_path):
    label = shared("msd-prostate-00-zonal-label") / "mask_00.nii"
    (tmp_path / "case" / "mri").mkdir(parents=True)
    (tmp_path / "case" / "mri" / "labels.nii").symlink_to(label)
    summary = run_preop(tmp_path / "case", write_scene=False)
    info = summary["organs"]["prostate"]
    assert info["roi_name"] == "1+2" and info["method"] == "hybrid"
    assert info["fit_error_mm"]["mean"] <= 0.30 and info["n_params"] <= 300
    # zones as separate structures through case.json label_map
    (tmp_path / "case" / "case.json").write_text(json.dumps({"label_map": {"1+2": "prostate", "2": "tumor_1"}}))
    summary = run_preop(tmp_path / "case", write_scene=False)
    assert set(summary["organs"]) == {"prostate", "tumor_1"}


def test_cli(phantom_dir, tmp_path, capsys):
    from ralpmr.cli.main import main

    case = open_case(phantom_dir / "case")
    rc = main(["preop", str(case.root), "-o", str(tmp_path / "out"), "--organs", "tumor_1", "--no-scene", "-v"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "prostate" in out and "tumor_1" in out and "bladder" not in out
    assert not (tmp_path / "out" / "scene.glb").exists()
    with pytest.raises(SystemExit) as exc:  # below the pose + ESQ's 42: a usage error, refused before any fit
        main(["preop", str(case.root), "-o", str(tmp_path / "o2"), "--max-params", "10"])
    assert exc.value.code == 2 and "argument --max-params: expected a whole number at least 42" in capsys.readouterr().err


def test_the_max_params_floor_is_the_default_models_pose_and_esq_count():
    # the CLI's one check of --max-params (its run checked it a second time, against this count)
    from ralpmr.cli.preop import MIN_PARAMS
    from ralpmr.shape.esq import ESQLayout
    from ralpmr.shape.hybrid import POSE_PARAMS
    from ralpmr.shape.preop import DEFAULT_HYBRID

    assert MIN_PARAMS == POSE_PARAMS + ESQLayout(DEFAULT_HYBRID["lat_knots"], DEFAULT_HYBRID["lon_knots"]).n_params


def _plane_contours(series, k, implicit, half_extent=40.0, px=0.25):
    """Contours of {implicit < 1} on slice k of an (oblique) series, in LPS mm."""
    from skimage.measure import find_contours

    origin = series.index_to_lps([0, 0, k])
    e1 = series.affine[:3, 0] / np.linalg.norm(series.affine[:3, 0])
    e2 = series.affine[:3, 1] / np.linalg.norm(series.affine[:3, 1])
    centre = series.index_to_lps([series.shape[2] / 2, series.shape[1] / 2, k])
    s0, t0 = (centre - origin) @ e1 - half_extent, (centre - origin) @ e2 - half_extent
    g = np.arange(0, 2 * half_extent, px)
    S, T = np.meshgrid(s0 + g, t0 + g, indexing="ij")
    pts = origin + S[..., None] * e1 + T[..., None] * e2
    f = implicit(pts.reshape(-1, 3)).reshape(S.shape)
    out = []
    for c in find_contours(f, 1.0):
        out.append(origin + (s0 + c[:, 0:1] * px) * e1 + (t0 + c[:, 1:2] * px) * e2)
    return out


def test_real_oblique_prostatex_series_with_a_written_rtstruct(tmp_path):
    """The real tilted PROSTATEx geometry end to end: contours drawn on its oblique slices."""
    from test_rtstruct import write_rtstruct

    from ralpmr.io.dicom import read_series

    src = shared("prostatex-0000-t2w-dicom") / "t2_tse_tra"
    mri = tmp_path / "case" / "mri"
    mri.mkdir(parents=True)
    for f in src.glob("*.dcm"):
        (mri / f.name).symlink_to(f)
    series = read_series(mri, read_pixels=False)
    centre = series.index_to_lps([192, 192, 9])
    axes = np.array([22.0, 16.0, 14.0])

    def gland(p):
        return np.sum(((p - centre) / axes) ** 2, axis=1)

    def bundle(p):  # a 1.5 mm tube along LPS z, crossing the tilted slices obliquely
        return np.sum(((p - centre - [15.0, 10.0, 0.0])[:, :2] / 1.5) ** 2, axis=1) + ((p[:, 2] - centre[2]) / 12.0) ** 8

    rois = {"Prostate": [], "NVB_L": []}
    for k in range(series.shape[0]):
        rois["Prostate"] += _plane_contours(series, k, gland)
        rois["NVB_L"] += _plane_contours(series, k, bundle)
    write_rtstruct(mri / "rs.dcm", series.frame_of_reference_uid, rois)
    summary = run_preop(tmp_path / "case", write_scene=False)
    assert set(summary["organs"]) == {"prostate", "nvb_left"}
    assert summary["organs"]["prostate"]["fit_error_mm"]["mean"] < 0.05
    assert summary["organs"]["nvb_left"]["method"] == "poisson"
    assert summary["organs"]["nvb_left"]["fit_error_mm"]["mean"] < 0.15
    V, F = load_preop(tmp_path / "case" / "preop").meshes["prostate"]
    u = np.random.default_rng(0).normal(size=(20000, 3))
    truth = centre + axes * u / np.linalg.norm(u, axis=1, keepdims=True)
    assert symmetric_surface_distance(V, F, truth)["mean"] < 0.3
    assert np.allclose(summary["prostate_center_mri"], centre, atol=0.1)


def test_series_without_contours_is_a_clear_error(tmp_path):
    (tmp_path / "case").mkdir()
    (tmp_path / "case" / "mri").symlink_to(shared("prostatex-0000-t2w-dicom"))
    with pytest.raises(InputDataError, match="no contours: found 1 image series but no RTSTRUCT"):
        run_preop(tmp_path / "case")


def test_an_organ_asked_for_without_contours_is_refused_before_any_fit(tmp_path):
    """The real dicompyler RTSTRUCT (breast: no seminal vesicles) with --organs prostate,seminal_vesicles.

    Before: exit 0 and only the prostate modelled, the organ asked for dropped in silence.
    """
    rtss = shared("dicom-rtstruct-samples") / "dicompyler-core-breast" / "rtss.dcm"
    (tmp_path / "case" / "mri").mkdir(parents=True)
    (tmp_path / "case" / "mri" / "rtss.dcm").symlink_to(rtss)
    (tmp_path / "case" / "case.json").write_text(json.dumps({"roi_map": {"Tumor Bed": "prostate"}}))
    with pytest.raises(InputDataError, match="seminal_vesicles asked for, but no contours map to it") as err:
        run_preop(tmp_path / "case", organs=["prostate", "seminal_vesicles"], write_scene=False)
    assert "'Tumor Bed'" in str(err.value) and '"roi_map"' in str(err.value)
    assert not (tmp_path / "case" / "preop").exists()


def test_a_roi_map_naming_a_roi_that_is_not_there_says_so(tmp_path):
    """case.json maps 'CTV_Prostate', which the real breast RTSTRUCT lacks.

    Before: "no prostate ROI among the ROIs present …; name one in case.json" — though the user had.
    """
    rtss = shared("dicom-rtstruct-samples") / "dicompyler-core-breast" / "rtss.dcm"
    (tmp_path / "case" / "mri").mkdir(parents=True)
    (tmp_path / "case" / "mri" / "rtss.dcm").symlink_to(rtss)
    (tmp_path / "case" / "case.json").write_text(json.dumps({"roi_map": {"CTV_Prostate": "prostate"}}))
    with pytest.raises(InputDataError, match="maps 'CTV_Prostate' to the prostate, but there is no ROI") as err:
        run_preop(tmp_path / "case", write_scene=False)
    assert "case.json" in str(err.value) and "'Tumor Bed'" in str(err.value)


def test_cli_an_unknown_organ_key_is_a_usage_error(tmp_path, capsys):
    from ralpmr.cli.main import main

    with pytest.raises(SystemExit) as exc:
        main(["preop", str(tmp_path), "--organs", "prostate,seminal_vesicle"])
    assert exc.value.code == 2
    assert "argument --organs: unknown organ 'seminal_vesicle' (known: prostate" in capsys.readouterr().err


@pytest.mark.parametrize("text", ["[1, 2]", "{not json", None])
def test_a_preop_json_that_is_not_an_object_is_not_reused(tmp_path, text):
    from ralpmr.pipeline.preop import cached_summary

    if text is not None:
        (tmp_path / "preop.json").write_text(text)
    assert cached_summary(tmp_path, "digest", {"scene": False}) is None


def test_an_output_folder_of_other_files_is_refused_and_kept(mri_copy, tmp_path, capsys):
    # `ralpmr preop CASE -o DIR` replaced DIR as a whole: the user's own files in it were deleted
    from ralpmr.cli.main import main
    from ralpmr.pipeline.preop import refuse_foreign_output

    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("precious")
    assert main(["preop", str(mri_copy), "-o", str(mine), "--organs", "prostate"]) == 1
    assert capsys.readouterr().err == f"ralpmr preop: error: {mine}: holds files pre-op did not write (notes.txt); not replaced\n"
    assert (mine / "notes.txt").read_text() == "precious" and len(list(mine.iterdir())) == 1
    # a pre-op folder, with what a killed atomic write of one of its files leaves, may be replaced
    earlier = tmp_path / "earlier"
    (earlier / "models").mkdir(parents=True)
    for name in ("preop.json", "scene.glb", ".preop_bundle.npz.k2j3h_x.tmp"):
        (earlier / name).write_bytes(b"")
    refuse_foreign_output(earlier)
    refuse_foreign_output(tmp_path / "absent")
