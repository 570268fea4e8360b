"""The digital phantom, checked with independent code (pydicom, OpenCV, numpy) against its truth."""

from __future__ import annotations

import json

import numpy as np
import pytest

ORGANS = ["prostate", "bladder", "seminal_vesicles", "rectum", "urethra", "nvb_left", "nvb_right", "tumor_1"]
ROI_NAMES = {"Prostate", "Bladder", "Rectum", "SeminalVesicles", "Urethra", "NVB_L", "NVB_R", "Lesion1"}
MR_IMAGE_STORAGE = "1.2.840.10008.5.1.4.1.1.4"


@pytest.fixture(scope="module")
def truth(phantom_dir) -> dict:
    return json.loads((phantom_dir / "truth" / "truth.json").read_text())


@pytest.fixture(scope="module")
def series(phantom_dir):
    """The MR slices (sorted inferior → superior) and the RTSTRUCT, read with pydicom."""
    import pydicom

    slices, rt = [], None
    for f in sorted((phantom_dir / "case" / "mri").rglob("*.dcm")):
        ds = pydicom.dcmread(f)
        if ds.Modality == "RTSTRUCT":
            rt = ds
        else:
            slices.append(ds)
    slices.sort(key=lambda d: float(d.ImagePositionPatient[2]))
    return slices, rt


def _calib(truth):
    from ralpmr.io.calibration import StereoCalibration

    return StereoCalibration.from_dict(truth["calibration"])


def _mesh(phantom_dir, name):
    d = np.load(phantom_dir / "truth" / "meshes" / f"{name}.npz")
    return d["vertices"], d["faces"]


# --- layout -------------------------------------------------------------------------------


def test_layout_follows_the_contract(phantom_dir, truth):
    import cv2

    from ralpmr.case import open_case
    from ralpmr.io.calibration import load_calibration

    case = open_case(phantom_dir / "case", need=("mri", "calibration"))
    cal = load_calibration(case.calibration_path)
    assert cal.image_size == (1280, 1024)
    np.testing.assert_allclose(cal.T, truth["calibration"]["T"])
    for key in ("T_mri_to_camera", "calibration", "tumor_centroid_mri", "prostate_center_mri", "board"):
        assert key in truth
    T = np.asarray(truth["T_mri_to_camera"])
    assert T.shape == (4, 4) and np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3))
    cols, rows = truth["board"]["inner_corners"]
    assert cols * rows >= 40 and truth["board"]["square_mm"] > 0
    for side in ("left", "right"):
        img = cv2.imread(str(phantom_dir / "case" / "intraop" / f"{side}.png"), cv2.IMREAD_UNCHANGED)
        assert img.shape == (1024, 1280, 3) and img.dtype == np.uint8
        assert 40 < img.mean() < 220 and img.std() > 15
    lefts = sorted((phantom_dir / "case" / "calib").glob("left_*.png"))
    rights = sorted((phantom_dir / "case" / "calib").glob("right_*.png"))
    assert len(lefts) == len(rights) >= 10
    assert [p.name[5:] for p in lefts] == [p.name[6:] for p in rights]
    depth = np.load(phantom_dir / "truth" / "depth_left.npy")
    assert depth.shape == (1024, 1280) and depth.dtype == np.float32
    assert np.isfinite(depth).mean() > 0.9 and 40 < np.nanmin(depth) and np.nanmax(depth) < 200
    for organ in ORGANS:
        pts = np.load(phantom_dir / "truth" / "surfaces" / f"{organ}.npy")
        assert pts.ndim == 2 and pts.shape[1] == 3 and len(pts) >= 5000
    assert len(np.load(phantom_dir / "truth" / "surfaces" / "prostate.npy")) >= 20000


def test_prostate_center_is_in_front_of_the_camera(truth):
    from ralpmr.transforms import R_LPS_TO_CAMERA_PRIOR, apply_transform, rotation_angle_deg

    T = np.asarray(truth["T_mri_to_camera"])
    c = apply_transform(T, np.asarray(truth["prostate_center_mri"]))
    assert 70 <= c[2] <= 90 and np.hypot(c[0], c[1]) < 8
    assert rotation_angle_deg(T[:3, :3], R_LPS_TO_CAMERA_PRIOR) < 12


# --- DICOM ------------------------------------------------------------------------------------


