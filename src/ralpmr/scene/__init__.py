"""glTF 2.0 scenes, 2-D overlays and report figures.

- :mod:`ralpmr.scene.glb` -- the GLB container: buffers, accessors, the two chunks, :func:`read_glb`.
- :mod:`ralpmr.scene.builder` -- :class:`SceneBuilder` (nodes, meshes, textures, cameras, a triangle budget).
- :mod:`ralpmr.scene.display` -- the pre-op structures at display resolution, made once per case.
- :mod:`ralpmr.scene.rules` -- ralpmr's scenes: :func:`build_capture_scene` (left camera frame) and
  :func:`build_planning_scene` (patient LPS); colours from :mod:`ralpmr.organs`.
- :mod:`ralpmr.scene.images` -- PNG/JPEG encoding of textures, overlays and figures.
- :mod:`ralpmr.scene.overlay` -- projected organ outlines on the left image,
  or a "registration failed" banner.
- :mod:`ralpmr.scene.plots` -- registration-error histogram and timing bars
  as PNG bytes, and data URIs for markdown.
- :mod:`ralpmr.scene.decimate` -- decimation to a triangle budget.
- :mod:`ralpmr.scene.gltf` -- the scene names in one place, for callers.

Heavy libraries (OpenCV, matplotlib, Open3D) are imported only when a
function needs them.
"""

from .builder import DEFAULT_MAX_TRIANGLES, GlbSummary, SceneBuilder
from .checks import sanitize_extras
from .display import DisplayMeshes, prepare_display_meshes
from .glb import read_glb
from .images import encode_png, write_png
from .overlay import project_points, render_overlay, silhouette_mask
from .plots import error_histogram_png, png_data_uri, timings_bar_png
from .rules import build_capture_scene, build_planning_scene

__all__ = [
    "DEFAULT_MAX_TRIANGLES",
    "DisplayMeshes",
    "GlbSummary",
    "SceneBuilder",
    "build_capture_scene",
    "build_planning_scene",
    "prepare_display_meshes",
    "read_glb",
    "sanitize_extras",
    "encode_png",
    "project_points",
    "silhouette_mask",
    "render_overlay",
    "write_png",
    "error_histogram_png",
    "png_data_uri",
    "timings_bar_png",
]
