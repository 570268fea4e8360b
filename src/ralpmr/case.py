"""The case folder a research team hands over (see ``docs/case-layout.md``).

::

    cases/<case>/
        mri/                 DICOM MR series + RTSTRUCT (any nesting), or image.nii[.gz] + labels.nii[.gz]
        calibration.json     stereo calibration (or calibration/left.yaml + right.yaml)
        case.json            optional: {"display_name": ..., "roi_map": {"ROI name": "organ"}}
        preop/               pre-op outputs (replaced atomically on re-run)
        captures/<id>/       one folder per intra-op capture, never overwritten
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path

from .errors import CaseError, InputDataError
from .io.folder import files_under
from .io.json import read_json_object

CASE_JSON = "case.json"

#: the part of a capture id that marks a re-run of another capture's stored pair (``<id>.re-<timestamp>``)
RERUN_MARK = ".re-"

#: a case name or capture id: a plain folder name (it becomes one path component under cases/ or captures/)
_PLAIN_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")


def check_name(name, what: str = "capture id") -> str:
    """Validate a case name or capture id; the one check every command, flow and HTTP API uses.

    A valid name is one plain folder name: 1–128 letters, digits, ``.``, ``_`` or ``-``,
    starting with a letter or digit, without ``..``.  This rejects ``..``, slashes,
    backslashes, hidden names (``.x``) and empty strings, so a name can never reach
    outside the folder it is looked up in.

    Parameters
    ----------
    name
        The value given by the user.
    what
        What it names, for the message (``"capture id"``, ``"case name"``).

    Returns
    -------
    str
        *name*, unchanged.

    Raises
    ------
    InputDataError
        One line saying what is wrong with *name*.
    """
    if not isinstance(name, str) or not _PLAIN_NAME.fullmatch(name) or ".." in name:
        raise InputDataError(
            f"{what} {name!r} is not a plain folder name (letters, digits, '.', '_', '-'; "
            f"no slashes, no '..', not hidden)"
        )
    return name


@dataclass
class Case:
    """Paths and metadata of one case folder."""

    root: Path
    meta: dict = field(default_factory=dict)

    @property
    def case_id(self) -> str:
        return self.root.name

    @property
    def display_name(self) -> str:
        return str(self.meta.get("display_name") or self.root.name)

    @property
    def roi_map(self) -> dict[str, str]:
        return dict(self.meta.get("roi_map") or {})

    @property
    def mri_dir(self) -> Path:
        return self.root / "mri"

    @property
    def preop_dir(self) -> Path:
        return self.root / "preop"

    @property
    def captures_dir(self) -> Path:
        return self.root / "captures"

    @property
    def calibration_path(self) -> Path | None:
        """``calibration.json``, else a ``calibration/`` folder of ROS YAMLs, else None."""
        j = self.root / "calibration.json"
        if j.is_file():
            return j
        d = self.root / "calibration"
        if (d / "left.yaml").is_file() and (d / "right.yaml").is_file():
            return d
        return None

    def require_calibration(self) -> Path:
        p = self.calibration_path
        if p is None:
            raise CaseError("case has no calibration.json (nor calibration/left.yaml + right.yaml)", path=self.root)
        return p

    def require_mri(self) -> Path:
        if not self.mri_dir.is_dir() or not files_under(self.mri_dir):
            raise CaseError(
                "case has no MRI: expected DICOM files or image.nii[.gz] + labels.nii[.gz] under mri/", path=self.root
            )
        return self.mri_dir

    def require_preop(self) -> Path:
        if not (self.preop_dir / "preop.json").is_file():
            raise CaseError(f"case has no pre-op models: run `ralpmr preop {self.root}` first", path=self.root)
        return self.preop_dir

    def capture_dir(self, capture_id: str) -> Path:
        """``captures/<capture_id>`` after :func:`check_name` (the id can't leave ``captures/``)."""
        return self.captures_dir / check_name(capture_id, "capture id")

    def open_capture(self, capture_id: str):
        """The existing capture *capture_id* as a :class:`ralpmr.pipeline.record.CaptureRecord`.

        Raises
        ------
        InputDataError
            The id is not a plain folder name.
        CaseError
            No such capture in this case, or its folder is a link out of ``captures/``.
        """
        from .pipeline.record import CaptureRecord

        folder = self.capture_dir(capture_id)
        if not folder.is_dir() or folder.name.startswith("."):
            known = sorted(p.name for p in self.captures_dir.glob("*") if p.is_dir() and not p.name.startswith("."))
            hint = f"; captures are: {', '.join(known[-5:])}" if known else "; the case has no captures"
            raise CaseError(f"no capture {capture_id!r}{hint}", path=self.captures_dir)
        if folder.resolve().parent != self.captures_dir.resolve():
            raise CaseError(f"capture {capture_id!r} is a link out of the case's captures/ folder", path=folder)
        return CaptureRecord(folder)


def rerun_source(capture_id: str) -> str | None:
    """The id of the capture whose stored pair *capture_id* re-ran (``a`` for ``a.re-1``), or None."""
    source, mark, _ = capture_id.partition(RERUN_MARK)
    return source if mark else None


def resolve_case(cases_root: str | os.PathLike, case_name: str, *, need: tuple[str, ...] = ()) -> Case:
    """Open the case *case_name* under *cases_root* (the serve/viewer form: a name, not a path).

    The name is checked with :func:`check_name` first, so ``..`` or ``a/b`` never leaves *cases_root*.
    """
    check_name(case_name, "case name")
    return open_case(Path(cases_root) / case_name, need=need)


def open_case(path: str | os.PathLike, *, need: tuple[str, ...] = ()) -> Case:
    """Open and validate a case folder.

    Parameters
    ----------
    path
        The case folder.
    need
        Parts that must be present: any of ``"mri"``, ``"calibration"``, ``"preop"``.

    Raises
    ------
    CaseError
        One line naming the path and what is missing.
    """
    root = Path(path).expanduser()
    if not root.exists():
        raise CaseError("no such case folder", path=root)
    if not root.is_dir():
        raise CaseError("not a folder (a case is a folder with mri/ and calibration.json)", path=root)
    entries = [p for p in root.iterdir() if not p.name.startswith(".")]
    if not entries:
        raise CaseError("case folder is empty (expected mri/ and calibration.json)", path=root)
    known = {"mri", "calibration.json", "calibration", CASE_JSON, "preop", "captures"}
    if not any(p.name in known for p in entries):
        raise CaseError(
            "not a case folder (expected mri/, calibration.json, case.json, preop/ or captures/)", path=root
        )
    meta: dict = {}
    cj = root / CASE_JSON
    if cj.is_file():
        meta = read_json_object(cj, error=CaseError)
    if root.resolve().name.startswith("."):
        raise CaseError("a case folder may not be hidden (its name starts with '.')", path=root)
    case = Case(root.resolve(), meta)
    for part in need:
        {"mri": case.require_mri, "calibration": case.require_calibration, "preop": case.require_preop}[part]()
    return case
