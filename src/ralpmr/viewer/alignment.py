"""Alignment saves from the viewer: a strict request parser and the call into the capture API.

The viewer never edits a capture itself: a save is a
:func:`ralpmr.pipeline.nudge.nudge_capture` with ``T_correction`` (a rigid 4x4 in the
left camera frame, mm, applied as ``T_new = T_correction @ T_current``) and
``source="viewer"``, so it is recorded exactly as ``ralpmr nudge`` records a
correction: history kept, capture re-rendered, nothing overwritten.  Undo is a
:func:`ralpmr.pipeline.nudge.revert_capture` to an earlier history entry.  A failed capture's
manual alignment starts from :func:`ralpmr.pipeline.nudge.scene_prior_pose` (:func:`prior_pose`)
and its first save carries ``from_prior`` (the correction is then applied to that pose).
"""

from __future__ import annotations

import math
import re

import numpy as np

from ..transforms import rigid_transform_from_list

__all__ = ["BadRequest", "parse_alignment", "parse_revert", "prior_pose", "save_alignment", "revert_alignment"]

#: A correction larger than this is not a hand correction of a registration (mm).
MAX_TRANSLATION_MM = 200.0
_USER = re.compile(r"^[\w .@-]{1,64}$")


class BadRequest(ValueError):
    """A malformed alignment request (the API answers 400 and writes nothing)."""


def _user(body: dict) -> str | None:
    user = body.get("user")
    if user is None:
        return None
    if not isinstance(user, str) or not _USER.match(user):
        raise BadRequest("user must be a short name (letters, digits, space, . @ _ -)")
    return user


def _base_entry(body: dict) -> int | None:
    """The history entry the page corrected from (optional: without it no staleness check)."""
    entry = body.get("base_entry")
    if entry is not None and (not isinstance(entry, int) or isinstance(entry, bool) or entry < 0):
        raise BadRequest("base_entry must be a history index (integer >= 0)")
    return entry


def _finite_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _from_prior(body: dict) -> bool:
    """Whether the correction is applied to the scene prior's pose (a failed capture's manual alignment)."""
    value = body.get("from_prior", False)
    if not isinstance(value, bool):
        raise BadRequest("from_prior must be true or false")
    return value


def parse_alignment(body) -> dict:
    """Check a save request: ``{"T_correction": 4x4 rigid (camera mm), "user", "base_entry", "from_prior": optional}``.

    Returns
    -------
    dict
        ``T_correction`` (4x4 float array), ``user`` (str or None), ``base_entry`` (the
        history entry the page corrected from, or None) and ``from_prior`` (bool: applied to
        the scene prior's pose instead of the current one).

    Raises
    ------
    BadRequest
        Anything else: not an object, not a finite 4x4, not rigid (rotation
        orthonormal with determinant +1, last row 0 0 0 1), an implausibly
        large translation, unknown keys.
    """
    if not isinstance(body, dict):
        raise BadRequest("body must be a JSON object")
    unknown = set(body) - {"T_correction", "user", "base_entry", "from_prior"}
    if unknown:
        raise BadRequest(f"unknown keys: {', '.join(sorted(unknown))}")
    rows = body.get("T_correction")
    if not (
        isinstance(rows, list)
        and len(rows) == 4
        and all(isinstance(r, list) and len(r) == 4 for r in rows)
        and all(_finite_number(v) for r in rows for v in r)
    ):
        raise BadRequest("T_correction must be a 4x4 array of finite numbers")
    try:
        T = rigid_transform_from_list(rows, "T_correction")  # the check nudge and calibrate-robot use
    except ValueError as exc:
        raise BadRequest(str(exc)) from None
    R = T[:3, :3]
    if np.linalg.norm(T[:3, 3]) > MAX_TRANSLATION_MM:
        raise BadRequest(f"T_correction moves more than {MAX_TRANSLATION_MM:.0f} mm: not a hand correction")
    # Re-orthonormalise: the page works in float32.
    u, _, vt = np.linalg.svd(R)
    T[:3, :3] = u @ vt
    return {"T_correction": T, "user": _user(body), "base_entry": _base_entry(body), "from_prior": _from_prior(body)}


def parse_revert(body) -> dict:
    """Check an undo request: ``{"to_entry": int >= 0, "user": optional, "base_entry": optional}``."""
    if not isinstance(body, dict) or set(body) - {"to_entry", "user", "base_entry"}:
        raise BadRequest('body must be {"to_entry": <history index>, "user": <optional>, "base_entry": <optional>}')
    to = body.get("to_entry")
    if not isinstance(to, int) or isinstance(to, bool) or to < 0:
        raise BadRequest("to_entry must be a history index (integer >= 0)")
    return {"to_entry": to, "user": _user(body), "base_entry": _base_entry(body)}


def save_alignment(
    case_path,
    capture_id: str,
    T_correction: np.ndarray,
    user: str | None = None,
    base_entry: int | None = None,
    from_prior: bool = False,
) -> dict:
    """Record the viewer's correction through the capture API; returns the new ``registration.json``.

    *base_entry*: the history entry the page corrected from; a capture changed since (another page
    saved) is refused (CaseError, the API's 409) rather than the two corrections added up.
    *from_prior*: *T_correction* is applied to the scene prior's pose (:func:`prior_pose`).
    """
    from ..pipeline.nudge import nudge_capture

    reg = nudge_capture(
        case_path,
        capture_id,
        T_correction=T_correction,
        user=user,
        source="viewer",
        base_entry=base_entry,
        from_prior=from_prior,
    )
    return reg.to_json()


def prior_pose(case_path, capture_id: str) -> dict:
    """``{"T_mri_to_camera": 4x4 rows, "started_from": "scene prior"}``: where a manual alignment starts."""
    from ..pipeline.nudge import SCENE_PRIOR, scene_prior_pose

    return {"T_mri_to_camera": scene_prior_pose(case_path, capture_id).tolist(), "started_from": SCENE_PRIOR}


def revert_alignment(
    case_path, capture_id: str, to_entry: int, user: str | None = None, base_entry: int | None = None
) -> dict:
    """Undo to history entry *to_entry* (a new entry restoring its transform); *base_entry* as for a save.

    Raises
    ------
    BadRequest
        No such history entry.
    """
    from ..errors import InputDataError
    from ..pipeline.nudge import revert_capture

    try:
        return revert_capture(
            case_path, capture_id, to_entry, user=user, source="viewer", base_entry=base_entry
        ).to_json()
    except InputDataError as exc:
        raise BadRequest(str(exc).split(": ", 1)[-1]) from None
