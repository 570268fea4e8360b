"""Show what scene understanding kept out of the registration: masked regions in overlay and scene."""

from __future__ import annotations

import numpy as np

from ..geometry import finite_rows

#: Display colour (RGB 0–255) per mask name of :class:`ralpmr.stereo.segment.SceneMasks`.  Instrument and fat
#: keep clear of the outlined structures' colours (``ralpmr.organs``): the instrument's light blue was the right
#: bundle's, and the fat's yellow the prostate's.
MASK_COLOURS = {
    "instrument": (40, 220, 150),
    "fat": (190, 100, 255),
    "blood": (200, 0, 60),
    "smoke": (200, 200, 200),
    "specular": (255, 255, 255),
    "deformed": (255, 120, 200),  # tissue near the instruments' jaws: seen, not fitted
}


def tint_masked_regions(
    overlay_rgb: np.ndarray, masks, names=tuple(MASK_COLOURS), alpha: float = 0.35
) -> tuple[np.ndarray, list[str]]:
    """Tint and outline the masked regions of an overlay image: ``(new image, the masks shown)``.

    Parameters
    ----------
    overlay_rgb
        (H, W, 3) uint8 overlay (or the left image).
    masks
        :class:`ralpmr.stereo.segment.SceneMasks` (boolean (H, W) attributes named as :data:`MASK_COLOURS`).
    names
        The masks to tint, always in :data:`MASK_COLOURS` order, so that tinting some now and the
        rest later (``deformed``, after the registration) draws the same image as all at once.
    alpha
        Tint opacity.
    """
    import cv2

    out = np.array(overlay_rgb, dtype=np.uint8, copy=True)
    shown = []
    for name in (n for n in MASK_COLOURS if n in names):
        m = getattr(masks, name, None)
        if m is None or not np.any(m):
            continue
        m = np.asarray(m, bool)
        if m.shape != out.shape[:2]:
            continue
        shown.append(name)
        colour = MASK_COLOURS[name]
        region = out[m].astype(np.float32)
        out[m] = np.round(region * (1 - alpha) + np.asarray(colour, np.float32) * alpha).astype(np.uint8)
        contours, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(
            out, contours, -1, tuple(int(c) for c in colour), max(1, out.shape[1] // 640), lineType=cv2.LINE_AA
        )
    return out, shown


def label_masked_regions(out: np.ndarray, shown: list[str]) -> None:
    """Write "masked (not fitted): …" with the masks *shown* in the bottom-left corner of *out* (in place).

    Each mask's name is written in its tint's colour: the key to the tints.
    """
    import cv2

    if not shown:
        return
    h, w = out.shape[:2]
    scale = max(0.4, w / 1800.0)
    white = (255, 255, 255)
    pieces = [("masked (not fitted): ", white)]
    for i, name in enumerate(shown):
        pieces += [(", ", white)] if i else []
        pieces.append((name, MASK_COLOURS.get(name, white)))
    font, thick = cv2.FONT_HERSHEY_SIMPLEX, max(1, int(round(scale * 2)))
    # A darkened box behind the text, as the legend: OpenCV 5 fonts widen with the stroke, so an outline misaligns.
    (tw, th), base = cv2.getTextSize("".join(t for t, _ in pieces), font, scale, thick)
    x0, y1 = 4, h - 4
    box = out[max(0, y1 - th - base - 12) : y1, x0 : min(w, x0 + tw + 12)]
    box[:] = (box.astype(np.float32) * 0.45).astype(np.uint8)
    x = x0 + 6
    for text, colour in pieces:
        cv2.putText(out, text, (x, y1 - base - 6), font, scale, tuple(int(c) for c in colour), thick, cv2.LINE_AA)
        x += cv2.getTextSize(text, font, scale, thick)[0][0]


def add_masked_points(scene_builder, points_cam: np.ndarray) -> int | None:
    """Add the stereo points kept out of the fit (left camera mm) as a point cloud under the ``camera`` node (0)."""
    pts = np.asarray(points_cam, dtype=float).reshape(-1, 3)
    pts = pts[finite_rows(pts)]
    if not len(pts):
        return None
    colours = np.tile(np.asarray(MASK_COLOURS["instrument"], np.uint8), (len(pts), 1))
    nid = scene_builder.add_points("masked_points", pts, colours, parent=0)
    content = "stereo points masked out of the registration (instruments, fat, speculars, blood, smoke)"
    scene_builder.set_node_extras(nid, {"frame": "left camera mm", "content": content})
    return nid


__all__ = ["MASK_COLOURS", "tint_masked_regions", "label_masked_regions", "add_masked_points"]
