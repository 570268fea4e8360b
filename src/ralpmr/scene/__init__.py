"""glTF 2.0 scenes, 2-D overlays and report figures.

- :mod:`ralpmr.scene.gltf` -- :class:`SceneBuilder` (GLB writer with a
  triangle budget), :func:`build_capture_scene` (left camera frame) and
  :func:`build_planning_scene` (patient LPS).
- :mod:`ralpmr.scene.overlay` -- projected organ outlines on the left image,
  or a "registration failed" banner.
- :mod:`ralpmr.scene.plots` -- registration-error histogram and timing bars
  as PNG bytes, and data URIs for markdown.
- :mod:`ralpmr.scene.decimate` -- decimation to a triangle budget.

Heavy libraries (OpenCV, matplotlib, Open3D) are imported only when a
function needs them.
"""

from .gltf import (  # noqa: F401
    DEFAULT_MAX_TRIANGLES,
    GlbSummary,
    SceneBuilder,
    build_capture_scene,
    build_planning_scene,
    read_glb,
    sanitize_extras,
)
from .overlay import encode_png, project_points, render_overlay, silhouette_mask, write_png  # noqa: F401
from .plots import error_histogram_png, png_data_uri, timings_bar_png  # noqa: F401

__all__ = [
    "DEFAULT_MAX_TRIANGLES",
    "GlbSummary",
    "SceneBuilder",
    "build_capture_scene",
    "build_planning_scene",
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
