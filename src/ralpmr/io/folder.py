"""Listing the files of an input folder, the way a user lays one out (symbolic links included)."""

from __future__ import annotations

import os
from pathlib import Path


def files_under(folder: str | os.PathLike, *, hidden: bool = False) -> list[Path]:
    """Every regular file below *folder* (any nesting), sorted, following linked folders.

    A user often links a data set in place (``mri/t2 -> /data/series``) rather than copying it;
    :meth:`pathlib.Path.rglob` does not descend into such a link before Python 3.13, so a folder
    of linked series looked empty.  Each real folder is visited once, so a link loop ends.

    Parameters
    ----------
    folder
        The folder to list; a missing folder gives an empty list.
    hidden
        Also list files with a hidden part (``.name``) in their path below *folder*.

    Returns
    -------
    list of Path
        ``folder / relative path`` of each file, in sorted order.
    """
    root = Path(folder)
    found: list[Path] = []
    seen: set[str] = set()
    for current, dirs, names in os.walk(root, followlinks=True):
        real = os.path.realpath(current)
        if real in seen:
            dirs[:] = []
            continue
        seen.add(real)
        if not hidden:
            dirs[:] = [d for d in dirs if not d.startswith(".")]
            names = [n for n in names if not n.startswith(".")]
        found.extend(Path(current, n) for n in names if os.path.isfile(os.path.join(current, n)))
    return sorted(found)