def test_mr_series_reads_back(series, truth):
    slices, rt = series
    assert len(slices) >= 20 and rt is not None
    z = np.array([float(d.ImagePositionPatient[2]) for d in slices])
    np.testing.assert_allclose(np.diff(z), 3.0, atol=1e-6)
    uids = {d.SOPInstanceUID for d in slices}
    assert len(uids) == len(slices)
    for d in slices:
        assert d.SOPClassUID == MR_IMAGE_STORAGE and d.file_meta.MediaStorageSOPClassUID == MR_IMAGE_STORAGE
        assert d.Modality == "MR"
        assert [float(v) for v in d.ImageOrientationPatient] == [1, 0, 0, 0, 1, 0]
        assert [float(v) for v in d.PixelSpacing] == [0.5, 0.5] and float(d.SliceThickness) == 3.0
        assert d.FrameOfReferenceUID == slices[0].FrameOfReferenceUID
        assert d.SeriesInstanceUID == slices[0].SeriesInstanceUID
        assert str(d.PatientName) == "PHANTOM^SEED3" and d.PatientID == "PHANTOM-SEED3"
        assert d.pixel_array.shape == (d.Rows, d.Columns)
    # The series covers every organ.
    assert set(truth["z_extent_mri"]) == set(ORGANS)
    for organ, (zmin, zmax) in truth["z_extent_mri"].items():
        assert z.min() - 1.5 <= zmin and zmax <= z.max() + 1.5, organ


def _voxel_of(slices, p):
    """(slice, row, col) of the voxel whose centre is nearest LPS point *p*, from IPP/IOP/PixelSpacing."""
    z = np.array([float(d.ImagePositionPatient[2]) for d in slices])
    k = int(np.argmin(np.abs(z - p[2])))
    d = slices[k]
    ipp = np.array([float(v) for v in d.ImagePositionPatient])
    iop = np.array([float(v) for v in d.ImageOrientationPatient])
    row_dir, col_dir = iop[:3], iop[3:]
    dr, dc = (float(v) for v in d.PixelSpacing)  # between rows, between columns
    rel = np.asarray(p, float) - ipp
    col = int(round(rel @ row_dir / dc))
    row = int(round(rel @ col_dir / dr))
    centre = ipp + col * dc * row_dir + row * dr * col_dir
    return k, row, col, centre


def test_dicom_geometry_round_trips(series, truth, phantom_dir):
    slices, _ = series
    # A voxel's centre from IPP/IOP/PixelSpacing lands on the point we aimed at (within half a voxel).
    for p in (np.asarray(truth["tumor_centroid_mri"]), np.asarray(truth["prostate_center_mri"])):
        k, row, col, centre = _voxel_of(slices, p)
        assert np.all(np.abs(centre[:2] - p[:2]) <= 0.25 + 1e-9) and abs(centre[2] - p[2]) <= 1.5 + 1e-9
    # ... and the image has the right tissue there: the tumour is dark (T2) in a brighter gland,
    # urine in the bladder bright, air in the rectum black.
    tk, tr, tc, _ = _voxel_of(slices, np.asarray(truth["tumor_centroid_mri"]))
    tumour = float(np.median(slices[tk].pixel_array[tr - 2 : tr + 3, tc - 2 : tc + 3]))
    bladder_c = np.load(phantom_dir / "truth" / "surfaces" / "bladder.npy").mean(0)
    bk, br, bc, _ = _voxel_of(slices, bladder_c)
    urine = float(np.median(slices[bk].pixel_array[br - 3 : br + 4, bc - 3 : bc + 4]))
    assert urine > 900 and tumour < 420 and urine > 2.5 * tumour


def test_rtstruct_references_the_series(series):
    slices, rt = series
    by_uid = {d.SOPInstanceUID: d for d in slices}
    assert rt.Modality == "RTSTRUCT" and rt.SOPClassUID == "1.2.840.10008.5.1.4.1.1.481.3"
    frame = slices[0].FrameOfReferenceUID
    ref = rt.ReferencedFrameOfReferenceSequence[0]
    assert ref.FrameOfReferenceUID == frame
    referenced = ref.RTReferencedStudySequence[0].RTReferencedSeriesSequence[0]
    assert referenced.SeriesInstanceUID == slices[0].SeriesInstanceUID
    assert {it.ReferencedSOPInstanceUID for it in referenced.ContourImageSequence} == set(by_uid)
    names = {r.ROINumber: r.ROIName for r in rt.StructureSetROISequence}
    assert set(names.values()) == ROI_NAMES
    assert all(r.ReferencedFrameOfReferenceUID == frame for r in rt.StructureSetROISequence)
    for rc in rt.ROIContourSequence:
        assert rc.ReferencedROINumber in names and len(rc.ContourSequence) >= 2
        for c in rc.ContourSequence:
            assert c.ContourGeometricType == "CLOSED_PLANAR"
            pts = np.asarray(c.ContourData, float).reshape(-1, 3)
            assert len(pts) == int(c.NumberOfContourPoints) >= 3
            img = by_uid[c.ContourImageSequence[0].ReferencedSOPInstanceUID]
            assert np.all(np.abs(pts[:, 2] - float(img.ImagePositionPatient[2])) < 1e-3)  # on its slice's plane


