"""The pre-op job of the pipeline: read a case's ``preop/`` folder into a :class:`Preop`."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from ..errors import InputDataError
from ..io.ply import read_ply
from .records import Preop


def load_preop(preop_dir: str | os.PathLike) -> Preop:
    """Read a ``preop/`` folder from its PLY files (see :mod:`ralpmr.preop_cache` for the fast ways).

    Returns
    -------
    Preop
        ``meta`` (the ``preop.json`` content), ``meshes``, ``points`` and ``normals`` in LPS mm.

    Raises
    ------
    InputDataError
        Missing or unreadable ``preop.json`` or PLY files.
    """
    d = Path(preop_dir)
    pj = d / "preop.json"
    if not pj.is_file():
        raise InputDataError("no preop.json: run `ralpmr preop CASE` first", path=d)
    try:
        meta = json.loads(pj.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputDataError(f"not readable JSON ({exc})", path=pj) from None
    meshes, points, normals = {}, {}, {}
    for organ in meta.get("organs", {}):
        m = read_ply(d / "models" / f"{organ}.ply")
        if m["faces"] is None:
            raise InputDataError("model PLY has no faces", path=d / "models" / f"{organ}.ply")
        meshes[organ] = (m["vertices"], m["faces"])
        p = read_ply(d / "points" / f"{organ}.ply")
        points[organ] = p["vertices"]
        normals[organ] = p["normals"] if p["normals"] is not None else np.zeros_like(p["vertices"])
    if "prostate" not in meshes:
        raise InputDataError("preop.json lists no prostate model", path=pj)
    return Preop(meta=meta, meshes=meshes, points=points, normals=normals, preop_dir=d)
