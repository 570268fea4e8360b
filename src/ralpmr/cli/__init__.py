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
