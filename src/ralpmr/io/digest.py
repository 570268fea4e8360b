"""Checksums of the files a job wrote, so a later reader tells a damaged file from a good one.

A garbled binary file (a bad copy, a failing disk, a hand edit) often still parses: a PLY whose
coordinates were flipped is a valid PLY of the wrong shape.  The job that writes a folder
records :func:`folder_digests` beside its outputs; a reader checks the files it uses with
:func:`damaged_files` before trusting them.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterable
from pathlib import Path

_CHUNK = 1 << 20


def file_sha256(path: str | os.PathLike) -> str:
    """SHA-256 (hex) of the bytes of *path*."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(_CHUNK), b""):
            h.update(block)
    return h.hexdigest()


def folder_digests(folder: str | os.PathLike) -> dict[str, str]:
    """``{path relative to folder (POSIX): sha256}`` of every regular file under *folder*, sorted."""
    root = Path(folder)
    files = sorted(p for p in root.rglob("*") if p.is_file() and not p.is_symlink())
    return {p.relative_to(root).as_posix(): file_sha256(p) for p in files}


def damaged_files(folder: str | os.PathLike, digests: dict, names: Iterable[str] | None = None) -> list[str]:
    """The names (of *names*, default all of *digests*) whose file under *folder* is missing or differs.

    Names that *digests* does not list are not checked (a file written by another version).
    """
    root = Path(folder)
    bad = []
    for name in digests if names is None else names:
        expected = digests.get(name)
        if expected is None:
            continue
        try:
            if file_sha256(root / name) != expected:
                bad.append(name)
        except OSError:
            bad.append(name)
    return bad


__all__ = ["damaged_files", "file_sha256", "folder_digests"]