def test_contours_lie_on_the_true_surfaces(series, phantom_dir):
    import open3d as o3d

    _, rt = series
    organ_of = {"Prostate": "prostate", "Bladder": "bladder", "Rectum": "rectum", "SeminalVesicles": "seminal_vesicles",
                "Urethra": "urethra", "NVB_L": "nvb_left", "NVB_R": "nvb_right", "Lesion1": "tumor_1"}
    names = {r.ROINumber: r.ROIName for r in rt.StructureSetROISequence}
    for rc in rt.ROIContourSequence:
        organ = organ_of[names[rc.ReferencedROINumber]]
        pts = np.concatenate([np.asarray(c.ContourData, float).reshape(-1, 3) for c in rc.ContourSequence])
        V, F = _mesh(phantom_dir, organ)
        scene = o3d.t.geometry.RaycastingScene()
        centre = V.mean(0)  # float32 inside open3d: work relative to the organ for full precision
        scene.add_triangles(o3d.core.Tensor((V - centre).astype(np.float32)), o3d.core.Tensor(F.astype(np.uint32)))
        dist = scene.compute_distance(o3d.core.Tensor((pts - centre).astype(np.float32))).numpy()
        assert dist.max() < 0.01, organ  # ContourData keeps 4 decimals; the points are on mesh edges
        # The published surface samples are of the same surface.
        samples = np.load(phantom_dir / "truth" / "surfaces" / f"{organ}.npy")
        sd = scene.compute_distance(o3d.core.Tensor((samples[:3000] - centre).astype(np.float32))).numpy()
        assert sd.max() < 1e-3, organ


# --- intra-op stereo capture ---------------------------------------------------------------------


def _moller_trumbore_first_hit(origin, d, tri):
    """Smallest t > 0 where the ray hits any triangle of *tri* (n, 3, 3); inf if none."""
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    pv = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, pv)
    ok = np.abs(det) > 1e-14
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    tv = origin - tri[:, 0]
    u = np.einsum("ij,ij->i", tv, pv) * inv
    qv = np.cross(tv, e1)
    v = (qv @ d) * inv
    t = np.einsum("ij,ij->i", e2, qv) * inv
    hit = ok & (u >= -1e-9) & (v >= -1e-9) & (u + v <= 1 + 1e-9) & (t > 0)
    return float(t[hit].min()) if hit.any() else np.inf


def test_true_depth_agrees_with_an_independent_ray_cast(phantom_dir, truth):
    import cv2

    from ralpmr.transforms import apply_transform

    cal = _calib(truth)
    T = np.asarray(truth["T_mri_to_camera"])
    depth = np.load(phantom_dir / "truth" / "depth_left.npy")
    tris = []
    for f in sorted((phantom_dir / "truth" / "meshes").glob("*.npz")):
        V, F = _mesh(phantom_dir, f.stem)
        tris.append(apply_transform(T, V)[F])
    tri = np.concatenate(tris)
    straddling = tri[np.any(tri[..., 2] <= 1e-6, axis=1) & np.any(tri[..., 2] > 1e-6, axis=1)]
    tri = tri[np.all(tri[..., 2] > 1e-6, axis=1)]
    # Broad phase: a ray (x, y, 1) can only hit a triangle whose projected bounding box holds (x, y).
    proj = tri[..., :2] / tri[..., 2:3]
    lo, hi = proj.min(1), proj.max(1)
    from scipy.spatial import cKDTree

    tree = cKDTree(0.5 * (lo + hi))
    reach = float(np.linalg.norm(hi - lo, axis=1).max() / 2)
    rng = np.random.default_rng(0)
    uv = np.column_stack([rng.integers(0, 1280, 150), rng.integers(0, 1024, 150)]).astype(float)
    uv = np.vstack([uv, [[0, 0], [1279, 1023], [640, 512]]])
    xy = cv2.undistortPoints(uv.reshape(-1, 1, 2), cal.left.K, cal.left.dist,
                             criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-15)).reshape(-1, 2)
    errs = []
    for (u, v), (x, y) in zip(uv.astype(int), xy):
        d = np.array([x, y, 1.0]) / np.linalg.norm([x, y, 1.0])
        cand = np.asarray(tree.query_ball_point([x, y], reach), dtype=int)
        cand = cand[np.all((lo[cand] <= [x, y]) & ([x, y] <= hi[cand]), axis=1)]
        t = _moller_trumbore_first_hit(np.zeros(3), d, np.concatenate([tri[cand], straddling]))
        z_indep = t * d[2]
        z_truth = float(depth[v, u])
        if not np.isfinite(z_indep):
            assert np.isnan(z_truth)
            continue
        errs.append(abs(z_truth - z_indep))
    assert len(errs) > 140
    assert max(errs) < 1e-3  # mm


