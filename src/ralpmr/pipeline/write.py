"""The write stage: every file of a new capture (laid out by :mod:`ralpmr.pipeline.record`) and of ``reconstruct``."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from concurrent.futures import Executor, Future, wait
from pathlib import Path

from ..case import Case
from ..errors import CaseError
from ..io.atomic import atomic_directory, remove_abandoned_partials, to_json
from .record import first_revision, write_files, write_new_capture, writing
from .records import Reconstruction, Registration
from .report import report_markdown, served_timings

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


#: what ``ralpmr reconstruct`` writes into its folder
RECONSTRUCTION_FILES = ("points.ply", "surface.glb", "reconstruction.json")


def write_reconstruction(
    out_dir,
    rec: Reconstruction,
    left_rgb,
    extra: dict | None = None,
    *,
    write_surface: bool = True,
    replace: bool = False,
) -> dict[str, Path]:
    """``ralpmr reconstruct``'s folder: ``points.ply``, ``surface.glb``, ``reconstruction.json``.

    The folder is built under a hidden sibling name and renamed into place when complete, so a
    failure leaves *out_dir* as it was.  An existing *out_dir* raises FileExistsError unless it
    is empty or *replace* is True.  ``surface.glb`` has the capture scene's ``camera`` root
    (OpenCV left camera mm -> glTF metres) and the textured ``stereo_surface`` below it;
    *left_rgb* may be the left image's PNG/JPEG bytes.  *extra* is merged into the JSON.
    """
    from ..scene.builder import SceneBuilder
    from ..scene.rules import T_CAMERA_TO_GLTF

    out = Path(out_dir)
    t = time.perf_counter()
    files = {"points.ply": points_ply(rec)}
    if write_surface:
        sb = SceneBuilder({"content": "stereo reconstruction", "frame": "left camera mm under node 'camera'"})
        root = sb.add_node("camera", matrix=T_CAMERA_TO_GLTF)
        if len(rec.faces):
            sb.add_textured_mesh("stereo_surface", rec.points, rec.faces, rec.uv, left_rgb, parent=root)
        files["surface.glb"] = sb.to_glb(max_triangles=None)
    replace = replace or (out.is_dir() and not any(out.iterdir()))
    with writing(out), atomic_directory(out, replace=replace) as tmp:
        write_files(tmp, files)
        files["reconstruction.json"] = reconstruction_json(rec, time.perf_counter() - t, extra, write_surface)
        write_files(tmp, {"reconstruction.json": files["reconstruction.json"]})
    return {key: out / name for key, name in zip(("points", "surface", "json"), RECONSTRUCTION_FILES) if name in files}


def report_files(display_name: str, reg: Registration, reconstruction: dict, names: set[str]) -> dict[str, bytes]:
    """``registration.json`` and ``report.md`` of a revision whose other files are *names*."""
    report = report_markdown(display_name, reg, reconstruction, files=names | {"registration.json", "report.md"})
    return {"registration.json": to_json(reg.to_json()).encode(), "report.md": report.encode()}


def revision_images(glb: bytes, overlay_png: bytes, histogram: bytes | None) -> dict[str, bytes]:
    """A revision's ``scene.glb``, ``overlay.png`` and, when the capture has points, ``error_histogram.png``."""
    files = {"scene.glb": glb, "overlay.png": overlay_png}
    return files if histogram is None else {**files, "error_histogram.png": histogram}


def revision_files(
    display_name: str, reg: Registration, reconstruction: dict, glb: bytes, overlay_png: bytes, histogram: bytes | None
) -> dict[str, bytes]:
    """One revision's files: :func:`revision_images`, ``registration.json``, ``report.md``."""
    files = revision_images(glb, overlay_png, histogram)
    return {**files, **report_files(display_name, reg, reconstruction, set(files))}


