"""``make_phantom``: write a complete phantom case and its exact ground truth.

::

    OUT_DIR/case/mri/MR0001.dcm ...      axial T2-like MR series
    OUT_DIR/case/mri/rtstruct.dcm        RTSTRUCT, CLOSED_PLANAR contours
    OUT_DIR/case/calibration.json        the true stereo calibration
    OUT_DIR/case/case.json               display name
    OUT_DIR/case/calib/left_NN.png, right_NN.png    checkerboard stereo pairs
    OUT_DIR/case/intraop/left.png, right.png        a stereo capture from the RALP view
    OUT_DIR/truth/truth.json             T_mri_to_camera, calibration, centres, board, ...
    OUT_DIR/truth/depth_left.npy         left-camera z per left pixel (float32 mm, NaN = miss)
    OUT_DIR/truth/surfaces/<organ>.npy   dense samples of each true surface (LPS mm)
    OUT_DIR/truth/meshes/<name>.npz      the exact meshes (LPS mm, float64; .ply beside for viewers), tissue bed included
    OUT_DIR/truth/label_left.npy         which surface each left pixel sees (index into truth.json label_left_names)
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from ..errors import RalpmrError
from ..io.atomic import atomic_write_json
from ..io.calibration import save_calibration
from ..io.ply import write_ply
from ..log import get_logger
from ..transforms import R_LPS_TO_CAMERA_PRIOR, make_transform, rotation_from_euler_deg, transform_to_list
from .anatomy import TISSUE, make_anatomy, mesh_centroid
from .board import Board, render_calibration_views
from .camera import make_stereo_calibration, pixel_ray_grid
from .mri import ROI_NAMES, write_mri
from .render import render_stereo
from .shapes import sample_surface
from .texture import TissueTexture

log = get_logger("phantom")

VERSION = 1
N_CALIBRATION_PAIRS = 12
BOARD = Board(cols=9, rows=6, square_mm=5.0)


def _rng(seed: int, stream: int) -> np.random.Generator:
    # Independent streams: changing one part of the phantom does not reshuffle the others.
    return np.random.default_rng([int(seed), 7919, stream])


def view_pose(prostate_center: np.ndarray, seed: int) -> np.ndarray:
    """``T_mri_to_camera``: the RALP view prior turned by a few degrees, prostate 70–90 mm ahead."""
    rng = _rng(seed, 4)
    R = rotation_from_euler_deg(*np.clip(rng.normal(0.0, 3.0, 3), -6.0, 6.0)) @ R_LPS_TO_CAMERA_PRIOR
    in_camera = np.array([rng.uniform(-4, 4), rng.uniform(-4, 4), rng.uniform(70, 90)])
    return make_transform(R, in_camera - R @ prostate_center)


def _write_png(path: Path, rgb: np.ndarray) -> None:
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), np.ascontiguousarray(rgb[..., ::-1])):
        raise RalpmrError("could not write image", path=path)


def _build(stage: Path, seed: int, calibration_pairs: int) -> dict:
    timings = {}
    t0, c0 = time.perf_counter(), time.process_time()

    def lap(name):  # wall and CPU seconds per step
        nonlocal t0, c0
        t, c = time.perf_counter(), time.process_time()
        timings[name] = [round(t - t0, 3), round(c - c0, 3)]
        t0, c0 = t, c

    case, truth = stage / "case", stage / "truth"
    (truth / "surfaces").mkdir(parents=True)
    (truth / "meshes").mkdir(parents=True)
    anatomy = make_anatomy(seed)
    meshes = anatomy.meshes()
    lap("anatomy")

    mri_info = write_mri(case / "mri", anatomy, meshes, seed, _rng(seed, 2))
    lap("mri")

    calib = make_stereo_calibration(_rng(seed, 3))
    save_calibration(case / "calibration.json", calib)
    atomic_write_json(case / "case.json", {"display_name": f"Phantom (seed {seed})"})
    grids = {"left": pixel_ray_grid(calib.left, calib.image_size, border=1),
             "right": pixel_ray_grid(calib.right, calib.image_size, border=1)}
    lap("rays")

    prostate_centroid = mesh_centroid(meshes["prostate"])
    T_mri_to_camera = view_pose(prostate_centroid, seed)
    scene_meshes = dict(meshes)
    scene_meshes[TISSUE] = anatomy.tissue.mesh()
    rng_img = _rng(seed, 5)
    views = render_stereo(scene_meshes, T_mri_to_camera, calib, rng_img, TissueTexture(_rng(seed, 6)), ray_grids=grids)
    _write_png(case / "intraop" / "left.png", views["left"])
    _write_png(case / "intraop" / "right.png", views["right"])
    np.save(truth / "depth_left.npy", views["depth_left"])
    np.save(truth / "label_left.npy", views["label_left"])
    lap("intraop")

    board_poses = []
    if calibration_pairs:
        board_poses, lefts, rights = render_calibration_views(calib, BOARD, calibration_pairs, _rng(seed, 7), grids)
        for i, (l, r) in enumerate(zip(lefts, rights), start=1):
            _write_png(case / "calib" / f"left_{i:02d}.png", l)
            _write_png(case / "calib" / f"right_{i:02d}.png", r)
    lap("calibration views")

    rng_s = _rng(seed, 8)
    surface_counts = {}
    for name, mesh in scene_meshes.items():
        write_ply(truth / "meshes" / f"{name}.ply", mesh.vertices, mesh.faces)  # float32, for viewers
        np.savez(truth / "meshes" / f"{name}.npz", vertices=mesh.vertices, faces=mesh.faces)  # exact float64
        if name == TISSUE:
            continue
        n = int(np.clip(mesh.area() * 8.0, 10000, 80000))
        if name == "prostate":
            n = max(n, 40000)
        np.save(truth / "surfaces" / f"{name}.npy", sample_surface(mesh, n, rng_s))
        surface_counts[name] = n
    lap("surfaces")

    truth_doc = {
        "generator": f"ralpmr phantom v{VERSION}",
        "seed": int(seed),
        "units": "mm",
        "frames": {
            "mri": "DICOM patient LPS (mm)",
            "camera": "left camera, OpenCV (x right, y down, z forward, mm)",
        },
        "T_mri_to_camera": transform_to_list(T_mri_to_camera),
        "calibration": calib.to_dict(),
        "tumor_centroid_mri": mesh_centroid(meshes["tumor_1"]).tolist(),
        "prostate_center_mri": prostate_centroid.tolist(),
        "prostate_center_definition": "volume centroid of the true prostate mesh",
        "board": BOARD.to_dict(),
        "board_poses": [{"image": f"calib/left_{i:02d}.png", "T_board_to_left": transform_to_list(T)}
                        for i, T in enumerate(board_poses, start=1)],
        "roi_names": ROI_NAMES,
        "organ_volumes_ml": {k: round(abs(_volume(m)) / 1000.0, 3) for k, m in meshes.items()},
        "surfaces": surface_counts,
        "z_extent_mri": {k: [float(m.vertices[:, 2].min()), float(m.vertices[:, 2].max())] for k, m in meshes.items()},
        "label_left_names": views["names"],
        "mri": mri_info,
        "intraop": {"image_size": list(calib.image_size),
                    "hit_fraction": float(np.isfinite(views["depth_left"]).mean())},
    }
    atomic_write_json(truth / "truth.json", truth_doc)
    lap("truth")
    truth_doc["timings_s"] = timings
    return truth_doc


def _volume(mesh) -> float:
    a, b, c = (mesh.vertices[mesh.faces[:, i]] for i in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def _nonempty(p: Path) -> bool:
    return p.exists() and (not p.is_dir() or any(p.iterdir()))


def make_phantom(out_dir: str | os.PathLike, seed: int = 0, *, force: bool = False, calibration_pairs: int = N_CALIBRATION_PAIRS) -> dict:
    """Generate the digital phantom: ``out_dir/case`` (a complete case) and ``out_dir/truth``.

    Everything is built in a hidden temporary folder inside *out_dir* and moved into
    place when complete, so a killed run never leaves a half-written case.

    Parameters
    ----------
    out_dir
        Output folder (created if missing; its parent must exist).
    seed
        Everything (anatomy, camera, pose, textures, noise) is a deterministic function of it.
    force
        Replace an existing non-empty ``case/`` or ``truth/``.
    calibration_pairs
        Number of checkerboard stereo pairs (0 skips them).

    Returns
    -------
    dict
        The contents of ``truth.json`` plus ``case_dir``, ``truth_dir`` and ``timings_s``.
    """
    out = Path(out_dir).expanduser()
    if not out.parent.is_dir():
        raise RalpmrError("parent folder does not exist", path=out.parent)
    if out.exists() and not out.is_dir():
        raise RalpmrError("exists and is not a folder", path=out)
    for part in ("case", "truth"):
        if _nonempty(out / part) and not force:
            raise RalpmrError(f"{part}/ already exists and is not empty (use --force to replace it)", path=out)
    try:
        out.mkdir(exist_ok=True)
        stage = Path(tempfile.mkdtemp(prefix=".phantom.partial-", dir=out))
    except OSError as exc:
        raise RalpmrError(f"cannot write here ({exc.strerror or exc})", path=out) from None
    try:
        try:
            doc = _build(stage, int(seed), calibration_pairs)
        except OSError as exc:  # disk full, permissions changed under us, ...
            raise RalpmrError(f"cannot write the phantom ({exc.strerror or exc})", path=out) from None
        for part in ("case", "truth"):
            final = out / part
            if final.exists():
                old = out / f".{part}.old-{os.getpid()}"
                os.replace(final, old)
                os.replace(stage / part, final)
                shutil.rmtree(old, ignore_errors=True)
            else:
                os.replace(stage / part, final)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    log.info("phantom seed %d written to %s (%s)", seed, out, doc["timings_s"])
    doc["case_dir"] = str(out / "case")
    doc["truth_dir"] = str(out / "truth")
    return doc


__all__ = ["make_phantom", "view_pose", "BOARD"]