def test_view_prior_apex_up_bladder_down(phantom_dir, truth):
    from ralpmr.phantom.camera import project
    from ralpmr.transforms import apply_transform

    cal = _calib(truth)
    T = np.asarray(truth["T_mri_to_camera"])
    pro = np.load(phantom_dir / "truth" / "surfaces" / "prostate.npy")
    bla = np.load(phantom_dir / "truth" / "surfaces" / "bladder.npy")
    v_pro = project(apply_transform(T, pro), cal.left)[:, 1]
    v_bla = project(apply_transform(T, bla), cal.left)[:, 1]
    apex = pro[:, 2] < np.percentile(pro[:, 2], 5)  # most inferior points
    base = pro[:, 2] > np.percentile(pro[:, 2], 95)
    assert v_pro[apex].mean() < v_pro[base].mean() < v_bla.mean()  # image v grows downward
    label = np.load(phantom_dir / "truth" / "label_left.npy")
    names = truth["label_left_names"]
    assert (label == names.index("prostate")).mean() > 0.08  # the gland fills a good part of the view
    assert (label == names.index("bladder")).mean() > 0.02


def test_left_and_right_views_show_the_same_texture(phantom_dir, truth):
    """Patches around true correspondences (left depth → right projection) match: solid texture, right geometry."""
    import cv2

    from ralpmr.phantom.camera import project, undistort_pixels

    cal = _calib(truth)
    L = cv2.cvtColor(cv2.imread(str(phantom_dir / "case" / "intraop" / "left.png")), cv2.COLOR_BGR2GRAY).astype(float)
    R = cv2.cvtColor(cv2.imread(str(phantom_dir / "case" / "intraop" / "right.png")), cv2.COLOR_BGR2GRAY).astype(float)
    depth = np.load(phantom_dir / "truth" / "depth_left.npy")
    rng = np.random.default_rng(1)
    r = 7
    good, tried = 0, 0
    while tried < 60:
        u, v = int(rng.integers(100, 1180)), int(rng.integers(100, 924))
        z = depth[v, u]
        if not np.isfinite(z) or np.nanstd(depth[v - r : v + r + 1, u - r : u + r + 1]) > 0.5:
            continue  # skip occlusion boundaries
        tried += 1
        xy = undistort_pixels(np.array([[u, v]], float), cal.left)[0]
        X = np.array([xy[0] * z, xy[1] * z, z])
        ur, vr = project((cal.R @ X + cal.T)[None], cal.right)[0]
        ur, vr = int(round(ur)), int(round(vr))
        a = L[v - r : v + r + 1, u - r : u + r + 1]
        b = R[vr - r : vr + r + 1, ur - r : ur + r + 1]
        if b.shape != a.shape:
            continue
        ncc = ((a - a.mean()) * (b - b.mean())).sum() / (a.std() * b.std() * a.size + 1e-9)
        good += ncc > 0.7
    assert good >= 0.8 * tried


# --- calibration views ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def board_corners(phantom_dir, truth):
    import cv2

    cols, rows = truth["board"]["inner_corners"]
    flags = cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_EXHAUSTIVE
    out = []
    for lp in sorted((phantom_dir / "case" / "calib").glob("left_*.png")):
        rp = lp.with_name("right_" + lp.name[5:])
        okl, cl = cv2.findChessboardCornersSB(cv2.imread(str(lp), cv2.IMREAD_GRAYSCALE), (cols, rows), flags=flags)
        okr, cr = cv2.findChessboardCornersSB(cv2.imread(str(rp), cv2.IMREAD_GRAYSCALE), (cols, rows), flags=flags)
        out.append((okl and okr, cl, cr))
    return out


