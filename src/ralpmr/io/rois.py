"""ROI name → organ key, through a case-insensitive synonym table.

Contouring software and centres name structures differently (``Prostate``,
``CTV_Prostate``, ``NVB_L``, ``Lesion 1`` …).  :func:`organ_for_roi` maps a
name to a canonical key of :mod:`ralpmr.organs`; a case's ``case.json``
``roi_map`` (``{"ROI name": "organ"}``, or ``"ignore"``) overrides the table.
"""

from __future__ import annotations

import re

from ..errors import InputDataError
from ..organs import ORGANS, TUMOR_PREFIX

#: normalised name → organ key (normalisation: lower case, separators removed).
SYNONYMS: dict[str, str] = {}
_TABLE = {
    "prostate": ["prostate", "prostategland", "gland", "wholegland", "wg", "ctvprostate", "prostatectv", "prost"],
    "bladder": ["bladder", "urinarybladder", "vesica", "blase"],
    "seminal_vesicles": ["seminalvesicles", "seminalvesicle", "sv", "svs", "vesicles", "seminalves", "vesiculae"],
    "rectum": ["rectum", "rect", "rectalwall", "anorectum"],
    "urethra": ["urethra", "prostaticurethra", "ureth"],
    "nvb_left": [
        "nvbl",
        "nvbleft",
        "leftnvb",
        "lnvb",
        "nvblinks",
        "neurovascularbundleleft",
        "leftneurovascularbundle",
        "nvbsin",
        "nvblt",
        "ltnvb",
    ],
    "nvb_right": [
        "nvbr",
        "nvbright",
        "rightnvb",
        "rnvb",
        "nvbrechts",
        "neurovascularbundleright",
        "rightneurovascularbundle",
        "nvbdx",
        "nvbrt",
        "rtnvb",
    ],
}
for _organ, _names in _TABLE.items():
    for _n in _names:
        SYNONYMS[_n] = _organ

# "Lesion1", "lesion 2", "Tumour_3", "GTV", "GTV_tumour_1", "index lesion", "Cancer2" → tumor_<n>
_TUMOR_RE = re.compile(r"^(gtv)?(index)?(lesion|tumou?r|cancer|gtv)?(\d*)$")


def _tumor_number(key: str) -> int | None:
    m = _TUMOR_RE.match(key)
    if not m or not (m.group(1) or m.group(3)):
        return None
    return int(m.group(4)) if m.group(4) else 1


IGNORE = "ignore"


def normalise_roi_name(name: str) -> str:
    """Lower-case *name* and drop spaces, underscores, hyphens, dots and brackets."""
    return re.sub(r"[\s_\-.()\[\]/]+", "", str(name).strip().lower())


def organ_for_roi(name: str, roi_map: dict[str, str] | None = None) -> str | None:
    """Organ key for ROI *name*, or None if it is not a modelled structure.

    Parameters
    ----------
    name
        The ROI name as stored (RTSTRUCT ``ROIName`` or a label value as text).
    roi_map
        Overrides from ``case.json``: ROI name (matched case-insensitively) →
        organ key, or ``"ignore"``.

    Returns
    -------
    str or None
        ``prostate``, ``bladder``, ``seminal_vesicles``, ``rectum``, ``urethra``,
        ``nvb_left``, ``nvb_right``, ``tumor_<n>``, or None.
    """
    key = normalise_roi_name(name)
    for roi, organ in (roi_map or {}).items():
        if normalise_roi_name(roi) == key:
            organ = str(organ).strip().lower()
            return None if organ in (IGNORE, "", "none") else organ
    if key in SYNONYMS:
        return SYNONYMS[key]
    n = _tumor_number(key)
    return None if n is None else f"{TUMOR_PREFIX}{n}"


def validate_organ_key(organ: str, where=None) -> str:
    """Raise :class:`InputDataError` unless *organ* is a known key or ``tumor_<n>``."""
    if organ in ORGANS or re.fullmatch(rf"{TUMOR_PREFIX}\d+", organ):
        return organ
    raise InputDataError(
        f"roi_map maps to unknown organ '{organ}' (known: {', '.join(ORGANS)}, tumor_1, tumor_2, …, or 'ignore')",
        path=where,
    )


def map_rois(names: list[str], roi_map: dict[str, str] | None = None, where=None) -> dict[str, list[str]]:
    """Group ROI *names* by organ key.

    Returns
    -------
    dict
        organ → the ROI names mapped to it (more than one ROI of an organ,
        e.g. PZ and TZ mapped to ``prostate``, are modelled as their union).
        Tumour ROIs without an explicit number are numbered in order of
        appearance so two unnumbered lesions stay separate.
    """
    for target in (roi_map or {}).values():
        if str(target).strip().lower() not in (IGNORE, "", "none"):
            validate_organ_key(str(target).strip().lower(), where)
    out: dict[str, list[str]] = {}
    explicit_override = {normalise_roi_name(k) for k in (roi_map or {})}
    used_tumors: set[int] = set()
    pending_tumors: list[str] = []
    for name in names:
        organ = organ_for_roi(name, roi_map)
        if organ is None:
            continue
        key = normalise_roi_name(name)
        unnumbered = organ.startswith(TUMOR_PREFIX) and key not in explicit_override and not re.search(r"\d$", key)
        if unnumbered:
            pending_tumors.append(name)
            continue
        if organ.startswith(TUMOR_PREFIX):
            used_tumors.add(int(organ[len(TUMOR_PREFIX) :]))
        out.setdefault(organ, []).append(name)
    n = 1
    for name in pending_tumors:
        while n in used_tumors:
            n += 1
        used_tumors.add(n)
        out[f"{TUMOR_PREFIX}{n}"] = [name]
    return out
