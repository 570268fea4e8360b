"""glTF 2.0 scenes, 2-D overlays and report figures; one module per concept (see ``docs/scene.md``).

Heavy libraries (OpenCV, SciPy, ISA-L) are imported only when a function needs them.
"""

from .builder import DEFAULT_MAX_TRIANGLES, GlbSummary, SceneBuilder
from .checks import sanitize_extras
from .display import DisplayMeshes, prepare_display_meshes
from .glb import read_glb
from .images import encode_png
from .overlay import render_overlay, silhouette_mask
from .plots import error_histogram_png, png_data_uri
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
    "silhouette_mask",
    "render_overlay",
    "error_histogram_png",
    "png_data_uri",
]
