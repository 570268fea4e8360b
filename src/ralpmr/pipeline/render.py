"""What the surgeon sees for one transform: the capture scene, the overlay and the error histogram.

Shared by the capture and the nudge jobs, so a nudged scene is built exactly as the automatic one.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..io.calibration import StereoCalibration
from ..register.result import INLIER_THRESHOLD_MM
from ..transforms import apply_transform
from .records import Preop

#: image files whose own bytes the scene embeds as its texture (no re-encoding of 1.3 MP)
EMBEDDABLE = (".png", ".jpg", ".jpeg")
#: the scene understanding's masks, tinted before the pose is known (``deformed`` is the registration's)
SCENE_MASKS = ("instrument", "fat", "blood", "smoke", "specular")


def texture_of(left_path: Path, left_rgb, data: bytes | None = None):
    """The left image as the scene's texture: the file's own PNG/JPEG bytes, else *left_rgb* (or its Future's).

    *data* are the file's bytes as decoded, when the caller has them (else the file is read).
    The decoded image is waited for first, so a damaged file is its reader's one line naming
    it, not a texture error from the scene.
    """
    rgb = left_rgb.result() if hasattr(left_rgb, "result") else left_rgb
    if Path(left_path).suffix.lower() in EMBEDDABLE:
        return data if data is not None else Path(left_path).read_bytes()
    return rgb


def overlay_masks(masks) -> dict[str, np.ndarray]:
    """The masks an overlay tints (name → boolean (H, W)), the non-empty ones: what a nudge needs to redraw it."""
    if masks is None:
        return {}
    found = ((name, getattr(masks, name, None)) for name in (*SCENE_MASKS, "deformed"))
    return {name: np.asarray(m, bool) for name, m in found if m is not None and np.any(m)}


def overlay_base(left_rgb, masks=None) -> tuple[np.ndarray, list[str]]:
    """``(image, the masks tinted)``: the left image with the scene masks tinted (*left_rgb* itself without masks)."""
    from ..scene.masked import tint_masked_regions

    if masks is None:
        return np.asarray(left_rgb), []
    return tint_masked_regions(left_rgb, masks, SCENE_MASKS)


def overlay_image(
    left_rgb,
    preop: Preop | None,
    T_mri_to_camera,
    calib: StereoCalibration,
    status: str,
    reason: str,
    masks=None,
    base: tuple[np.ndarray, list[str]] | None = None,
    pool=None,
) -> np.ndarray:
    """The overlay: the pre-op structures the surgeon needs, drawn on the left image (RGB).

    *preop* None draws no structures (a failed registration: the banner says why); *masks*
    tint what scene understanding kept out; *base* is :func:`overlay_base`, when already made.
    """
    from ..scene.masked import label_masked_regions, tint_masked_regions
    from ..scene.overlay import OUTLINED_STRUCTURES, render_overlay

    image, shown = overlay_base(left_rgb, masks) if base is None else base
    deformed_mask = None if masks is None else getattr(masks, "deformed", None)
    if deformed_mask is not None and np.any(deformed_mask):
        image, deformed = tint_masked_regions(image, masks, ("deformed",))  # a new image
        shown = shown + deformed
    elif shown:
        image = image.copy()  # *base* stays as it was
    label_masked_regions(image, shown)
    meshes = {} if preop is None else preop.meshes
    drawn = {
        k: (apply_transform(T_mri_to_camera, V), F)
        for k, (V, F) in meshes.items()
        if k in OUTLINED_STRUCTURES or k.startswith("tumor_")
    }
    return render_overlay(
        image,
        drawn,
        calib.left.K,
        calib.left.dist,
        status=status,
        reason=reason,
        topology=None if preop is None else preop.outline_topology,
        pool=pool,
    )


def unposed_scene(preop: Preop | None, calib: StereoCalibration, surface=None, extras=None):
    """The capture scene before its pose, its meshes encoded; :func:`posed_glb` finishes it.

    *surface* is ``(points, faces, uv, texture)`` of the stereo surface (camera mm) or None.
    """
    from ..scene.rules import build_capture_scene

    scene = build_capture_scene(
        {} if preop is None else preop.scene_meshes,
        np.eye(4),
        surface,
        extras or {},
        camera_matrix=calib.left.K,
        image_size=calib.image_size,
    )
    scene.prepare()
    return scene


def posed_glb(scene, T_mri_to_camera, masked_points=None, extras: dict | None = None) -> bytes:
    """GLB bytes of an :func:`unposed_scene` at *T_mri_to_camera*, with the *masked_points* (camera mm)."""
    from ..scene.masked import add_masked_points
    from ..scene.rules import set_capture_pose

    set_capture_pose(scene, T_mri_to_camera)
    scene.update_extras(extras or {})
    if masked_points is not None and len(masked_points):
        add_masked_points(scene, masked_points)
    return scene.to_glb()


def scene_glb(preop: Preop | None, T_mri_to_camera, calib: StereoCalibration, surface=None, extras=None, masked=None):
    """The capture scene (GLB bytes): :func:`unposed_scene` and :func:`posed_glb` in one call."""
    return posed_glb(unposed_scene(preop, calib, surface, extras), T_mri_to_camera, masked)


def histogram_png(capture_id: str, residuals) -> bytes | None:
    """The error histogram of the points on the gland, or None when there are no residuals."""
    from ..scene.plots import error_histogram_png

    residuals = np.asarray(residuals, dtype=float)
    if not len(residuals):
        return None
    # The points on the gland (as the table's residuals): the tissue around it says nothing about the fit.
    near = np.abs(residuals[np.isfinite(residuals)])
    near = near[near < INLIER_THRESHOLD_MM]
    title = (
        f"Capture {capture_id}: points within {INLIER_THRESHOLD_MM:g} mm of the prostate "
        f"({len(near)} of {len(residuals)})"
    )
    return error_histogram_png(near, title=title, max_mm=INLIER_THRESHOLD_MM)
