"""Image quality checks that explain a poor reconstruction: blank, saturated or smeared frames.

They run on a small copy of each image (~ 1/4 size) and cost a few milliseconds.

- **blank**: almost no intensity variation (lens cap, lost video signal, black frame).
- **saturated**: a large part of the image is clipped white (light too close or too bright).
- **smeared**: a large region of one image has lost the fine detail that the other
  image still has at the same place — the look of blood or fat on one lens.
  Texture is the local mean of |Laplacian| over a window wider than the disparity
  between the views; a pixel is *smeared* when its texture is below ``smear_ratio``
  × the other image's texture there.  An image is smeared when such pixels cover
  more than ``smeared_fraction`` of it *and* that much more than in the other image.
  Comparing the two views keeps plain scenes (a wall, a smooth organ) from counting
  as smears: they are plain in both.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np


@dataclass
class QualityParams:
    """Thresholds of the checks (fractions of the image unless noted)."""

    blank_std: float = 4.0  #: grey-level std below this → blank
    saturated_level: int = 250  #: grey level counted as clipped
    saturated_fraction: float = 0.25
    smear_ratio: float = 0.35  #: texture below this fraction of the other view's texture → smeared pixel
    texture_floor: float = 1.0  #: grey levels added to both textures (sensor noise floor)
    smeared_fraction: float = 0.08  #: smeared area, and its excess over the other image, above this → smeared
    work_width: int = 320

    def to_dict(self) -> dict:
        return asdict(self)


def _small_gray(rgb: np.ndarray, width: int) -> np.ndarray:
    import cv2

    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY) if rgb.ndim == 3 else rgb
    s = min(1.0, width / gray.shape[1])
    return cv2.resize(gray, None, fx=s, fy=s, interpolation=cv2.INTER_AREA) if s < 1.0 else gray


def _texture(gray: np.ndarray) -> np.ndarray:
    import cv2

    lap = np.abs(cv2.Laplacian(gray.astype(np.float32), cv2.CV_32F, ksize=3))
    # Averaged over ~1/8 of the width: wider than the disparity between the views,
    # so the two texture maps can be compared at the same pixel.
    k = max(3, (gray.shape[1] // 8) | 1)
    return cv2.blur(lap, (k, k))


def assess_pair(
    left_rgb: np.ndarray, right_rgb: np.ndarray, params: QualityParams | None = None, *, return_masks: bool = False
):
    """Run the checks on both images.

    Returns
    -------
    warnings : subset of ``["image_blank", "image_saturated", "image_smeared"]``
    details : per image ``{"std", "saturated_fraction", "smeared_fraction", "blank", "saturated", "smeared"}``
    masks : only with *return_masks*: per image the smeared region (bool, full size) or ``None``
    """
    import cv2

    params = params or QualityParams()
    grays = {"left": _small_gray(left_rgb, params.work_width), "right": _small_gray(right_rgb, params.work_width)}
    textures = {k: _texture(g) for k, g in grays.items()}
    # Clipped and black pixels (outside an endoscope's image circle) have no texture for other reasons.
    usable = {k: (g < params.saturated_level) & (g > 8) for k, g in grays.items()}
    smear_px, fractions = {}, {}
    for side in grays:
        other = "right" if side == "left" else "left"
        ratio = (textures[side] + params.texture_floor) / (textures[other] + params.texture_floor)
        smear_px[side] = (ratio < params.smear_ratio) & usable[side]
        fractions[side] = float(np.mean(smear_px[side]))
    details, warnings, masks = {}, [], {}
    for side, g in grays.items():
        other = "right" if side == "left" else "left"
        std = float(g.std())
        sat = float(np.mean(g >= params.saturated_level))
        blank = std < params.blank_std
        smeared = (
            not blank
            and fractions[side] > params.smeared_fraction
            and fractions[side] - fractions[other] > params.smeared_fraction
        )
        details[side] = {
            "std": std,
            "saturated_fraction": sat,
            "smeared_fraction": fractions[side],
            "blank": bool(blank),
            "saturated": bool(sat > params.saturated_fraction),
            "smeared": bool(smeared),
        }
        for flag in ("blank", "saturated", "smeared"):
            if details[side][flag] and f"image_{flag}" not in warnings:
                warnings.append(f"image_{flag}")
        if return_masks:
            full = left_rgb if side == "left" else right_rgb
            masks[side] = (
                (
                    cv2.resize(
                        smear_px[side].astype(np.uint8), (full.shape[1], full.shape[0]), interpolation=cv2.INTER_NEAREST
                    )
                    > 0
                )
                if smeared
                else None
            )
    return (warnings, details, masks) if return_masks else (warnings, details)
