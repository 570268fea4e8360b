"""glTF 2.0 scenes: the names callers import, from the modules that define them.

- :mod:`ralpmr.scene.glb` -- the GLB container (buffers, accessors, chunks; :func:`read_glb`);
- :mod:`ralpmr.scene.builder` -- :class:`SceneBuilder` and its triangle budget;
- :mod:`ralpmr.scene.display` -- the pre-op structures at display resolution (made once per case);
- :mod:`ralpmr.scene.rules` -- ralpmr's capture and planning scenes (frames, node names, colours);
- :mod:`ralpmr.scene.images` -- texture and PNG encoding.
"""

from __future__ import annotations

from ..geometry import vertex_normals
from .builder import DEFAULT_MAX_TRIANGLES, GlbSummary, SceneBuilder
from .checks import sanitize_extras
from .decimate import unique_edges
from .display import (
    DISPLAY_MESHES_NAME,
    PREOP_DISPLAY_TRIANGLES,
    WIREFRAME_TRIANGLES,
    DisplayMeshes,
    prepare_display_meshes,
)
from .glb import accessor_array, pack_glb, read_glb
from .images import image_size_of
from .rules import T_CAMERA_TO_GLTF, T_LPS_TO_GLTF, build_capture_scene, build_planning_scene

__all__ = [
    "DEFAULT_MAX_TRIANGLES",
    "DISPLAY_MESHES_NAME",
    "PREOP_DISPLAY_TRIANGLES",
    "T_CAMERA_TO_GLTF",
    "T_LPS_TO_GLTF",
    "WIREFRAME_TRIANGLES",
    "DisplayMeshes",
    "GlbSummary",
    "SceneBuilder",
    "accessor_array",
    "build_capture_scene",
    "build_planning_scene",
    "image_size_of",
    "pack_glb",
    "prepare_display_meshes",
    "read_glb",
    "sanitize_extras",
    "unique_edges",
    "vertex_normals",
]
