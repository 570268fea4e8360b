"""Reading the project's small JSON files (``case.json``, ``calibration.json``, ``preop.json`` …)."""

from __future__ import annotations

import json
import os
from pathlib import Path

from ..errors import InputDataError, RalpmrError


def read_json_object(
    path: str | os.PathLike, missing: str = "file not found", *, error: type[RalpmrError] = InputDataError
) -> dict:
    """The JSON object in *path*.

    Raises *error* naming the file, in one line: *missing* when there is no file, ``not readable
    JSON (…)`` when it cannot be read or parsed, ``not a JSON object`` for any other JSON value.
    """
    try:
        doc = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise error(missing, path=path) from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise error(f"not readable JSON ({exc})", path=path) from None
    if not isinstance(doc, dict):
        raise error("not a JSON object", path=path)
    return doc


__all__ = ["read_json_object"]
