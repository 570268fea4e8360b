"""Typed records the pipeline passes between its stages: :class:`Preop`, :class:`Reconstruction`, :class:`Registration`.

The records are frozen (a change is a new record, :meth:`Registration.updated`); their dict and
array fields are not copied, so treat them as read-only.  :func:`load_preop` lives here, not in
:mod:`ralpmr.pipeline.preop`, so that loading a pre-op imports none of the fitting code.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..errors import InputDataError
from ..io.json import read_json_object
from ..io.ply import read_ply
from ..log import get_logger
from ..stereo.reconstruct import Reconstruction as Reconstruction
from ..transforms import transform_from_list, transform_to_list

if TYPE_CHECKING:
    from ..register import ModelMemo
    from ..scene.display import DisplayMeshes

Mesh = tuple[np.ndarray, np.ndarray]


def _new_memo() -> ModelMemo:
    from ..register import ModelMemo

    return ModelMemo()


__all__ = ["Preop", "Reconstruction", "Registration", "RESIDUAL_KEYS", "history_entry", "load_preop", "read_display"]

log = get_logger("preop")  # the pre-op's logger: what read_display reports is about ``preop/``

#: the scorer's numbers (:func:`ralpmr.pipeline.score.score_registration`)
RESIDUAL_KEYS = ("mean_residual_mm", "median_residual_mm", "p95_residual_mm", "inlier_fraction")


@dataclass(frozen=True)
class Preop:
    """A case's pre-op models, patient LPS mm.

    Attributes
    ----------
    meta : dict
        The ``preop.json`` content.
    meshes : {organ: (vertices (N, 3), faces (M, 3))}
        Closed triangle meshes.
    points, normals : {organ: (K, 3)}
        Registration points and their outward unit normals.
    preop_dir : Path or None
    display : DisplayMeshes or None
        The structures at scene resolution (``preop/display_meshes.npz``); None for a pre-op
        made before they were stored.
    registration_memo : ModelMemo
        What the registration computes from these models alone, kept while this record lives.
    """

    meta: dict
    meshes: dict[str, Mesh]
    points: dict[str, np.ndarray]
    normals: dict[str, np.ndarray]
    preop_dir: Path | None = None
    display: DisplayMeshes | None = None
    registration_memo: ModelMemo = field(default_factory=_new_memo, init=False, repr=False, compare=False)

    @property
    def scene_meshes(self) -> DisplayMeshes | dict[str, Mesh]:
        """What a capture scene draws: :attr:`display`, else the full models (decimated per scene)."""
        return self.display if self.display is not None else self.meshes

    @cached_property
    def outline_topology(self) -> dict[str, tuple[np.ndarray, ...]]:
        """:func:`ralpmr.scene.overlay.edge_topology` of each mesh the overlay outlines, once per pre-op."""
        from ..scene.overlay import OUTLINED_STRUCTURES, edge_topology

        return {
            k: edge_topology(F) for k, (_, F) in self.meshes.items() if k in OUTLINED_STRUCTURES or k in self.tumours
        }

    @property
    def prostate_points(self) -> np.ndarray:
        """The prostate's registration points, (K, 3) LPS mm."""
        return self.points["prostate"]

    @property
    def prostate_normals(self) -> np.ndarray:
        """Outward normals at :attr:`prostate_points`."""
        return self.normals["prostate"]

    @property
    def tumours(self) -> list[str]:
        """Names of the tumour meshes (``tumor_1``, …), sorted."""
        return sorted(k for k in self.meshes if k.startswith("tumor_"))


def read_display(preop_dir: Path):
    """The stored display meshes of ``preop/`` (:mod:`ralpmr.scene.display`), None when absent or unreadable."""
    from ..io.npz import NPZ_READ_ERRORS
    from ..scene.display import DISPLAY_MESHES_NAME, DisplayMeshes

    p = Path(preop_dir) / DISPLAY_MESHES_NAME
    if not p.is_file():
        return None
    try:
        return DisplayMeshes.from_npz(p.read_bytes())
    except NPZ_READ_ERRORS as exc:  # cut short or garbled: rebuilt by the next `ralpmr preop`
        log.info("ignoring %s (%s); scenes decimate the models instead", p, exc)
        return None


def _refuse_damaged(d: Path, meta: dict) -> None:
    """InputDataError naming the first model or points file that is not the one pre-op wrote (``files_sha256``).

    A garbled PLY often still parses, as the wrong shape: registering to it gives a wrong
    overlay with no error.  Pre-ops written before the checksums were kept are not checked.
    """
    from ..io.digest import damaged_files

    digests = meta.get("files_sha256")
    if not isinstance(digests, dict):
        return
    names = [f"{sub}/{organ}.ply" for organ in meta.get("organs", {}) for sub in ("models", "points")]
    bad = [name for name in damaged_files(d, digests, names) if (d / name).is_file()]
    if bad:
        raise InputDataError(
            "not the file pre-op wrote (its SHA-256 differs from the one in preop.json): damaged or changed "
            "since; run `ralpmr preop CASE` again to refit it",
            path=d / bad[0],
        )


