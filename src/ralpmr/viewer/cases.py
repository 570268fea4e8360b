"""Read-only view of a cases folder for the viewer: which cases, captures and files exist.

Every name that arrives in a URL is checked here before it touches the disk:
a case or capture id is one path component of letters, digits, ``.``, ``_``
and ``-`` (no ``..``, no slashes, not hidden) naming a folder that exists;
files are served only from fixed lists, so nothing else under a case
(``mri/`` with its DICOM headers above all) is reachable.
"""

from __future__ import annotations

import json
from pathlib import Path

from ..case import rerun_source

__all__ = [
    "NotFound",
    "Damaged",
    "valid_id",
    "case_dir",
    "capture_dir",
    "list_cases",
    "case_summary",
    "capture_summary",
    "capture_ids",
    "newest_capture",
    "newest_ranked",
    "preop_file",
    "capture_file",
    "CAPTURE_FILES",
    "PREOP_FILES",
]


#: Capture files the viewer may serve (display outputs only).
CAPTURE_FILES = {
    "scene.glb": "model/gltf-binary",
    "scene_auto.glb": "model/gltf-binary",
    "overlay.png": "image/png",
    "overlay_auto.png": "image/png",
}
#: Pre-op files the viewer may serve.
PREOP_FILES = {"scene.glb": "model/gltf-binary", "mri/volume.u8": "application/octet-stream"}


class NotFound(Exception):
    """An unknown or malformed case, capture or file name (the API answers 404)."""


class Damaged(Exception):
    """A capture folder that is there but cannot be read, e.g. its ``current`` link is broken (the API answers 409)."""


def valid_id(name: str) -> bool:
    """True for a case or capture id that is one safe path component (:func:`ralpmr.case.check_name`)."""
    from ..case import check_name
    from ..errors import InputDataError

    try:
        check_name(name)
    except InputDataError:
        return False
    return True


def case_dir(cases_dir: Path, case_id: str) -> Path:
    """The folder of *case_id* under *cases_dir*; :class:`NotFound` if malformed or absent."""
    if not valid_id(case_id):
        raise NotFound(case_id)
    d = Path(cases_dir) / case_id
    if not d.is_dir() or not _looks_like_case(d):
        raise NotFound(case_id)
    return d


def capture_dir(cases_dir: Path, case_id: str, capture_id: str) -> Path:
    """The folder of a complete capture; :class:`NotFound` if malformed, partial or absent."""
    d = case_dir(cases_dir, case_id)
    if not valid_id(capture_id):
        raise NotFound(capture_id)
    c = d / "captures" / capture_id
    if not (c / "registration.json").is_file():
        raise NotFound(capture_id)
    return c


def _looks_like_case(d: Path) -> bool:
    return any((d / n).exists() for n in ("case.json", "mri", "preop", "captures"))


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None


def _display_name(d: Path) -> str:
    meta = _read_json(d / "case.json") or {}
    return str(meta.get("display_name") or d.name)


def _capture_ids(d: Path) -> list[str]:
    caps = d / "captures"
    if not caps.is_dir():
        return []
    return sorted(
        (c.name for c in caps.iterdir() if valid_id(c.name) and (c / "registration.json").is_file()), reverse=True
    )


def _damaged_captures(d: Path) -> dict[str, str]:
    """The capture folders of case folder *d* that were written (a ``current`` link, a ``registration.json``
    or ``revisions/``) but cannot be read: id → what is wrong. Listed, marked, never hidden: a capture
    whose revision link broke is still the surgeon's record."""
    from ..pipeline.record import CaptureRecord

    caps = d / "captures"
    if not caps.is_dir():
        return {}
    out = {}
    for c in caps.iterdir():
        if not valid_id(c.name) or not c.is_dir() or (c / "registration.json").is_file():
            continue
        if any((c / n).is_symlink() or (c / n).exists() for n in ("current", "registration.json", "revisions")):
            out[c.name] = CaptureRecord(c).damage() or "damaged"
    return out


def damaged_capture(cases_dir: Path, case_id: str, capture_id: str) -> str | None:
    """What is wrong with capture *capture_id* if it is a damaged one (:func:`_damaged_captures`), else None."""
    if not valid_id(capture_id):
        return None
    return _damaged_captures(case_dir(cases_dir, case_id)).get(capture_id)


def capture_ids(case: Path) -> set[str]:
    """The complete captures of the case folder *case* (an unreadable ``captures/``: none)."""
    try:
        return set(_capture_ids(case))
    except OSError:
        return set()


def newest_capture(case: Path, among: set[str] | None = None) -> dict | None:
    """The newest complete capture of the case folder *case*, or of those in *among*: ``{id, status,
    time_utc}``, or None if there is none.

    Newest is the latest view of the patient, in its latest processing: ranked first by when the pair
    was taken (a re-run ``<id>.re-<ts>`` by its source capture's time, so reprocessing old captures
    never puts an old view on the live page; one whose source is gone ranks below every other), then
    by the automatic registration's time (history entry 0's ``time_utc``), then by id: captures named
    by the pipeline are timestamps.
    """
    found = newest_ranked(case, among)
    return None if found is None else found[1]