class NewCapture:
    """A new ``captures/<id>/`` folder, built under a hidden name while the capture runs (a ``with`` block).

    :meth:`write_soon` writes and syncs files in the background (in *pool*), :meth:`finish`
    writes the automatic revision, and the block's end renames the folder into view (any other
    way out removes it).  An existing capture is never overwritten: with *explicit_id* that is a
    CaseError; a timestamp id moves on to ``<id>-2``, …, also when it is taken at the final rename
    (the same files are then written again under the next free id).
    """

    def __init__(self, case: Case, capture_id: str, pool: Executor | None = None, *, explicit_id: bool = True) -> None:
        self.case, self.capture_id, self._pool, self._explicit = case, capture_id, pool, explicit_id
        self._stack = contextlib.ExitStack()
        self._pending: list[Future] = []
        self.files: dict = {}  # everything written at the top of the folder (a retry writes them again)
        self.revision_written: set[str] = set()  # the revision's files written so far
        self._finish_args: tuple = ()

    @property
    def final(self) -> Path:
        return self.case.capture_dir(self.capture_id)

    def taken(self) -> CaseError:
        return CaseError(f"capture {self.capture_id} already exists (captures are never overwritten)", path=self.final)

    def __enter__(self) -> NewCapture:
        remove_abandoned_partials(self.final.parent)  # what a killed capture left (never one running now)
        self._stack.enter_context(writing(self.final))
        try:
            return self._make_folder()
        except BaseException as exc:
            # a `with` whose __enter__ fails never exits: pass the error through writing() (a
            # read-only or full captures/ is one line naming captures/<id>, not the hidden folder)
            self._stack.__exit__(type(exc), exc, exc.__traceback__)
            raise

    def _make_folder(self) -> NewCapture:
        base = self.capture_id.split("-")[0]
        for attempt in range(2, ID_TRIES + 2):
            try:
                self.tmp = self._stack.enter_context(atomic_directory(self.final))
                return self
            except FileExistsError:
                if self._explicit:
                    raise self.taken() from None
                self.capture_id = f"{base}-{attempt}"
        raise CaseError(f"no free capture id after {ID_TRIES} tries", path=self.final)

    def __exit__(self, *exc) -> bool:
        if exc[0] is not None:
            wait(self._pending)  # never remove the folder under its own writers
        try:
            return bool(self._stack.__exit__(*exc))
        except FileExistsError:
            if self._explicit:
                raise self.taken() from None
            if exc[0] is not None:
                raise
        with NewCapture(self.case, self.capture_id, explicit_id=False) as retry:  # another capture took the id
            retry.write_soon(self.files)
            retry.finish(*self._finish_args)
        self.capture_id = retry.capture_id
        return False

    def write_soon(self, files: dict, *, revision: bool = False) -> None:
        """Write *files* (``name -> bytes | Path``) of the capture or its revision in the background (or now)."""
        if self._pool is None:
            self._write(files, revision)
        else:
            self._pending.append(self._pool.submit(self._write, files, revision))

    def _write(self, files: dict, revision: bool) -> None:
        if revision:
            self.revision_written.update(files)
            first_revision(self.tmp).mkdir(parents=True, exist_ok=True)
            write_files(first_revision(self.tmp), files)
        else:
            self.files.update(files)
            write_files(self.tmp, files)

    def finish(self, revision: dict[str, bytes], then: Callable[[str], dict[str, bytes]]) -> None:
        """The background writes done, the revision: *revision* first, then ``then(capture_id)``."""
        self._finish_args = (revision, then)
        for fut in self._pending:
            fut.result()
        rest = {name: None if name in self.revision_written else data for name, data in revision.items()}
        write_new_capture(self.tmp, rest, then=lambda: then(self.capture_id))


def capture_files(
    rec: Reconstruction, left_path: Path, right_path: Path, calib, pair_bytes: tuple[bytes, bytes] | None = None
) -> dict:
    """What a capture writes once: the pair as given, a copy of the calibration and ``points.ply``.

    *pair_bytes* are the files' bytes as they were decoded (else the files are copied now).
    """
    left, right = pair_bytes if pair_bytes is not None else (left_path, right_path)
    return {
        "left" + (left_path.suffix.lower() or ".png"): left,
        "right" + (right_path.suffix.lower() or ".png"): right,
        "calibration.json": to_json(calib.to_dict()).encode(),
        "points.ply": points_ply(rec),
    }


def finishing_files(
    case: Case, rec: Reconstruction, reg: Registration, revision: dict, timings: dict, t_start: float, served=None
):
    """``(then, written)``: *then* for :meth:`NewCapture.finish` times ``write``/``total`` and appends to *written*."""
    t_write = time.perf_counter()
    written: list[Registration] = []

    def then(capture_id: str) -> dict[str, bytes]:
        timings["write"] = time.perf_counter() - t_write
        timings["total"] = time.perf_counter() - t_start
        done = reg.updated(timings_s={k: round(float(v), 4) for k, v in timings.items()}, capture_id=capture_id)
        if served:
            done = done.updated(served=served_timings(served))
        written.append(done)
        return report_files(case.display_name, done, rec.summary(), set(revision))

    return then, written
