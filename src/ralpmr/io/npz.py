"""Reading ``.npz`` archives (``surface.npz``, ``display_meshes.npz``, ``preop_bundle.npz``).

``np.load`` fails in several ways on an archive that was cut short, emptied or garbled: an empty
file is an ``EOFError``, a cut-short one a ``zipfile.BadZipFile`` ("File is not a zip file"), a
garbled member a ``BadZipFile`` ("Bad CRC-32") once it is read to its end, others an ``OSError``
or ``ValueError``.  :data:`NPZ_READ_ERRORS` names them all, so a reader never lets one escape as
a traceback.
"""

from __future__ import annotations

import os
import zipfile
from pathlib import Path

import numpy as np

from ..errors import InputDataError

#: every exception ``np.load`` of a damaged ``.npz`` (and the reading of its members) raises
NPZ_READ_ERRORS: tuple[type[Exception], ...] = (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile)


def read_npz(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Every array of the ``.npz`` at *path*, read in full (so each member's CRC is checked).

    Raises :class:`~ralpmr.errors.InputDataError` naming the file when it is missing, cut short,
    empty or garbled (no pickled objects are loaded).
    """
    p = Path(path)
    if not p.is_file():
        raise InputDataError("file not found", path=p)
    try:
        with np.load(p, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except NPZ_READ_ERRORS as exc:
        raise InputDataError(
            f"not a readable .npz archive ({str(exc) or type(exc).__name__}): cut short or corrupt?", path=p
        ) from None


__all__ = ["NPZ_READ_ERRORS", "read_npz"]
