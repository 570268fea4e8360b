"""Image quality checks: blank, saturated, smeared — and no false alarms on real pairs."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from conftest import shared
from ralpmr.stereo.quality import assess_pair


def _rgb(path):
    return cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)


@pytest.fixture(scope="module")
def liver():
    d = shared("opencas-stereo-liver-ct") / "Stereo_SD_d_complete_22"
    return _rgb(d / "Stereo_SD_d_complete_22_IMG_left.bmp"), _rgb(d / "Stereo_SD_d_complete_22_IMG_right.bmp")


@pytest.mark.parametrize("name,left,right", [
    ("opencas-stereo-liver-ct", "Stereo_SD_d_complete_22/Stereo_SD_d_complete_22_IMG_left.bmp", "Stereo_SD_d_complete_22/Stereo_SD_d_complete_22_IMG_right.bmp"),
    ("hamlyn-stereo-heart-phantom", "f7_dynamic_deint_L_0100.png", "f7_dynamic_deint_R_0100.png"),
    # large plain walls in both views: plain, not smeared
    ("middlebury-motorcycle-skimage", "motorcycle_left.png", "motorcycle_right.png"),
    ("laparoscope-stereo-chessboard-14x10", "left/left-798.png", "right/right-798.png"),
])
def test_real_pairs_raise_no_warning(name, left, right):
    d = shared(name)
    warnings, details = assess_pair(_rgb(d / left), _rgb(d / right))
    assert warnings == [], details


def test_blank_and_saturated(liver):
    left, right = liver
    w, d = assess_pair(np.full_like(left, 3), right)
    assert w == ["image_blank"] and d["left"]["blank"] and not d["right"]["blank"]
    w, d = assess_pair(left, np.full_like(right, 255))
    assert "image_saturated" in w and d["right"]["saturated_fraction"] == 1.0


def test_smear_on_one_lens(liver):
    left, right = liver
    blob = np.zeros(left.shape[:2], np.float32)
    cv2.circle(blob, (360, 288), 160, 1.0, -1)
    blob = cv2.GaussianBlur(blob, (0, 0), 30)[..., None]
    blurred = cv2.GaussianBlur(right.astype(np.float32), (0, 0), 15)
    smeared = blurred * blob * 0.5 + np.array([110, 15, 10]) * blob * 0.5 + right * (1 - blob)
    smeared = np.clip(smeared + np.random.default_rng(0).normal(0, 2, right.shape), 0, 255).astype(np.uint8)
    w, d, masks = assess_pair(left, smeared, return_masks=True)
    assert w == ["image_smeared"] and d["right"]["smeared"] and not d["left"]["smeared"]
    assert masks["left"] is None and masks["right"].shape == right.shape[:2]
    assert masks["right"][288, 360] and not masks["right"][20, 20]
