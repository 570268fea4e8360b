"""Command-line interface: ``ralpmr <command> ...`` (see ``ralpmr --help``)."""


def console_number(value, digits: int = 2) -> str:
    """A figure for the console: rounded, or ``n/a`` where there is none (a registration without a pose)."""
    return "n/a" if value is None else f"{float(value):.{digits}f}"


def cases_folder(path):
    """``--cases`` of ``view`` and ``serve`` as a Path, or a :class:`~ralpmr.errors.CaseError` naming it: a mistyped
    one would serve or watch nothing, silently."""
    from pathlib import Path

    from ..errors import CaseError

    cases = Path(path)
    if not cases.is_dir():
        why = "not a folder (--cases is the folder of case folders)" if cases.exists() else "no such cases folder"
        raise CaseError(why, path=cases)
    return cases