def test_opencv_calibration_recovers_the_truth(truth, board_corners):
    import cv2

    cols, rows = truth["board"]["inner_corners"]
    s = truth["board"]["square_mm"]
    obj = np.zeros((cols * rows, 3), np.float32)
    obj[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * s
    found = [(cl, cr) for ok, cl, cr in board_corners if ok]
    assert len(found) == len(board_corners) >= 10  # every board is found in both views
    ops = [obj] * len(found)
    lps, rps = [f[0] for f in found], [f[1] for f in found]
    size = tuple(truth["calibration"]["image_size"])
    _, Kl, dl, _, _ = cv2.calibrateCamera(ops, lps, size, None, None, flags=cv2.CALIB_FIX_K3)
    _, Kr, dr, _, _ = cv2.calibrateCamera(ops, rps, size, None, None, flags=cv2.CALIB_FIX_K3)
    rms, Kl, dl, Kr, dr, R, T, _, _ = cv2.stereoCalibrate(
        ops, lps, rps, Kl, dl, Kr, dr, size, flags=cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_K3
    )
    true = _calib(truth)
    assert rms < 0.3
    for K, Kt in ((Kl, true.left.K), (Kr, true.right.K)):
        assert abs(K[0, 0] / Kt[0, 0] - 1) < 0.005 and abs(K[1, 1] / Kt[1, 1] - 1) < 0.005
    assert np.linalg.norm(T.ravel() - true.T) < 0.1  # mm
    assert abs(dl.ravel()[0] - true.left.dist[0]) < 0.01


def test_board_corners_are_rendered_where_the_truth_projects_them(phantom_dir, truth):
    """Sub-pixel corners started at the true projections don't drift: the rendering is unbiased."""
    import cv2

    from ralpmr.phantom.camera import project

    cal = _calib(truth)
    cols, rows = truth["board"]["inner_corners"]
    obj = np.zeros((cols * rows, 3))
    obj[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * truth["board"]["square_mm"]
    offsets = []
    for i, pose in enumerate(truth["board_poses"][:4], start=1):
        Tb = np.asarray(pose["T_board_to_left"])
        X = obj @ Tb[:3, :3].T + Tb[:3, 3]
        for side, pts in (("left", project(X, cal.left)), ("right", project(X @ cal.R.T + cal.T, cal.right))):
            g = cv2.imread(str(phantom_dir / "case" / "calib" / f"{side}_{i:02d}.png"), cv2.IMREAD_GRAYSCALE)
            start = pts.astype(np.float32).reshape(-1, 1, 2).copy()
            crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
            found = cv2.cornerSubPix(g.astype(np.float32), start, (5, 5), (-1, -1), crit).reshape(-1, 2)
            offsets.append(found - pts)
    off = np.concatenate(offsets)
    assert np.abs(off.mean(0)).max() < 0.02  # px: no bias
    assert np.sqrt((off**2).sum(1).mean()) < 0.15


def test_the_timings_line_is_for_a_person():
    # `ralpmr phantom -v` logged the raw dict: ({'anatomy': [1.13, 0.569], 'mri': [4.402, 2.217], ...})
    from ralpmr.phantom.make import timings_line

    line = timings_line({"anatomy": [1.13, 0.569], "mri": [4.402, 2.217], "truth": [0.057, 0.032]})
    assert line == "2.8 s CPU, 5.6 s wall: anatomy 0.6, mri 2.2, truth 0.0 s CPU"


def test_the_build_steps_drive_a_progress_bar_in_a_terminal(capsys, monkeypatch):
    # `ralpmr phantom` ran 15-30 s with nothing on the terminal; its build steps now move a bar (only on a tty)
    import inspect
    import re

    from ralpmr import progress
    from ralpmr.phantom import make
    from ralpmr.phantom.make import BUILD_STEPS, _Laps

    # the bar's steps are the ones the build laps, in order
    assert re.findall(r'lap\("([^"]+)"\)', inspect.getsource(make._build)) == BUILD_STEPS
    progress.set_enabled(True)  # as when stderr is a terminal
    monkeypatch.setattr(progress, "SHOW_AFTER_S", 0.0)  # these laps take no time: show the bar at once
    try:
        with progress.Steps(BUILD_STEPS, desc="phantom") as steps:
            lap = _Laps(steps)
            for name in BUILD_STEPS:
                lap(name)
    finally:
        progress.set_enabled(None)
    err = capsys.readouterr().err
    assert "phantom:" in err and f"/{len(BUILD_STEPS)} [" in err  # (laps this quick are not redrawn each)
    assert list(lap.timings) == BUILD_STEPS
