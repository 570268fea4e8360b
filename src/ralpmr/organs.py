"""The structures ralpmr models, with their display colours and modelling method.

Organ keys are the canonical names used in file names (``preop/models/<organ>.ply``),
JSON keys and glTF node names.  Tumours are ``tumor_1``, ``tumor_2``, ...
"""

from __future__ import annotations

#: organ → (RGBA colour 0..1, modelling method, display name)
ORGANS: dict[str, tuple[tuple[float, float, float, float], str, str]] = {
    "prostate": ((0.95, 0.75, 0.30, 1.00), "hybrid", "Prostate"),
    "bladder": ((0.95, 0.90, 0.40, 0.45), "hybrid", "Bladder"),
    "seminal_vesicles": ((0.55, 0.85, 0.45, 0.70), "hybrid", "Seminal vesicles"),
    "rectum": ((0.65, 0.40, 0.30, 0.50), "hybrid", "Rectum"),
    "urethra": ((0.95, 0.95, 0.95, 0.90), "poisson", "Urethra"),
    "nvb_left": ((0.20, 0.45, 1.00, 0.95), "poisson", "Neurovascular bundle (left)"),
    "nvb_right": ((0.20, 0.75, 1.00, 0.95), "poisson", "Neurovascular bundle (right)"),
}

TUMOR_COLOR = (1.0, 0.0, 0.1, 1.0)
#: Emissive (glow) colour of tumours in the 3-D scenes: unmistakable under any lighting.
TUMOR_EMISSIVE = (0.7, 0.0, 0.0)
TUMOR_PREFIX = "tumor_"


def is_tumor(organ: str) -> bool:
    return organ.startswith(TUMOR_PREFIX)


def organ_color(organ: str) -> tuple[float, float, float, float]:
    """RGBA colour of *organ* (tumours are all bright red)."""
    if is_tumor(organ):
        return TUMOR_COLOR
    return ORGANS.get(organ, ((0.7, 0.7, 0.7, 0.8), "hybrid", organ))[0]


def organ_method(organ: str) -> str:
    """``"hybrid"`` (ESQ+RBF) for glands, organs and tumours, ``"poisson"`` for tubular/vascular ones."""
    if is_tumor(organ):
        return "hybrid"
    return ORGANS.get(organ, (None, "poisson", organ))[1]


def organ_display_name(organ: str) -> str:
    if is_tumor(organ):
        return f"Tumour {organ[len(TUMOR_PREFIX) :]}"
    return ORGANS.get(organ, (None, None, organ))[2]
