"""The pre-op structures at display resolution, made once at pre-op time and read by every capture.

Pre-op stores them as ``preop/display_meshes.npz``, so that no capture, nudge or re-render
decimates the models or computes their normals again (the budget's shares: ``docs/scene.md``).
"""

from __future__ import annotations

import io
from dataclasses import dataclass, field

import numpy as np

from ..geometry import vertex_normals
from .checks import as_faces, as_vertices
from .decimate import allocate_triangle_budget, cluster_decimate

__all__ = [
    "DISPLAY_MESHES_NAME",
    "PREOP_DISPLAY_TRIANGLES",
    "WIREFRAME_TRIANGLES",
    "DisplayMeshes",
    "prepare_display_meshes",
]

#: File name of the stored display meshes in a case's ``preop/`` folder.
DISPLAY_MESHES_NAME = "display_meshes.npz"

#: Triangles the pre-op structures get of a capture scene's budget; the stereo surface gets the
#: rest, so that a 1280x1024 capture's surface needs no decimation.
PREOP_DISPLAY_TRIANGLES = 60_000

#: Triangles kept for the prostate wireframe.
WIREFRAME_TRIANGLES = 3_000

_WIREFRAME = ("prostate",)
_FORMAT = 1


@dataclass(frozen=True)
class DisplayMeshes:
    """Pre-op structures ready to draw, in patient LPS mm.

    Attributes
    ----------
    meshes : dict
        ``organ -> (vertices (N, 3) float, faces (M, 3) int64)`` at display resolution.
    normals : dict
        ``organ -> (N, 3)`` unit vertex normals of each structure drawn as triangles.
    """

    meshes: dict[str, tuple[np.ndarray, np.ndarray]]
    normals: dict[str, np.ndarray] = field(default_factory=dict)

    def to_npz_bytes(self) -> bytes:
        """An uncompressed ``.npz`` of every array (reads in ~1 ms)."""
        arrays: dict[str, np.ndarray] = {"format": np.array(_FORMAT)}
        for k, (V, F) in self.meshes.items():
            arrays[f"V/{k}"], arrays[f"F/{k}"] = V, F
        arrays.update({f"N/{k}": N for k, N in self.normals.items()})
        out = io.BytesIO()
        np.savez(out, **arrays)  # type: ignore[arg-type]
        return out.getvalue()

    @classmethod
    def from_npz(cls, data: bytes) -> DisplayMeshes:
        """Read what :meth:`to_npz_bytes` wrote (ValueError for another format)."""
        with np.load(io.BytesIO(data)) as z:
            if "format" not in z.files or int(z["format"]) != _FORMAT:
                raise ValueError("not a ralpmr display-meshes file (or another format version)")
            names = [k[2:] for k in z.files if k.startswith("V/")]
            meshes = {k: (z[f"V/{k}"], z[f"F/{k}"]) for k in names}
            normals = {k[2:]: z[k] for k in z.files if k.startswith("N/")}
        return cls(meshes, normals)


def prepare_display_meshes(organ_meshes: dict, *, max_triangles: int = PREOP_DISPLAY_TRIANGLES) -> DisplayMeshes:
    """The pre-op models (``organ -> (vertices, faces)``, LPS mm) at display resolution.

    The structures drawn as triangles share *max_triangles* in proportion to their size; the
    prostate is thinned to :data:`WIREFRAME_TRIANGLES` before being drawn as lines.  A model that
    is not a valid ``(vertices, faces)`` pair is a ValueError naming the organ.
    """
    meshes = {}
    for name, mesh in (organ_meshes or {}).items():
        try:
            V, F = mesh
        except (TypeError, ValueError):
            raise ValueError(f"organ mesh {name!r} must be a (vertices, faces) pair") from None
        meshes[str(name)] = (as_vertices(V, name), as_faces(F, len(np.asarray(V)), name))
    solid = {k: len(F) for k, (_, F) in meshes.items() if k not in _WIREFRAME}
    targets = allocate_triangle_budget(solid, int(max_triangles))
    targets.update({k: WIREFRAME_TRIANGLES for k in meshes if k in _WIREFRAME})
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    normals: dict[str, np.ndarray] = {}
    for name, (V, F) in meshes.items():
        if len(F) > targets[name]:
            V, F, _ = cluster_decimate(V, F, targets[name])
        out[name] = (np.ascontiguousarray(V, dtype=float), np.ascontiguousarray(F, dtype=np.int64))
        if name not in _WIREFRAME:
            normals[name] = vertex_normals(*out[name])
    return DisplayMeshes(out, normals)
