"""Command-line interface: ``ralpmr <command> ...`` (see ``ralpmr --help``)."""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path


def number_type(
    kind: type = float,
    *,
    at_least: float | None = None,
    above: float | None = None,
    at_most: float | None = None,
    odd: bool = False,
) -> Callable[[str], float]:
    """An argparse ``type`` for a number in a range, so an out-of-range option is a usage error (exit 2).

    *kind* is ``int`` or ``float``; nan and inf are refused. The message says what is expected, e.g.
    ``expected a number above 0 and at most 1, got '2'``.
    """
    import argparse
    import math

    bounds = [
        f"at least {at_least:g}" if at_least is not None else "",
        f"above {above:g}" if above is not None else "",
        f"at most {at_most:g}" if at_most is not None else "",
    ]
    expected = ("an odd whole number" if odd else "a whole number" if kind is int else "a number") + (
        " " + " and ".join(b for b in bounds if b) if any(bounds) else ""
    )

    def parse(text: str) -> float:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None
        if (
            not math.isfinite(value)
            or (at_least is not None and value < at_least)
            or (above is not None and value <= above)
            or (at_most is not None and value > at_most)
            or (odd and value % 2 != 1)
        ):
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}")
        return value

    return parse


def output_option(p, name: str, what: str = "output JSON", then: str = "") -> None:
    """``-o/--output NAME``: the file a command writes, *name* in the working folder by default."""
    p.add_argument("-o", "--output", metavar=name, default=name, help=f"{what} (default: %(default)s){then}")


def command_name(args) -> str:
    """``ralpmr <command>``, or a mode's full name (its parser sets ``prog``): what an error line starts with."""
    return getattr(args, "prog", None) or f"ralpmr {args.command}"


def usage_error(args, message: str) -> int:
    """A usage error found after parsing (options that do not go together): one line, as argparse's, exit 2."""
    print(f"{command_name(args)}: error: {message}", file=sys.stderr)
    return 2


def check_output_file(path, flag: str = "-o") -> None:
    """Refuse an output file that is a folder before any work (it was found only when writing the result).

    Raises :class:`~ralpmr.errors.OutputError` naming *path*.
    """
    from ..errors import OutputError

    if path is not None and Path(path).is_dir():
        raise OutputError(f"is a folder; {flag} names the file to write", path=path)


def console_number(value, digits: int = 2) -> str:
    """A figure for the console: rounded, or ``n/a`` where there is none (a registration without a pose)."""
    return "n/a" if value is None else f"{float(value):.{digits}f}"


def cases_folder(path):
    """``--cases`` of ``view`` and ``serve`` as a Path, or a :class:`~ralpmr.errors.CaseError` naming it: a mistyped
    one would serve or watch nothing, silently."""
    from ..errors import CaseError

    cases = Path(path)
    if not cases.is_dir():
        why = "not a folder (--cases is the folder of case folders)" if cases.exists() else "no such cases folder"
        raise CaseError(why, path=cases)
    return cases


def image_quality_lines(quality: dict, files: dict) -> list[str]:
    """One line per stereo image that the quality check flagged, naming its file and what is wrong with it.

    *quality* is :attr:`ralpmr.stereo.reconstruct.Reconstruction.quality` (per side: ``std``, ``blank``,
    ``saturated``, ``saturated_fraction``, ``smeared``, ``smeared_fraction``); *files* maps each side to its path.
    """
    lines = []
    for side in ("left", "right"):
        q = quality.get(side) or {}
        name = f"{files.get(side)} ({side} image)"
        if q.get("blank"):
            lines.append(
                f"{name} is blank (grey std {q['std']:.1f}): no texture to match, so few or wrong matches; "
                "is the lens covered (blood, tissue) or the camera dark?"
            )
        if q.get("saturated"):
            lines.append(f"{name} is saturated ({q['saturated_fraction']:.0%} of it white): too much light")
        if q.get("smeared"):
            lines.append(
                f"{name} is smeared over {q['smeared_fraction']:.0%} of it (a smudged or fogged lens): "
                "what is seen through the smear is left out"
            )
    return lines
