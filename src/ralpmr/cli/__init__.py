"""Command-line interface: ``ralpmr <command> ...`` (see ``ralpmr --help``)."""


def console_number(value, digits: int = 2) -> str:
    """A figure for the console: rounded, or ``n/a`` where there is none (a registration without a pose)."""
    return "n/a" if value is None else f"{float(value):.{digits}f}"
