"""The capture's write stage: every file of a new capture, laid out by :mod:`ralpmr.pipeline.record`.

The encoders (PNG of the overlay, the histogram, the PLY of the points) run side by side in
threads: OpenCV and numpy release the GIL.  The capture becomes visible in one rename when
everything is written (:func:`ralpmr.io.atomic.atomic_directory`), so a kill at any moment
leaves either no capture or a complete one.
"""

from __future__ import annotations

import time
from concurrent.futures import Executor, Future
from pathlib import Path

import numpy as np

from ..case import Case
from ..errors import CaseError
from ..io.atomic import atomic_directory, to_json
from .record import surface_npz, write_new_capture, writing
from .records import Reconstruction, Registration
from .report import report_markdown, served_timings, truth_errors_for

#: tries for a free timestamp id when two captures start in the same millisecond
ID_TRIES = 100


def points_ply(rec: Reconstruction) -> bytes:
    """``points.ply``: the coloured stereo points, left camera mm."""
    from ..io.ply import encode_ply

    return encode_ply(rec.points, colors=rec.colors, comments=["frame left camera (unrectified) mm"])


def reconstruction_json(
    rec: Reconstruction, write_s: float | None = None, extra: dict | None = None, surface_glb: bool = False
) -> bytes:
    """``reconstruction.json``: :meth:`Reconstruction.summary` and the names of its files."""
    summary = rec.summary()
    if write_s is not None:
        summary["timings_s"] = dict(summary["timings_s"], write=round(write_s, 4))
    summary["files"] = {"points": "points.ply", **({"surface": "surface.glb"} if surface_glb else {})}
    summary.update(extra or {})
    return to_json(summary).encode()


def input_files(left_path: Path, right_path: Path, calib) -> dict:
    """The capture's inputs as it keeps them: the pair as given and a copy of the calibration."""
    return {
        "left" + (left_path.suffix.lower() or ".png"): left_path,
        "right" + (right_path.suffix.lower() or ".png"): right_path,
        "calibration.json": to_json(calib.to_dict()).encode(),
    }


def write_reconstruction(
    out_dir, rec: Reconstruction, left_rgb, extra: dict | None = None, *, write_surface: bool = True
) -> dict[str, Path]:
    """``ralpmr reconstruct``'s outputs: ``points.ply``, ``surface.glb`` (textured, unlit), ``reconstruction.json``.

    Each file is written atomically.  ``surface.glb`` holds one top-level node ``camera``
    converting the OpenCV left camera frame (mm) to glTF metres (+Y up) with the textured
    mesh ``stereo_surface`` below it in camera mm.  *extra* is merged into the JSON (e.g.
    the input file names).  *left_rgb* may also be the left image's PNG/JPEG bytes (embedded
    without re-encoding).  ``write_surface=False`` skips ``surface.glb``.
    """
    from ..io.atomic import atomic_write_bytes
    from ..scene.builder import SceneBuilder
    from ..scene.rules import T_CAMERA_TO_GLTF

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t = time.perf_counter()
    paths = {"points": atomic_write_bytes(out / "points.ply", points_ply(rec))}
    if write_surface:
        sb = SceneBuilder({"content": "stereo reconstruction", "frame": "left camera mm under node 'camera'"})
        root = sb.add_node("camera", matrix=T_CAMERA_TO_GLTF)
        if len(rec.faces):
            sb.add_textured_mesh("stereo_surface", rec.points, rec.faces, rec.uv, left_rgb, parent=root)
        sb.write_glb(out / "surface.glb", max_triangles=None)
        paths["surface"] = out / "surface.glb"
    summary = reconstruction_json(rec, time.perf_counter() - t, extra, surface_glb=write_surface)
    paths["json"] = atomic_write_bytes(out / "reconstruction.json", summary)
    return paths


