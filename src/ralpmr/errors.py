"""Errors that reach the user as one clear line (never a traceback)."""

from __future__ import annotations


class RalpmrError(Exception):
    """A problem with the user's input or environment.

    The message must name the file or object concerned and what is wrong with
    it; the CLI prints it as a single line and exits with :attr:`exit_code`.
    """

    exit_code = 1

    def __init__(self, message: str, *, path=None):
        self.path = None if path is None else str(path)
        super().__init__(f"{self.path}: {message}" if self.path else message)


class CaseError(RalpmrError):
    """The case folder is missing, empty or incomplete."""


class InputDataError(RalpmrError):
    """An input file is unreadable or inconsistent (image, DICOM, CSV, calibration)."""


class OutputError(RalpmrError):
    """An output could not be written (disk full, permission denied); nothing half-written is kept."""


def os_error_line(exc: OSError) -> str:
    """An OSError (disk full, permission denied) as the one line a user reads: the file, then what happened."""
    where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
    return f"{where}{exc.strerror or exc}"
