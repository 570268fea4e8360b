"""Model files and the live projection API.

A model file is a numpy ``.npz`` archive (read with ``allow_pickle=False``)
holding the model's arrays plus one JSON string ``__meta__`` with the file
format name, its version, the method and the training record::

    from ralpmr.tooltips.projector import Projector
    proj = Projector.load("hybrid.npz")
    px = proj.project(tool_xyz, camera_xyz, tool="psm1")   # (2, 2): [left/right, x/y]

``tool_xyz`` is the tip position (mm) in the tool arm's base frame and
``camera_xyz`` the endoscope tip (mm) in the ECM base frame, as the dVRK
publishes them (``position_cartesian_current``; multiply metres by 1000).  A
model with a video latency (``proj.latency_s`` > 0) expects the kinematics of
the moment the displayed image was captured, i.e. ``latency_s`` before the
image arrives; keep a short history of the kinematics to look it up.
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np

from ..errors import InputDataError, RalpmrError
from ..io.atomic import atomic_write_bytes, to_json
from .data import FRAME_RATE_HZ, TOOLS
from .models import METHODS, MODEL_CLASSES, ProjectionModel

FORMAT = "ralpmr-tooltips-model"
FORMAT_VERSION = 1
_META_KEY = "__meta__"


def save_model(path, model: ProjectionModel, extra: dict | None = None) -> Path:
    """Write *model* to *path* (``.npz``) atomically; *extra* is stored in the metadata."""
    meta, arrays = model.get_state()
    header = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "method": model.method,
        "tools": list(TOOLS),
        "units": "mm in, px out",
        "state": meta,
        **(extra or {}),
    }
    buf = io.BytesIO()
    payload = {k: np.asarray(v) for k, v in arrays.items()}
    payload[_META_KEY] = np.array(to_json(header, indent=None))  # type: ignore[arg-type]  # json.dumps takes None
    np.savez(buf, allow_pickle=False, **payload)
    return atomic_write_bytes(path, buf.getvalue())


def load_model(path, method: str | None = None) -> tuple[ProjectionModel, dict]:
    """Read a model file; raise a one-line :class:`InputDataError` for anything not ours.

    Parameters
    ----------
    path : path
    method : str, optional
        Expected method; a file of another method is refused.
    """
    path = Path(path)
    import zipfile

    if path.is_file() and not zipfile.is_zipfile(path):
        raise InputDataError(
            "not a tool-tip model file (expected the .npz archive `ralpmr tooltips train` writes)", path=path
        )
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise InputDataError("model file not found", path=path) from None
    except (OSError, ValueError, EOFError) as exc:
        raise InputDataError(f"not a tool-tip model file (.npz): {exc}", path=path) from None
    if _META_KEY not in arrays:
        raise InputDataError("not a ralpmr tool-tip model (no metadata)", path=path)
    try:
        header = json.loads(str(arrays.pop(_META_KEY)))
    except ValueError as exc:
        raise InputDataError(f"unreadable model metadata: {exc}", path=path) from None
    if header.get("format") != FORMAT:
        raise InputDataError(f"not a ralpmr tool-tip model (format {header.get('format')!r})", path=path)
    if header.get("format_version") != FORMAT_VERSION:
        raise InputDataError(
            f"model file format version {header.get('format_version')!r}; this ralpmr reads "
            f"version {FORMAT_VERSION} -- retrain with `ralpmr tooltips train`",
            path=path,
        )
    got = header.get("method")
    if got not in METHODS:
        raise InputDataError(f"unknown method {got!r} in model file", path=path)
    if method is not None and got != method:
        raise InputDataError(f"model file is a {got!r} model, expected {method!r}", path=path)
    try:
        model = MODEL_CLASSES[got].from_state(header.get("state", {}), arrays)
    except (KeyError, ValueError, RalpmrError) as exc:
        raise InputDataError(f"damaged {got!r} model file: {exc}", path=path) from None
    model.method = got
    return model, header


class Projector:
    """Live projection of tool tips into the stereo endoscope images."""

    def __init__(self, model: ProjectionModel, header: dict | None = None):
        self.model = model
        self.header = header or {}

    @classmethod
    def load(cls, path, method: str | None = None) -> Projector:
        """Load a model file written by ``ralpmr tooltips train`` (see :func:`load_model`)."""
        return cls(*load_model(path, method))

    @property
    def method(self) -> str:
        return self.model.method

    @property
    def latency_s(self) -> float:
        """Video latency the model found: the image shows the robot this long ago."""
        return float(self.model.latency_frames) / FRAME_RATE_HZ

    def project(self, tool_xyz, camera_xyz, tool="psm1") -> np.ndarray:
        """Pixel positions of tool tips in the left and right images.

        Parameters
        ----------
        tool_xyz : array_like, shape (3,) or (N, 3)
            Tip position, mm, in the tool arm's base frame.
        camera_xyz : array_like, shape (3,) or (N, 3)
            Endoscope tip position, mm, in the ECM base frame.
        tool : {"psm1", "psm2"} or int or array of int
            Which arm (the fitted arm-to-endoscope transform differs per arm).

        Returns
        -------
        ndarray, shape (2, 2) or (N, 2, 2)
            ``[camera (left, right), (x = column, y = row)]`` in pixels.
        """
        single = np.ndim(tool_xyz) == 1
        if isinstance(tool, str):
            if tool not in TOOLS:
                raise RalpmrError(f"unknown tool {tool!r} (choose from {', '.join(TOOLS)})")
            tool = TOOLS.index(tool)
        out = self.model.predict(tool_xyz, camera_xyz, tool)
        return out[0] if single else out