def report_files(display_name: str, reg: Registration, reconstruction: dict, names: set[str]) -> dict[str, bytes]:
    """``registration.json`` and ``report.md`` of a revision whose other files are *names*."""
    report = report_markdown(display_name, reg, reconstruction, files=names | {"registration.json", "report.md"})
    return {"registration.json": to_json(reg.to_json()).encode(), "report.md": report.encode()}


def revision_files(
    display_name: str, reg: Registration, reconstruction: dict, glb: bytes, overlay_png: bytes, histogram: bytes | None
) -> dict[str, bytes]:
    """One revision's files: ``scene.glb``, ``overlay.png``, histogram, ``registration.json``, ``report.md``."""
    files = {"scene.glb": glb, "overlay.png": overlay_png}
    if histogram is not None:
        files["error_histogram.png"] = histogram
    return {**files, **report_files(display_name, reg, reconstruction, set(files))}


def start_encoding(
    pool: Executor, capture_id: str, rec: Reconstruction, residuals: np.ndarray, masked_points=None
) -> dict[str, Future]:
    """Encode the files that don't wait for the scene in *pool*: histogram, ``points.ply``, ``surface.npz``."""
    from .render import histogram_png

    pending: dict[str, Future] = {
        "error_histogram.png": pool.submit(histogram_png, capture_id, residuals),
        "points.ply": pool.submit(points_ply, rec),
    }
    if len(rec.faces):
        pending["surface.npz"] = pool.submit(surface_npz, rec.points, rec.faces, rec.uv, masked_points)
    return pending


def write_stage(
    case: Case,
    inputs: dict,
    rec: Reconstruction,
    reg: Registration,
    glb: bytes,
    pending: dict[str, Future],
    timings: dict,
    t_start: float,
    capture_id: str,
    *,
    explicit_id: bool,
    served: dict | None = None,
) -> tuple[str, Path, Registration]:
    """Write the new capture: ``(capture_id, folder, registration as written)``.

    *pending* are the encoders :func:`start_encoding` started, plus ``overlay.png``.  The
    scene and the overlay are written first; ``timings["write"]`` and ``timings["total"]``
    are taken when every file but ``registration.json`` and ``report.md`` (which hold them)
    is durable.  The capture becomes visible, complete, with the folder's one rename.
    """
    t_write = time.perf_counter()
    encoded = {name: fut.result() for name, fut in pending.items()}
    revision = {"scene.glb": glb, "overlay.png": encoded["overlay.png"]}
    if encoded["error_histogram.png"] is not None:
        revision["error_histogram.png"] = encoded["error_histogram.png"]
    if reg.T_mri_to_camera is not None:
        truth = truth_errors_for(case.root, reg.T_mri_to_camera)
        if truth:
            reg = reg.updated(truth_errors=truth)
    capture = {**inputs, "points.ply": encoded["points.ply"]}
    if "surface.npz" in encoded:
        capture["surface.npz"] = encoded["surface.npz"]
    written: list[Registration] = []

    def last_files() -> dict[str, bytes]:
        timings["write"] = time.perf_counter() - t_write
        timings["total"] = time.perf_counter() - t_start
        done = reg.updated(timings_s={k: round(float(v), 4) for k, v in timings.items()}, capture_id=capture_id)
        if served:
            done = done.updated(served=served_timings(served))
        written.append(done)
        return report_files(case.display_name, done, rec.summary(), set(revision))

    for attempt in range(ID_TRIES):
        final = case.capture_dir(capture_id)
        try:
            with writing(final), atomic_directory(final) as tmp:
                files = {**capture, "reconstruction.json": reconstruction_json(rec)}
                write_new_capture(tmp, files, revision, then=last_files)
            return capture_id, final, written[-1]
        except FileExistsError:
            if explicit_id:
                raise CaseError(
                    f"capture {capture_id} already exists (captures are never overwritten)", path=final
                ) from None
            capture_id = f"{capture_id.split('-')[0]}-{attempt + 2}"
    raise CaseError(f"no free capture id after {ID_TRIES} tries", path=case.capture_dir(capture_id))
