"""The capture's write stage: every file of a new capture, laid out by :mod:`ralpmr.pipeline.record`.

The encoders (PNG of the overlay, the histogram, the PLY of the points) run side by side in
threads: OpenCV and numpy release the GIL.  The capture becomes visible in one rename when
everything is written (:func:`ralpmr.io.atomic.atomic_directory`), so a kill at any moment
leaves either no capture or a complete one.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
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


def _capture_files(inputs: dict, rec: Reconstruction, points: bytes, write_s: float) -> dict:
    files: dict = {
        **inputs,
        "points.ply": points,
        "reconstruction.json": reconstruction_json(rec, write_s),
    }
    if len(rec.faces):
        files["surface.npz"] = surface_npz(rec.points, rec.faces, rec.uv)
    return files


def revision_files(
    display_name: str, reg: Registration, reconstruction: dict, glb: bytes, overlay_png: bytes, histogram: bytes | None
) -> dict[str, bytes]:
    """One revision's files: ``scene.glb``, ``overlay.png``, histogram, ``registration.json``, ``report.md``."""
    files = {"scene.glb": glb, "overlay.png": overlay_png}
    if histogram is not None:
        files["error_histogram.png"] = histogram
    files["registration.json"] = to_json(reg.to_json()).encode()
    names = set(files) | {"report.md"}
    files["report.md"] = report_markdown(display_name, reg, reconstruction, files=names).encode()
    return files


def write_stage(
    case: Case,
    inputs: dict,
    rec: Reconstruction,
    reg: Registration,
    residuals: np.ndarray,
    glb: bytes,
    overlay: np.ndarray,
    timings: dict,
    t_start: float,
    capture_id: str,
    *,
    explicit_id: bool,
    served: dict | None = None,
) -> tuple[str, Path, Registration]:
    """Encode and write the new capture; ``(capture_id, folder, registration as written)``.

    ``timings["write"]`` and ``timings["total"]`` are set when the files are encoded; writing
    ``registration.json`` and ``report.md`` follows within milliseconds and is not counted.
    """
    from ..scene.overlay import encode_png
    from .render import histogram_png

    t_write = time.perf_counter()
    with ThreadPoolExecutor(3, thread_name_prefix="capture-write") as pool:
        overlay_f = pool.submit(encode_png, overlay)
        hist_f = pool.submit(histogram_png, capture_id, residuals)
        points = points_ply(rec)
        overlay_png, histogram = overlay_f.result(), hist_f.result()
    timings["write"] = time.perf_counter() - t_write
    timings["total"] = time.perf_counter() - t_start
    reg = reg.updated(timings_s={k: round(float(v), 4) for k, v in timings.items()})
    if reg.T_mri_to_camera is not None:
        truth = truth_errors_for(case.root, reg.T_mri_to_camera)
        if truth:
            reg = reg.updated(truth_errors=truth)
    for attempt in range(ID_TRIES):
        final = case.capture_dir(capture_id)
        reg = reg.updated(capture_id=capture_id)
        if served:
            reg = reg.updated(served=served_timings(served))
        try:
            with writing(final), atomic_directory(final) as tmp:
                capture = _capture_files(inputs, rec, points, timings["write"])
                revision = revision_files(case.display_name, reg, rec.summary(), glb, overlay_png, histogram)
                write_new_capture(tmp, capture, revision)
            return capture_id, final, reg
        except FileExistsError:
            if explicit_id:
                raise CaseError(
                    f"capture {capture_id} already exists (captures are never overwritten)", path=final
                ) from None
            capture_id = f"{capture_id.split('-')[0]}-{attempt + 2}"
    raise CaseError(f"no free capture id after {ID_TRIES} tries", path=case.capture_dir(capture_id))