def newest_ranked(case: Path, among: set[str] | None = None) -> tuple[tuple[str, str, str], dict] | None:
    """:func:`newest_capture` with the key it was ranked by (to compare with a later one's)."""
    ranked = [found for cid in (_capture_ids(case) if among is None else among) if (found := _ranked(case, cid))]
    return max(ranked, key=lambda r: r[0]) if ranked else None


def _ranked(case: Path, capture_id: str) -> tuple[tuple[str, str, str], dict] | None:
    reg = _read_json(case / "captures" / capture_id / "registration.json")
    if not isinstance(reg, dict):
        return None
    when = _first_time(reg)
    source = rerun_source(capture_id)
    if source is None:
        taken = when
    else:  # a re-run whose source is gone: its pair's time is unknown, so it ranks below every original
        source_reg = _read_json(case / "captures" / source / "registration.json")
        taken = _first_time(source_reg) if isinstance(source_reg, dict) else ""
    return (taken, when, capture_id), {"id": capture_id, "status": reg.get("status"), "time_utc": when or None}


def _first_time(reg: dict) -> str:
    """History entry 0's ``time_utc`` ("" when there is none): when the automatic registration ran."""
    history = reg.get("history")
    first = history[0] if isinstance(history, list) and history and isinstance(history[0], dict) else {}
    return str(first.get("time_utc") or "")


def _status(d: Path, capture_id: str) -> str | None:
    return (_read_json(d / "captures" / capture_id / "registration.json") or {}).get("status")


def list_cases(cases_dir: Path) -> list[dict]:
    """Every case under *cases_dir*: id, display name, whether pre-op ran, its captures (newest first)
    and each capture's registration status (``capture_status``: id → ``ok``/``failed``, or ``damaged``
    for a capture that cannot be read, whose problem ``damaged`` maps its id to)."""
    root = Path(cases_dir)
    out = []
    for d in sorted(root.iterdir()) if root.is_dir() else []:
        if d.is_dir() and valid_id(d.name) and _looks_like_case(d):
            damaged = _damaged_captures(d)
            captures = sorted([*_capture_ids(d), *damaged], reverse=True)
            out.append(
                {
                    "id": d.name,
                    "display_name": _display_name(d),
                    "has_preop": (d / "preop" / "preop.json").is_file(),
                    "captures": captures,
                    "capture_status": {c: "damaged" if c in damaged else _status(d, c) for c in captures},
                    "damaged": damaged,
                }
            )
    return out


def case_summary(cases_dir: Path, case_id: str) -> dict:
    """One case: display name, its ``preop.json`` (or None) and its captures with their status."""
    d = case_dir(cases_dir, case_id)
    damaged = _damaged_captures(d)
    captures = [
        {"id": cid, "status": "damaged", "reason": why, "mean_residual_mm": None, "corrections": 0}
        for cid, why in damaged.items()
    ]
    for cid in _capture_ids(d):
        reg = _read_json(d / "captures" / cid / "registration.json") or {}
        captures.append(
            {
                "id": cid,
                "status": reg.get("status"),
                "reason": reg.get("reason"),
                "mean_residual_mm": reg.get("mean_residual_mm"),
                "corrections": len(reg.get("history") or []),
            }
        )
    captures.sort(key=lambda c: str(c["id"]), reverse=True)  # newest first, the damaged among them
    preop = _read_json(d / "preop" / "preop.json")
    return {
        "id": case_id,
        "display_name": _display_name(d),
        "preop": preop,
        "has_planning_scene": (d / "preop" / "scene.glb").is_file(),
        "captures": captures,
    }


def capture_summary(cases_dir: Path, case_id: str, capture_id: str) -> dict:
    """One capture: its ``registration.json`` and which display files exist (:class:`Damaged`: it cannot be read)."""
    problem = damaged_capture(cases_dir, case_id, capture_id)
    if problem is not None:
        raise Damaged(problem)
    c = capture_dir(cases_dir, case_id, capture_id)
    reg = _read_json(c / "registration.json")
    return {
        "case": case_id,
        "id": capture_id,
        "registration": reg,
        "files": sorted(n for n in CAPTURE_FILES if (c / n).is_file()),
    }


def preop_file(cases_dir: Path, case_id: str, name: str) -> tuple[Path, str]:
    """Path and media type of an allowed pre-op file that exists."""
    if name not in PREOP_FILES:
        raise NotFound(name)
    p = case_dir(cases_dir, case_id) / "preop" / name
    if not p.is_file():
        raise NotFound(name)
    return p, PREOP_FILES[name]


def capture_file(cases_dir: Path, case_id: str, capture_id: str, name: str) -> tuple[Path, str]:
    """Path and media type of an allowed capture file that exists."""
    if name not in CAPTURE_FILES:
        raise NotFound(name)
    p = capture_dir(cases_dir, case_id, capture_id) / name
    if not p.is_file():
        raise NotFound(name)
    return p, CAPTURE_FILES[name]
