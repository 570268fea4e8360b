"""Checks and clean copies of what goes into a scene: vertices, faces, colours and extras."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..log import get_logger

log = get_logger(__name__)

__all__ = ["as_vertices", "as_faces", "rgba", "sanitize_extras"]

#: Key fragments that mark patient-identifying extras (matched case-insensitively).
_PATIENT_KEY_MARKS = ("patient", "birth", "mrn")


def as_vertices(vertices, what: str) -> np.ndarray:
    """*vertices* as a finite ``(N, 3)`` float array (ValueError naming *what* otherwise)."""
    V = np.asarray(vertices, dtype=float)
    if V.ndim != 2 or V.shape[1] != 3:
        raise ValueError(f"{what}: vertices must be (N, 3), got shape {V.shape}")
    if not np.all(np.isfinite(V)):
        raise ValueError(f"{what}: vertices contain NaN or infinite values")
    return V


def as_faces(faces, n_vertices: int, what: str) -> np.ndarray:
    """*faces* as an ``(M, 3)`` int64 array indexing *n_vertices* vertices."""
    F = np.asarray(faces, dtype=np.int64)
    if F.size == 0:
        return F.reshape(0, 3)
    if F.ndim != 2 or F.shape[1] != 3:
        raise ValueError(f"{what}: faces must be (M, 3), got shape {F.shape}")
    if F.min() < 0 or F.max() >= n_vertices:
        raise ValueError(f"{what}: face indices out of range 0..{n_vertices - 1}")
    return F


def rgba(color, what: str) -> tuple[float, float, float, float]:
    """An RGB(A) colour in 0..1 as a 4-tuple (alpha 1 when omitted)."""
    c = [float(v) for v in np.asarray(color, dtype=float).reshape(-1)]
    if len(c) == 3:
        c.append(1.0)
    if len(c) != 4 or not all(0.0 <= v <= 1.0 for v in c):
        raise ValueError(f"{what}: color must be RGB(A) in 0..1, got {color!r}")
    return (c[0], c[1], c[2], c[3])


def sanitize_extras(extras: Any, *, _path: str = "extras") -> Any:
    """JSON-safe copy of *extras* without anything that looks patient-identifying.

    Dict keys containing ``patient``, ``birth`` or ``mrn`` (any case) are dropped
    at every nesting level, with a warning naming them.  numpy values become
    plain numbers/lists, paths and other objects become strings, non-finite
    floats become ``None``.
    """
    if isinstance(extras, dict):
        out = {}
        for k, v in extras.items():
            key = str(k)
            if any(mark in key.lower() for mark in _PATIENT_KEY_MARKS):
                log.warning("scene extras: dropped patient-identifying key %s.%s", _path, key)
                continue
            out[key] = sanitize_extras(v, _path=f"{_path}.{key}")
        return out
    if isinstance(extras, (list, tuple)):
        return [sanitize_extras(v, _path=_path) for v in extras]
    if isinstance(extras, np.ndarray):
        return sanitize_extras(extras.tolist(), _path=_path)
    if isinstance(extras, (bool, np.bool_)):
        return bool(extras)
    if isinstance(extras, (int, np.integer)):
        return int(extras)
    if isinstance(extras, (float, np.floating)):
        return float(extras) if np.isfinite(extras) else None
    if extras is None or isinstance(extras, str):
        return extras
    if hasattr(extras, "isoformat"):
        return extras.isoformat()
    return str(extras)
