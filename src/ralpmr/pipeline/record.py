"""The capture record: the one owner of the ``captures/<id>/`` folder layout (``docs/case-layout.md``).

What was captured once sits at the top; each registration state is a complete revision under
``revisions/NNNN``, and the stable names are links into ``current``.  A change builds its
revision under a hidden name and then moves ``current`` with one rename, under ``.lock``.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import io
import os
import re
import shutil
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import CaseError, InputDataError, OutputError
from ..io.atomic import PARTIAL_MARK, _fsync_dir, atomic_directory
from ..io.json import read_json_object
from ..io.npz import read_npz
from .records import Registration

#: files every revision holds (error_histogram.png only when the capture has points)
REVISION_FILES = ("registration.json", "scene.glb", "overlay.png", "report.md", "error_histogram.png")
#: names kept for the automatic result: name -> file of revision 0
AUTO_ALIASES = {"scene_auto.glb": "scene.glb", "overlay_auto.png": "overlay.png"}
REVISIONS = "revisions"
CURRENT = "current"
SURFACE = "surface.npz"
CALIBRATION = "calibration.json"
LOCK = ".lock"
_OVERLAY_MASK = "overlay_mask_"  # surface.npz keys of the overlay's masks (and their widths)
_WIDTH = "__width"
_REVISION_NAME = re.compile(r"\d{4,}")


def revision_name(number: int) -> str:
    """``0000``, ``0001``, …: sorts by number."""
    return f"{number:04d}"


_TMP_FILE = re.compile(r"^\.(.+)\.[A-Za-z0-9_]+\.tmp$")


def user_path(path: str | os.PathLike) -> Path:
    """The path the user knows for a temporary one: ``.x.partial-abc`` -> ``x``, ``.f.png.ab12.tmp`` -> ``f.png``."""
    parts = []
    for part in Path(path).parts:
        tmp_file = _TMP_FILE.match(part)
        if PARTIAL_MARK in part:
            part = part.split(PARTIAL_MARK)[0].lstrip(".")
        elif tmp_file:
            part = tmp_file.group(1)
        parts.append(part)
    return Path(*parts)


@contextlib.contextmanager
def writing(default_path: Path, *, unchanged: str = "nothing was saved") -> Iterator[None]:
    """Turn an OSError while writing into an OutputError naming the file as the user knows it (or *default_path*)."""
    try:
        yield
    except FileExistsError:
        raise
    except OSError as exc:
        where = user_path(exc.filename) if getattr(exc, "filename", None) else default_path
        what = "no space left on the device" if exc.errno == errno.ENOSPC else (exc.strerror or str(exc))
        raise OutputError(f"cannot write ({what}); {unchanged}", path=where) from None


def _write_file(folder: Path, name: str, data) -> Path:
    """*data* (bytes, or a Path to copy) into ``folder/name`` of a hidden folder, a new file, not yet synced."""
    dst = folder / name
    try:
        if isinstance(data, (bytes, bytearray, memoryview)):
            with open(dst, "xb") as fh:
                fh.write(data)
        else:
            shutil.copyfile(data, dst)
    except FileExistsError:
        raise
    except OSError as exc:
        raise OSError(exc.errno, exc.strerror, str(dst)) from None
    return dst


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_files(folder: Path, files: dict) -> None:
    """Write *files* (``name -> bytes | Path``) into the hidden *folder*, then fsync them side by side."""
    from concurrent.futures import ThreadPoolExecutor

    paths = [_write_file(folder, name, data) for name, data in files.items()]
    with ThreadPoolExecutor(4, thread_name_prefix="capture-fsync") as pool:
        for path, fut in [(p, pool.submit(_fsync_file, p)) for p in paths]:
            try:
                fut.result()
            except OSError as exc:
                raise OSError(exc.errno, exc.strerror, str(path)) from None
    _fsync_dir(folder)


def first_revision(folder: Path) -> Path:
    """``revisions/0000`` of a (new) capture folder: the automatic result."""
    return folder / REVISIONS / revision_name(0)


def _relink(folder: Path, name: str, target: str) -> None:
    """Point ``folder/name`` at *target* with one rename (a reader sees the old or the new link)."""
    tmp = folder / f".{name}.link-{uuid.uuid4().hex[:8]}"
    os.symlink(target, tmp)
    try:
        os.replace(tmp, folder / name)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def surface_npz(points, faces, uv, masked_points=None, overlay_masks: dict | None = None) -> bytes:
    """``surface.npz`` bytes: the stereo surface mesh as the scene used it and the *masked_points* (camera mm).

    *overlay_masks* (name → boolean (H, W) left-image mask, those the overlay tinted) are kept
    bit-packed as ``overlay_mask_<name>``, so a nudge redraws the overlay with them.
    """
    buf = io.BytesIO()
    masked = np.empty((0, 3)) if masked_points is None else np.asarray(masked_points, np.float64).reshape(-1, 3)
    packed: dict[str, Any] = {}
    for name, mask in (overlay_masks or {}).items():
        mask = np.asarray(mask, bool)
        packed[f"{_OVERLAY_MASK}{name}"] = np.packbits(mask, axis=-1)
        packed[f"{_OVERLAY_MASK}{name}{_WIDTH}"] = np.int64(mask.shape[-1])
    np.savez(
        buf,
        vertices=np.asarray(points, np.float64),
        faces=np.asarray(faces, np.int32),
        uv=np.asarray(uv, np.float64),
        masked_points=masked,
        **packed,
    )
    return buf.getvalue()


def write_new_capture(
    tmp: Path, revision_files: dict[str, bytes | None], *, then: Callable[[], dict[str, bytes]] | None = None
) -> None:
    """Lay out the automatic revision and the links of a new capture in the hidden folder *tmp*.

    *revision_files* maps names to bytes, None for a file written already; *then*, called when
    every file is durable, returns the last ones (``registration.json``, ``report.md``).
    """
    (tmp / LOCK).touch()  # there from the start: taking the lock later changes no file
    rev = first_revision(tmp)
    rev.mkdir(parents=True, exist_ok=True)
    write_files(rev, {name: data for name, data in revision_files.items() if data is not None})
    _fsync_dir(rev.parent)
    last = then() if then is not None else {}
    write_files(rev, last)
    names = set(revision_files) | set(last)
    os.symlink(f"{REVISIONS}/{revision_name(0)}", tmp / CURRENT)
    for name in REVISION_FILES:
        if name in names:
            os.symlink(f"{CURRENT}/{name}", tmp / name)
    for alias, name in AUTO_ALIASES.items():
        if name in names:
            os.symlink(f"{REVISIONS}/{revision_name(0)}/{name}", tmp / alias)


class CaptureRecord:
    """An existing capture folder: its files, its registration history and its revisions.

    Open one with :meth:`ralpmr.case.Case.open_capture` (which validates the id).
    """

    def __init__(self, folder: str | os.PathLike):
        self.folder = Path(folder)

    @property
    def capture_id(self) -> str:
        return self.folder.name

    # ---- reading -------------------------------------------------------------------------
    @property
    def registration_path(self) -> Path:
        return self.folder / "registration.json"

    def damage(self) -> str | None:
        """What keeps the capture from being read (None when its ``registration.json`` is a file).

        The viewer lists such a capture marked damaged with this text; :meth:`registration` refuses it.
        """
        if self.registration_path.is_file():
            return None
        current = self.folder / CURRENT
        if current.is_symlink() and not current.exists():
            # a link to a revision that is gone (a hand-moved or restored folder): say which
            on_disk = ", ".join(revision_name(n) for n in self.revision_numbers()) or "none"
            return (
                f"capture {self.capture_id!r}: its current revision {os.readlink(current)} is missing "
                f"(revisions on disk: {on_disk}); the capture folder was changed by hand or damaged"
            )
        return f"capture {self.capture_id!r} has no registration.json (incomplete capture)"

    def registration(self) -> Registration:
        """The current ``registration.json``."""
        p = self.registration_path
        problem = self.damage()
        if problem is not None:
            raise CaseError(problem, path=self.folder)
        doc = read_json_object(p)
        try:
            reg = Registration.from_json(doc)
        except ValueError as exc:
            raise InputDataError(str(exc), path=p) from None
        if not reg.history:
            # every capture writes entry 0 (its automatic or landmark registration): a change written on an
            # empty history would become entry 0, and an undo "to the automatic result" would restore it
            raise InputDataError(
                "history is empty or missing: a capture's history starts with its automatic registration "
                "(entry 0), so the file was edited or damaged; restore it or capture again",
                path=p,
            )
        return reg

    def history(self) -> list[dict]:
        """The history entries of the current revision, oldest first."""
        return self.registration().history

    def revision_numbers(self) -> list[int]:
        """Numbers of the complete revisions in ``revisions/`` (built ones, current or not)."""
        d = self.folder / REVISIONS
        if not d.is_dir():
            return []
        return sorted(int(p.name) for p in d.iterdir() if _REVISION_NAME.fullmatch(p.name) and p.is_dir())

    def current_revision(self) -> int | None:
        """Number of the current revision; None for a capture made before revisions existed."""
        link = self.folder / CURRENT
        if not link.is_symlink():
            return None
        return int(Path(os.readlink(link)).name)

    def left_image(self) -> Path:
        left = next(iter(sorted(self.folder.glob("left.*"))), None)
        if left is None:
            raise CaseError("capture folder has no left image", path=self.folder)
        return left

    def points(self, sha256: str | None = None) -> np.ndarray:
        """The capture's stereo points (camera mm), checked first against *sha256* (``points_sha256``) when given.

        InputDataError naming ``points.ply`` when it differs: a garbled PLY still parses, as other points.
        """
        from ..io.digest import file_sha256
        from ..io.ply import read_ply

        p = self.folder / "points.ply"
        if sha256 and p.is_file() and file_sha256(p) != sha256:
            raise InputDataError(
                "not the points the capture reconstructed (its SHA-256 differs from registration.json's "
                "points_sha256): damaged or changed since; nothing was changed",
                path=p,
            )
        return np.asarray(read_ply(p)["vertices"], dtype=float)

    def saved_surface(self) -> tuple[tuple | None, np.ndarray | None]:
        """``((vertices, faces, uv) or None, masked points or None)`` of ``surface.npz`` (camera mm)."""
        p = self.folder / SURFACE
        if not p.is_file():
            return None, None
        z = read_npz(p)  # a cut-short or garbled file is one line naming it
        try:
            surface = (z["vertices"], z["faces"], z["uv"])
        except KeyError as exc:
            raise InputDataError(f"unreadable surface mesh (no {exc} array)", path=p) from None
        return (surface if len(surface[1]) else None), z.get("masked_points")

    def saved_overlay_masks(self) -> dict[str, np.ndarray]:
        """The masks the automatic overlay tinted (name → boolean (H, W)), from ``surface.npz``; {} if none."""
        p = self.folder / SURFACE
        if not p.is_file():
            return {}
        z = read_npz(p)
        keys = [k for k in z if k.startswith(_OVERLAY_MASK) and not k.endswith(_WIDTH)]
        try:
            return {
                k[len(_OVERLAY_MASK) :]: np.unpackbits(z[k], axis=-1, count=int(z[k + _WIDTH])).astype(bool)
                for k in keys
            }
        except (ValueError, KeyError) as exc:
            raise InputDataError(f"unreadable surface mesh ({exc})", path=p) from None

    def calibration_path(self) -> Path | None:
        """The calibration copy the capture used (None for captures made before copies were kept)."""
        p = self.folder / CALIBRATION
        return p if p.is_file() else None

    def reconstruction_summary(self) -> dict:
        p = self.folder / "reconstruction.json"
        return read_json_object(p) if p.is_file() else {}

    # ---- changing ------------------------------------------------------------------------
    @contextlib.contextmanager
    def lock(self) -> Iterator[None]:
        """Hold the capture's lock: changes of one capture happen one after the other."""
        with writing(self.folder / LOCK, unchanged="the capture is unchanged"), open(self.folder / LOCK, "a+") as fh:
            fcntl.flock(fh, fcntl.LOCK_EX)  # released when the file closes
            yield

    def _tidy(self) -> None:
        """Remove what a killed change left (call under the lock): partial and never-current revisions."""
        current = self.current_revision()
        d = self.folder / REVISIONS
        if d.is_dir():
            for p in d.iterdir():
                orphan = _REVISION_NAME.fullmatch(p.name) and current is not None and int(p.name) > current
                if PARTIAL_MARK in p.name or orphan:
                    shutil.rmtree(p, ignore_errors=True)
        for p in self.folder.glob(".*.link-*"):
            with contextlib.suppress(OSError):
                p.unlink()

    def upgrade_layout(self) -> None:
        """Give a capture made before revisions existed a revision 0 and links (under the lock; resumable)."""
        if (self.folder / CURRENT).is_symlink():
            return
        rev0 = self.folder / REVISIONS / revision_name(0)
        with writing(self.folder, unchanged="the capture is unchanged"):
            if not rev0.is_dir():
                with atomic_directory(rev0) as tmp:
                    for name in REVISION_FILES:
                        src = self.folder / name
                        if src.is_file() and not src.is_symlink():
                            shutil.copyfile(src, tmp / name)
            _relink(self.folder, CURRENT, f"{REVISIONS}/{revision_name(0)}")
            for name in REVISION_FILES:
                if (rev0 / name).is_file() and not (self.folder / name).is_symlink():
                    _relink(self.folder, name, f"{CURRENT}/{name}")
            for alias, name in AUTO_ALIASES.items():
                if not (self.folder / alias).exists() and (rev0 / name).is_file():
                    _relink(self.folder, alias, f"{REVISIONS}/{revision_name(0)}/{name}")
            _fsync_dir(self.folder)

    def add_revision(self, files: dict[str, bytes]) -> int:
        """Make *files* (names of :data:`REVISION_FILES`) the new current revision in one step; its number.

        Call under the lock.  OutputError when it could not be written: the capture is unchanged.
        """
        missing = {"registration.json", "scene.glb", "overlay.png"} - set(files)
        if missing:
            raise ValueError(f"a revision needs {sorted(missing)}")
        self.upgrade_layout()
        self._tidy()
        number = max(self.revision_numbers(), default=-1) + 1
        final = self.folder / REVISIONS / revision_name(number)
        with writing(self.folder, unchanged="the capture is unchanged"):
            with atomic_directory(final) as tmp:
                write_files(tmp, files)
            # the one step that changes what readers see
            _relink(self.folder, CURRENT, f"{REVISIONS}/{revision_name(number)}")
            _fsync_dir(self.folder)
        return number
