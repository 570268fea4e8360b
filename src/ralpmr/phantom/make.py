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
    OUT_DIR/truth/meshes/<name>.npz      the exact meshes (LPS mm, float64; .ply beside), tissue bed included
    OUT_DIR/truth/label_left.npy         which surface each left pixel sees (index into truth.json label_left_names)
    OUT_DIR/truth/labels_left.png        per left pixel: 0 other, 1 organ, 2 instrument, 3 fat (truth.json label_values)

With ``scene="surgical"`` (:mod:`ralpmr.phantom.surgical`) the intra-op views also show
instruments, a fat pad, the deformed gland and haze, and the truth adds::

    OUT_DIR/truth/intraop_surfaces/<name>.npy   the rendered (deformed) surfaces, left camera mm
    truth.json: tumor_centroid_camera (displaced), deformation, surgical
"""

from __future__ import annotations

import contextlib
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
from ..progress import Steps
from ..transforms import (
    R_LPS_TO_CAMERA_PRIOR,
    apply_transform,
    make_transform,
    rotation_from_euler_deg,
    transform_to_list,
)
from .anatomy import TISSUE, make_anatomy, mesh_centroid
from .board import Board, render_calibration_views
from .camera import make_stereo_calibration, pixel_ray_grid
from .mri import ROI_NAMES, write_mri
from .render import render_stereo
from .shapes import sample_surface
from .surgical import LABEL_VALUES, deform_meshes_mri, label_classes, make_surgical_scene
from .texture import TissueTexture

log = get_logger("phantom")

VERSION = 1
SCENES = ("clean", "surgical")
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


def scale_calibration(calib, scale: float):
    """The same stereo camera at *scale* × the resolution (pixel centres kept: ``c' = (c + ½) s − ½``)."""
    from ..io.calibration import CameraIntrinsics, StereoCalibration

    if scale == 1.0:
        return calib

    def cam(c):
        K = c.K.copy()
        K[0, 0] *= scale
        K[1, 1] *= scale
        K[:2, 2] = (K[:2, 2] + 0.5) * scale - 0.5
        return CameraIntrinsics(K, c.dist.copy())

    w, h = calib.image_size
    return StereoCalibration(
        (int(round(w * scale)), int(round(h * scale))),
        cam(calib.left),
        cam(calib.right),
        calib.R,
        calib.T,
        calib.rms_px,
        dict(calib.extras, image_scale=scale),
    )


def _surgical_view(meshes: dict, scene_meshes: dict, T_mri_to_camera, calib, seed: int):
    """The surgical scene on top of the clean one: ``(T_mri_to_camera, render_meshes, haze, surgical_doc)``."""
    prostate_centroid = mesh_centroid(meshes["prostate"])
    # During the dissection the endoscope works closer to the gland than in the overview.
    c_cam = apply_transform(T_mri_to_camera, prostate_centroid)
    T_mri_to_camera = T_mri_to_camera.copy()
    T_mri_to_camera[2, 3] -= c_cam[2] - _rng(seed, 11).uniform(58.0, 70.0)
    surg = make_surgical_scene(meshes["prostate"].transformed(T_mri_to_camera), calib, _rng(seed, 9))
    T_cam_to_mri = np.linalg.inv(T_mri_to_camera)
    render_meshes = deform_meshes_mri(scene_meshes, T_mri_to_camera, surg.deformation)
    render_meshes.update({k: m.transformed(T_cam_to_mri) for k, m in surg.extra_meshes_cam.items()})
    surgical_doc = {
        "deformation": surg.deformation.to_dict(),
        **surg.description,
        "tumor_centroid_camera": mesh_centroid(render_meshes["tumor_1"].transformed(T_mri_to_camera)).tolist(),
        "prostate_center_camera": mesh_centroid(render_meshes["prostate"].transformed(T_mri_to_camera)).tolist(),
    }
    return T_mri_to_camera, render_meshes, surg.haze, surgical_doc


def _write_intraop(
    case: Path,
    truth: Path,
    views: dict,
    meshes: dict,
    render_meshes: dict,
    T_mri_to_camera,
    seed: int,
    surgical_doc: dict | None,
) -> None:
    """The stereo pair, the depth and label truth, and (surgical scenes) the deformed surfaces."""
    _write_png(case / "intraop" / "left.png", views["left"])
    _write_png(case / "intraop" / "right.png", views["right"])
    np.save(truth / "depth_left.npy", views["depth_left"])
    np.save(truth / "label_left.npy", views["label_left"])
    classes = label_classes(views["label_left"], views["names"], set(meshes))
    _write_png(truth / "labels_left.png", np.repeat(classes[..., None], 3, axis=2))
    if surgical_doc is None:
        return
    (truth / "intraop_surfaces").mkdir()
    rng_i = _rng(seed, 10)
    for name, mesh in render_meshes.items():
        if name == TISSUE:
            continue
        cam_mesh = mesh.transformed(T_mri_to_camera)
        n = int(np.clip(cam_mesh.area() * 4.0, 2000, 40000))
        np.save(truth / "intraop_surfaces" / f"{name}.npy", sample_surface(cam_mesh, n, rng_i).astype(np.float32))
    surgical_doc["label_fractions"] = {k: float(np.mean(classes == v)) for k, v in LABEL_VALUES.items()}


def _write_truth_surfaces(truth: Path, scene_meshes: dict, seed: int) -> dict:
    """The true meshes (PLY for viewers, exact npz) and dense surface samples; returns the sample counts."""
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
    return surface_counts


def _truth_doc(
    seed: int,
    meshes: dict,
    T_mri_to_camera,
    calib,
    board_poses,
    surface_counts: dict,
    views: dict,
    scene: str,
    image_scale: float,
    mri_info: dict,
    surgical_doc: dict | None,
) -> dict:
    doc = {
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
        "prostate_center_mri": mesh_centroid(meshes["prostate"]).tolist(),
        "prostate_center_definition": "volume centroid of the true prostate mesh",
        "board": BOARD.to_dict(),
        "board_poses": [
            {"image": f"calib/left_{i:02d}.png", "T_board_to_left": transform_to_list(T)}
            for i, T in enumerate(board_poses, start=1)
        ],
        "roi_names": ROI_NAMES,
        "organ_volumes_ml": {k: round(abs(_volume(m)) / 1000.0, 3) for k, m in meshes.items()},
        "surfaces": surface_counts,
        "z_extent_mri": {k: [float(m.vertices[:, 2].min()), float(m.vertices[:, 2].max())] for k, m in meshes.items()},
        "label_left_names": views["names"],
        "label_values": LABEL_VALUES,
        "scene": scene,
        "image_scale": image_scale,
        "mri": mri_info,
        "intraop": {
            "image_size": list(calib.image_size),
            "hit_fraction": float(np.isfinite(views["depth_left"]).mean()),
        },
    }
    if surgical_doc is not None:
        doc["surgical"] = surgical_doc
        doc["tumor_centroid_camera"] = surgical_doc["tumor_centroid_camera"]
        doc["deformation"] = surgical_doc["deformation"]
    return doc


def timings_line(timings: dict[str, list[float]]) -> str:
    """``_Laps.timings`` for a person: ``13.9 s CPU, 26.8 s wall: mri 2.2, rays 2.1, ... s CPU``."""
    wall = sum(w for w, _ in timings.values())
    cpu = sum(c for _, c in timings.values())
    steps = ", ".join(f"{name} {c:.1f}" for name, (_, c) in timings.items())
    return f"{cpu:.1f} s CPU, {wall:.1f} s wall: {steps} s CPU"


#: The build steps in order, as ``_Laps`` names them (the progress bar's steps).
BUILD_STEPS = ["anatomy", "mri", "rays", "intraop", "calibration views", "surfaces", "truth"]


class _Laps:
    """Wall and CPU seconds per build step, and the step on a progress bar (a terminal only: ``ralpmr.progress``)."""

    def __init__(self, steps=None) -> None:
        self.timings: dict[str, list[float]] = {}
        self.steps = steps
        self.t0, self.c0 = time.perf_counter(), time.process_time()

    def __call__(self, name: str) -> None:
        t, c = time.perf_counter(), time.process_time()
        self.timings[name] = [round(t - self.t0, 3), round(c - self.c0, 3)]
        self.t0, self.c0 = t, c
        if self.steps is not None:
            self.steps.next(name)


def _build(
    stage: Path, seed: int, calibration_pairs: int, scene: str = "clean", image_scale: float = 1.0, steps=None
) -> dict:
    lap = _Laps(steps)
    case, truth = stage / "case", stage / "truth"
    (truth / "surfaces").mkdir(parents=True)
    (truth / "meshes").mkdir(parents=True)
    anatomy = make_anatomy(seed)
    meshes = anatomy.meshes()
    lap("anatomy")

    mri_info = write_mri(case / "mri", anatomy, meshes, seed, _rng(seed, 2))
    lap("mri")

    calib = scale_calibration(make_stereo_calibration(_rng(seed, 3)), image_scale)
    save_calibration(case / "calibration.json", calib)
    atomic_write_json(case / "case.json", {"display_name": f"Phantom (seed {seed})"})
    grids = {
        "left": pixel_ray_grid(calib.left, calib.image_size, border=1),
        "right": pixel_ray_grid(calib.right, calib.image_size, border=1),
    }
    lap("rays")

    T_mri_to_camera = view_pose(mesh_centroid(meshes["prostate"]), seed)
    scene_meshes = dict(meshes)
    scene_meshes[TISSUE] = anatomy.tissue.mesh()
    surgical_doc = None
    render_meshes, haze = scene_meshes, 0.0
    if scene == "surgical":
        T_mri_to_camera, render_meshes, haze, surgical_doc = _surgical_view(
            meshes, scene_meshes, T_mri_to_camera, calib, seed
        )
    rng_img = _rng(seed, 5)
    views = render_stereo(
        render_meshes, T_mri_to_camera, calib, rng_img, TissueTexture(_rng(seed, 6)), ray_grids=grids, haze=haze
    )
    _write_intraop(case, truth, views, meshes, render_meshes, T_mri_to_camera, seed, surgical_doc)
    lap("intraop")

    board_poses: list = []
    if calibration_pairs:
        board_poses, lefts, rights = render_calibration_views(calib, BOARD, calibration_pairs, _rng(seed, 7), grids)
        for i, (left_img, right_img) in enumerate(zip(lefts, rights), start=1):
            _write_png(case / "calib" / f"left_{i:02d}.png", left_img)
            _write_png(case / "calib" / f"right_{i:02d}.png", right_img)
    lap("calibration views")

    surface_counts = _write_truth_surfaces(truth, scene_meshes, seed)
    lap("surfaces")

    truth_doc = _truth_doc(
        seed,
        meshes,
        T_mri_to_camera,
        calib,
        board_poses,
        surface_counts,
        views,
        scene,
        image_scale,
        mri_info,
        surgical_doc,
    )
    atomic_write_json(truth / "truth.json", truth_doc)
    lap("truth")
    truth_doc["timings_s"] = lap.timings
    return truth_doc


def _volume(mesh) -> float:
    a, b, c = (mesh.vertices[mesh.faces[:, i]] for i in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def _nonempty(p: Path) -> bool:
    return p.exists() and (not p.is_dir() or any(p.iterdir()))


def _os_reason(exc: BaseException) -> str:
    """The operating system's reason for a failed write (pydicom re-raises it with its own traceback as text)."""
    seen: BaseException | None = exc
    while seen is not None:
        if isinstance(seen, OSError) and seen.strerror:
            return seen.strerror
        seen = seen.__cause__ or seen.__context__
    return str(exc).splitlines()[0] if str(exc) else type(exc).__name__


def make_phantom(
    out_dir: str | os.PathLike,
    seed: int = 0,
    *,
    force: bool = False,
    calibration_pairs: int = N_CALIBRATION_PAIRS,
    scene: str = "clean",
    image_scale: float = 1.0,
) -> dict:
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
    scene
        ``"clean"`` (the gland in its tissue bed) or ``"surgical"`` (instruments, fat pad,
        deformation and haze on top of the same case; :mod:`ralpmr.phantom.surgical`).
    image_scale
        Resolution of the endoscope images relative to 1280 × 1024 (e.g. 0.5 for fast tests);
        the camera keeps its field of view.

    Returns
    -------
    dict
        The contents of ``truth.json`` plus ``case_dir``, ``truth_dir`` and ``timings_s``.
    """
    out = Path(out_dir).expanduser()
    if scene not in SCENES:
        raise RalpmrError(f"unknown scene {scene!r} (choose from {', '.join(SCENES)})")
    if not (0.2 <= float(image_scale) <= 1.0):
        raise RalpmrError(f"image scale must be between 0.2 and 1, got {image_scale}")
    if not out.parent.is_dir():
        raise RalpmrError("parent folder does not exist", path=out.parent)
    if out.exists() and not out.is_dir():
        raise RalpmrError("exists and is not a folder", path=out)
    for part in ("case", "truth"):
        if _nonempty(out / part) and not force:
            raise RalpmrError(f"{part}/ already exists and is not empty (use --force to replace it)", path=out)
    made_out = not out.exists()
    try:
        out.mkdir(exist_ok=True)
        stage = Path(tempfile.mkdtemp(prefix=".phantom.partial-", dir=out))
    except OSError as exc:
        raise RalpmrError(f"cannot write here ({exc.strerror or exc})", path=out) from None
    try:
        try:
            with Steps(BUILD_STEPS, desc="phantom") as steps:  # 15-30 s: a bar in a terminal
                doc = _build(stage, int(seed), calibration_pairs, scene, float(image_scale), steps)
        except OSError as exc:  # disk full, permissions changed under us, ...
            shutil.rmtree(stage, ignore_errors=True)
            if made_out:
                with contextlib.suppress(OSError):
                    out.rmdir()  # nothing is left that looks like a phantom
            raise RalpmrError(f"cannot write the phantom ({_os_reason(exc)}); nothing was saved", path=out) from None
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
    log.info("phantom seed %d written to %s (%s)", seed, out, timings_line(doc["timings_s"]))
    doc["case_dir"] = str(out / "case")
    doc["truth_dir"] = str(out / "truth")
    return doc


__all__ = ["make_phantom", "view_pose", "scale_calibration", "BOARD", "SCENES"]