def load_preop(preop_dir: str | os.PathLike) -> Preop:
    """Read a ``preop/`` folder from its PLY files (see :mod:`ralpmr.preop_cache` for the fast ways).

    InputDataError for a missing or unreadable ``preop.json`` or PLY file.
    """
    d = Path(preop_dir)
    pj = d / "preop.json"
    if not pj.is_file():
        raise InputDataError("no preop.json: run `ralpmr preop CASE` first", path=d)
    meta = read_json_object(pj)
    _refuse_damaged(d, meta)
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
    return Preop(meta=meta, meshes=meshes, points=points, normals=normals, preop_dir=d, display=read_display(d))


_CORE = ("status", "reason", "T_mri_to_camera")


@dataclass(frozen=True)
class Registration:
    """A capture's registration: what ``registration.json`` holds, typed where it matters.

    Attributes
    ----------
    status : str
        ``"ok"`` or ``"failed"``.
    reason : str
        Why it failed, or what changed it (``"manually corrected"``); empty when none.
    T_mri_to_camera : (4, 4) array or None
        Patient LPS mm -> left camera mm.
    details : dict
        Every other key of ``registration.json``, in file order.

    ``Registration.from_json(doc).to_json() == doc`` for any ``registration.json``.
    """

    status: str = "failed"
    reason: str = ""
    T_mri_to_camera: np.ndarray | None = None
    details: dict = field(default_factory=dict)

    @classmethod
    def from_json(cls, doc: dict) -> Registration:
        """From a ``registration.json`` document (ValueError for a malformed transform or history)."""
        T = doc.get("T_mri_to_camera")
        history = doc.get("history")
        if history is not None and not (isinstance(history, list) and all(isinstance(h, dict) for h in history)):
            # a nudge would append to it and an undo index it: a traceback, or a history that lies
            raise ValueError(f"history must be a list of entries (JSON objects), got {type(history).__name__}")
        return cls(
            status=str(doc.get("status", "failed")),
            reason=str(doc.get("reason") or ""),
            T_mri_to_camera=None if T is None else transform_from_list(T, "T_mri_to_camera"),
            details={k: v for k, v in doc.items() if k not in _CORE},
        )

    def to_json(self) -> dict:
        """The ``registration.json`` document (JSON-ready; keys as the product names them)."""
        T = None if self.T_mri_to_camera is None else transform_to_list(self.T_mri_to_camera)
        return {"status": self.status, "reason": self.reason, "T_mri_to_camera": T, **self.details}

    def updated(self, **changes: Any) -> Registration:
        """A copy with *changes* (core or detail keys); a detail keeps its place in the file, a new one goes last."""
        core = {k: changes.pop(k) for k in _CORE if k in changes}
        if "T_mri_to_camera" in core and core["T_mri_to_camera"] is not None:
            core["T_mri_to_camera"] = np.asarray(core["T_mri_to_camera"], dtype=float).reshape(4, 4)
        return replace(self, details={**self.details, **changes}, **core)

    def get(self, key: str, default: Any = None) -> Any:
        """One key of the document (core or detail), *default* when absent."""
        if key in _CORE:
            return self.to_json()[key]
        return self.details.get(key, default)

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    @property
    def T(self) -> np.ndarray:
        """:attr:`T_mri_to_camera`, identity when there is none (what a failed capture draws)."""
        return np.eye(4) if self.T_mri_to_camera is None else self.T_mri_to_camera

    @property
    def history(self) -> list[dict]:
        return list(self.details.get("history") or [])

    @property
    def timings_s(self) -> dict:
        return dict(self.details.get("timings_s") or {})

    @property
    def capture_id(self) -> str | None:
        return self.details.get("capture_id")

    @property
    def truth_errors(self) -> dict | None:
        return self.details.get("truth_errors")

    @property
    def mean_residual_mm(self) -> float | None:
        return self.details.get("mean_residual_mm")


def _user() -> str:
    import getpass

    try:
        return getpass.getuser()
    except Exception:  # no passwd entry in some containers
        return os.environ.get("USER", "unknown")


def history_entry(action: str, T_mri_to_camera, *, user: str | None, source: str, **more: Any) -> dict:
    """One ``history`` entry of ``registration.json``: when, who, what, from where, and the transform."""
    from datetime import datetime, timezone

    T = None if T_mri_to_camera is None else transform_to_list(np.asarray(T_mri_to_camera, dtype=float))
    return {
        "time_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "user": user or _user(),
        "action": action,
        "source": source,
        **more,
        "T_mri_to_camera": T,
    }
