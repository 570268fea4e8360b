"""Atomic writes: a reader sees either the old file/folder or the complete new one.

Files are written to a temporary sibling and renamed into place (``os.replace``
is atomic on POSIX within one file system).  Folders are built under a hidden
temporary name and renamed when complete; a killed process leaves only a
``.<name>.partial-*`` folder behind, never a folder that looks complete.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

PARTIAL_MARK = ".partial-"


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths in one step (Linux ``renameat2(RENAME_EXCHANGE)``); False where unsupported."""
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    AT_FDCWD, RENAME_EXCHANGE = -100, 2
    rc = renameat2(AT_FDCWD, os.fsencode(a), AT_FDCWD, os.fsencode(b), RENAME_EXCHANGE)
    if rc == 0:
        return True
    err = ctypes.get_errno()
    if err in (22, 38, 95):  # EINVAL, ENOSYS, EOPNOTSUPP: file system or kernel without it
        return False
    raise OSError(err, os.strerror(err), str(b))


def make_folder(folder: str | os.PathLike) -> Path:
    """``mkdir -p`` *folder*; a file in the way is a NotADirectoryError naming that file.

    ``Path.mkdir`` reports a file in the way as ``FileExistsError``, which a caller that treats
    "exists" as "another writer got there first" (a capture id already taken) would misread, or
    as a ``NotADirectoryError`` naming the folder it could not make rather than the file.
    """
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        blocker = next((p for p in (folder, *folder.parents) if p.exists() and not p.is_dir()), folder)
        raise NotADirectoryError(errno.ENOTDIR, "is a file, not a folder", str(blocker)) from None
    return folder


def refuse_existing(*paths: str | os.PathLike | None, replace: bool, how: str = "--force") -> None:
    """Refuse, before any work, to write over an existing output file unless *replace*.

    An atomic write replaces the old file whole, so without this a second run loses the first's
    result (an earlier calibration, a colleague's registration) in silence. *how* is what the
    user passes to replace it (the CLI's ``--force``); ``None`` paths are skipped.

    Raises :class:`~ralpmr.errors.OutputError` naming the first path that exists.
    """
    from ..errors import OutputError

    if replace:
        return
    for path in paths:
        if path is not None and os.path.lexists(path):
            raise OutputError(f"already exists; nothing was written ({how} replaces it)", path=path)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write *data* to *path* atomically (temporary sibling + rename)."""
    path = Path(path)
    make_folder(path.parent)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:  # a read-only or full folder: name the file, not the temporary that was never made
        raise OSError(exc.errno, exc.strerror or str(exc), str(path)) from None
    try:
        os.fchmod(fd, 0o666 & ~_umask())  # mkstemp makes 0600; colleagues must be able to read outputs
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        if getattr(exc, "filename", None) in (None, tmp):
            # a failed write (disk full, quota) names the file being written, not a temporary
            raise OSError(exc.errno, exc.strerror or str(exc), str(path)) from None
        raise
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write UTF-8 *text* to *path* atomically."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def _json_default(obj):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def to_json(obj, indent: int = 2) -> str:
    """JSON text with numpy arrays and scalars converted."""
    return json.dumps(obj, indent=indent, default=_json_default, allow_nan=False) + "\n"


def atomic_write_json(path: str | os.PathLike, obj, indent: int = 2) -> Path:
    """Write *obj* as JSON atomically (numpy values converted, NaN refused)."""
    return atomic_write_text(path, to_json(obj, indent=indent))


@contextlib.contextmanager
def atomic_directory(final: str | os.PathLike, *, replace: bool = False) -> Iterator[Path]:
    """Build a folder under a temporary name and move it to *final* when the block succeeds.

    Parameters
    ----------
    final
        Destination folder.
    replace
        If False (default) an existing *final* raises :class:`FileExistsError`
        (and so does one created concurrently by another process).  If True an
        existing folder is swapped out atomically and then deleted.

    Yields
    ------
    Path
        The temporary folder to write into.  On an exception it is removed and
        *final* is untouched.
    """
    final = Path(final)
    make_folder(final.parent)
    if final.exists() and not replace:
        raise FileExistsError(f"{final} already exists")
    try:
        tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}{PARTIAL_MARK}", dir=final.parent))
    except OSError as exc:  # name the folder, not the temporary that was never made
        raise OSError(exc.errno, exc.strerror or str(exc), str(final)) from None
    os.chmod(tmp, 0o777 & ~_umask())
    held = _hold(tmp)  # while this process lives, remove_abandoned_partials leaves the folder alone
    try:
        yield tmp
        _fsync_dir(tmp)
        if replace and final.exists():
            # one exchange: a reader (or a kill) never sees *final* missing; the old folder
            # ends up under the temporary name and is removed
            if _exchange(tmp, final):
                shutil.rmtree(tmp, ignore_errors=True)
            else:
                old = final.with_name(f".{final.name}.old-{os.getpid()}")
                os.replace(final, old)
                os.replace(tmp, final)
                shutil.rmtree(old, ignore_errors=True)
        else:
            # os.rename onto an existing non-empty dir fails: two writers can't both win.
            try:
                os.rename(tmp, final)
            except OSError as exc:
                raise FileExistsError(f"{final} already exists") from exc
        _fsync_dir(final.parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        if held is not None:
            os.close(held)


def _hold(folder: Path) -> int | None:
    """An open descriptor of *folder* holding an exclusive ``flock`` (released when the process dies); None if not."""
    import fcntl

    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        return None
    return fd


def remove_abandoned_partials(folder: str | os.PathLike) -> list[Path]:
    """Remove the hidden ``.<name>.partial-*`` folders in *folder* whose writer is dead; the removed ones.

    A live :func:`atomic_directory` holds a ``flock`` on its folder, so a folder that can be locked
    was left by a killed process (it is never a complete output) and one that cannot is being
    written now and is kept.
    """
    removed: list[Path] = []
    try:
        entries = [p for p in Path(folder).iterdir() if p.name.startswith(".") and is_partial(p)]
    except OSError:
        return removed
    for p in entries:
        if p.is_symlink() or not p.is_dir():
            continue
        fd = _hold(p)
        if fd is None:  # its writer is alive (or it is not ours to open)
            continue
        try:
            shutil.rmtree(p, ignore_errors=True)
        finally:
            os.close(fd)
        removed.append(p)
    return removed


def is_partial(path: str | os.PathLike) -> bool:
    """True for the temporary folders :func:`atomic_directory` leaves if killed."""
    return PARTIAL_MARK in Path(path).name
