"""ralpmr's scenes: which structure is drawn how, in which frame, at which resolution.

Colours come only from :mod:`ralpmr.organs`.  Geometry stays in millimetres in its own frame;
one top-level node converts it to glTF metres.  The node names are the product's interface
(frames and the node tree: ``docs/scene.md``).
"""

from __future__ import annotations

import time

import numpy as np

from .. import __version__
from ..organs import TUMOR_COLOR, TUMOR_EMISSIVE, is_tumor, organ_color, organ_display_name
from .builder import DEFAULT_MAX_TRIANGLES, SceneBuilder
from .display import PREOP_DISPLAY_TRIANGLES, DisplayMeshes, prepare_display_meshes
from .images import image_size_of

__all__ = [
    "T_CAMERA_TO_GLTF",
    "T_LPS_TO_GLTF",
    "build_capture_scene",
    "build_planning_scene",
    "set_capture_pose",
    "structure_style",
]

#: OpenCV camera mm -> glTF metres (y-up, -z forward).
T_CAMERA_TO_GLTF = np.diag([0.001, -0.001, -0.001, 1.0])

#: Patient LPS mm -> glTF metres for a viewer facing the patient: +X = L, +Y = S, +Z = A.
T_LPS_TO_GLTF = np.array(
    [[0.001, 0.0, 0.0, 0.0], [0.0, 0.0, 0.001, 0.0], [0.0, -0.001, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)

#: Structures drawn without transparency in the scenes, whatever their table alpha.
_OPAQUE = ("urethra", "nvb_left", "nvb_right")


def structure_style(name: str) -> dict:
    """Keyword arguments of :meth:`SceneBuilder.add_mesh` for structure *name* (colour from :mod:`ralpmr.organs`).

    The prostate is a wireframe (what is inside and behind it shows), tumours glow, urethra and
    NVBs are opaque, and the rest keep their table transparency.
    """
    rgba = organ_color(name)
    if name == "prostate":
        return {"color_rgba": rgba[:3] + (1.0,), "wireframe": True}
    if is_tumor(name):
        return {"color_rgba": TUMOR_COLOR, "emissive": TUMOR_EMISSIVE, "roughness": 0.4}
    if name in _OPAQUE:
        rgba = rgba[:3] + (1.0,)
    return {"color_rgba": rgba}


def _drawing_order(k: str) -> tuple[int, str]:
    """Sort key: the prostate, the tumours, opaque structures, then transparent ones."""
    if k == "prostate":
        return (0, k)
    if is_tumor(k):
        return (1, k)
    return (2 if organ_color(k)[3] >= 1.0 or k in _OPAQUE else 3, k)


def _add_structures(sb: SceneBuilder, display: DisplayMeshes, parent: int) -> None:
    for name in sorted(display.meshes, key=_drawing_order):
        V, F = display.meshes[name]
        nid = sb.add_mesh(
            name, V, F, parent=parent, normals=display.normals.get(name), fixed_resolution=True, **structure_style(name)
        )
        sb.set_node_extras(nid, {"organ": name, "display_name": organ_display_name(name)})


def _base_extras(extras: dict | None, kind: str) -> dict:
    out = {"software": f"ralpmr {__version__}", "scene": kind, **(extras or {})}
    out.setdefault("created_utc", time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
    return out


def _as_display(organ_meshes: dict | DisplayMeshes, max_triangles: int = PREOP_DISPLAY_TRIANGLES) -> DisplayMeshes:
    if isinstance(organ_meshes, DisplayMeshes):
        return organ_meshes
    return prepare_display_meshes(organ_meshes, max_triangles=max_triangles)


def _add_endoscope(sb: SceneBuilder, camera_matrix, image_hw: tuple[int, int] | None) -> None:
    K = np.asarray(camera_matrix, dtype=float)
    h, w = image_hw if image_hw is not None else (2 * K[1, 2], 2 * K[0, 2])
    if K.shape != (3, 3) or not (h > 0 and w > 0 and K[1, 1] > 0):
        raise ValueError("camera_matrix must be a 3x3 camera matrix (and the image size known)")
    yfov = 2.0 * np.arctan2(h / 2.0, K[1, 1])
    # Top level, unscaled: the `camera` root sends OpenCV +z and -y where glTF cameras look (-Z, +Y up).
    cam = sb.add_camera("endoscope", yfov, w / h, znear=0.001, zfar=2.0)
    # glTF cameras are centred: K lets a viewer match the overlay exactly (off-centre principal point).
    frame = "left camera centre, looking along OpenCV +z"
    sb.set_node_extras(cam, {"K": K.tolist(), "image_size": [int(w), int(h)], "frame": frame})


def build_capture_scene(
    organ_meshes: dict | DisplayMeshes,
    T_mri_to_camera,
    surface=None,
    extras: dict | None = None,
    *,
    camera_matrix,
    image_size=None,
) -> SceneBuilder:
    """The intra-operative scene in the left camera frame.

    Parameters
    ----------
    organ_meshes : DisplayMeshes or dict
        The pre-op structures in patient LPS mm: their display meshes (:func:`prepare_display_meshes`),
        or the models as ``organ -> (vertices (N, 3), faces (M, 3))``, brought to display resolution here.
    T_mri_to_camera : (4, 4) array
        Patient LPS mm -> left camera mm, carried by the ``preop`` node (the models stay in MRI mm).
    surface : tuple, optional
        ``(vertices (N, 3) camera mm, faces (M, 3), uv (N, 2), image)``: the stereo surface,
        textured with the left image (an RGB array or its PNG/JPEG file bytes).
    extras : dict, optional
        Case id, capture id, time, ...; patient-identifying keys are dropped.
    camera_matrix : (3, 3) array
        Left camera intrinsics, for the ``endoscope`` glTF camera (every capture scene has it).
    image_size : (width, height), optional
        The left image size in pixels (default: the surface image's, else twice the principal point).

    Returns
    -------
    SceneBuilder
        Call ``.to_glb()`` (125k-triangle budget by default).  The node tree is in
        ``docs/scene.md``.
    """
    T = _checked_pose(T_mri_to_camera)
    display = _as_display(organ_meshes)
    sb = SceneBuilder(_base_extras(extras, "capture"))
    root_extras = {
        "frame": "left camera (OpenCV x right, y down, z forward), mm",
        "to_gltf": "diag(0.001, -0.001, -0.001): metres, y up, -z forward",
    }
    root = sb.add_node("camera", matrix=T_CAMERA_TO_GLTF, extras=root_extras)
    preop = sb.add_node("preop", parent=root, extras={"frame": "MRI (DICOM LPS), mm"})
    set_capture_pose(sb, T)
    _add_structures(sb, display, preop)
    image_hw = None
    if surface is not None:
        try:
            V, F, uv, image = surface
        except (TypeError, ValueError):
            raise ValueError("surface must be (vertices, faces, uv, image_rgb)") from None
        if len(np.asarray(F)):
            sid = sb.add_textured_mesh("stereo_surface", V, F, uv, image, parent=root)
            sb.set_node_extras(sid, {"frame": "left camera mm", "texture": "left image"})
        image_hw = image_size_of(image)
    if image_size is not None:
        image_hw = (int(image_size[1]), int(image_size[0]))
    _add_endoscope(sb, camera_matrix, image_hw)
    return sb


def _checked_pose(T_mri_to_camera) -> np.ndarray:
    T = np.asarray(T_mri_to_camera, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"T_mri_to_camera must be a finite 4x4 matrix, got shape {T.shape}")
    return T


def set_capture_pose(sb: SceneBuilder, T_mri_to_camera) -> None:
    """Put the pre-op structures of a capture scene at *T_mri_to_camera* (the ``preop`` node's matrix and extras).

    A scene encoded (:meth:`SceneBuilder.prepare`) before the registration ends gets its pose so.
    """
    T = _checked_pose(T_mri_to_camera)
    preop = sb.node_id("preop")
    sb.set_node_matrix(preop, T)
    sb.set_node_extras(preop, {"T_mri_to_camera": T.tolist()})


def build_planning_scene(organ_meshes: dict | DisplayMeshes, extras: dict | None = None) -> SceneBuilder:
    """The pre-operative scene: the structures in patient LPS mm, same look as the capture scene.

    The top-level node ``mri`` carries :data:`T_LPS_TO_GLTF`; its child ``preop`` holds one node
    per structure, at display resolution (the whole 125k budget when given the models).
    """
    display = _as_display(organ_meshes, DEFAULT_MAX_TRIANGLES)  # no stereo surface: the whole budget
    sb = SceneBuilder(_base_extras(extras, "planning"))
    root_extras = {"frame": "MRI (DICOM LPS), mm", "to_gltf": "+X = left, +Y = superior, +Z = anterior, metres"}
    root = sb.add_node("mri", matrix=T_LPS_TO_GLTF, extras=root_extras)
    preop = sb.add_node("preop", parent=root)
    _add_structures(sb, display, preop)
    return sb
