"""HSV tip detector and Nelder–Mead threshold optimisation on rendered images with known tips."""

import numpy as np
import pytest

from ralpmr.errors import InputDataError
from ralpmr.tooltips.detect import (DEFAULT_RANGES, HSVRange, detect_tip, detect_tips, hsv_mask,
                                    optimise_thresholds, to_hsv)

cv2 = pytest.importorskip("cv2")


def render(green_xy, red_xy, *, gain=1.0, seed=0, distractor=True, size=(240, 320)):
    """A tissue-coloured frame with a green and a red painted tip (discs) at known pixels.

    ``distractor`` adds a large dark-red tissue patch (a vessel / bleeding) that loose red
    thresholds pick up; ``gain`` scales the illumination.
    """
    rng = np.random.default_rng(seed)
    h, w = size
    yy, xx = np.mgrid[0:h, 0:w]
    shade = 0.85 + 0.15 * np.cos(xx / 37.0 + seed) * np.sin(yy / 29.0)
    img = np.empty((h, w, 3), float)
    img[..., 0], img[..., 1], img[..., 2] = 125 * shade, 135 * shade, 200 * shade  # pink tissue (BGR)
    if distractor:
        cx, cy = (w * 0.25, h * 0.7) if red_xy[0] > w / 2 else (w * 0.75, h * 0.7)
        patch = ((xx - cx) / 30) ** 2 + ((yy - cy) / 18) ** 2 < 1
        img[patch] = (55, 50, 150)  # dark red tissue: hue ~0, saturation ~170, value ~150
    img = np.clip(img + rng.normal(0, 3, img.shape), 0, 255)
    for (x, y), bgr in ((green_xy, (40, 200, 40)), (red_xy, (20, 20, 235))):
        cv2.circle(img, (int(x), int(y)), 6, bgr, -1)
    img = np.clip(img * gain, 0, 255).astype(np.uint8)
    return img


def tip_positions(seed):
    rng = np.random.default_rng(100 + seed)
    return rng.uniform([40, 30], [280, 120]), rng.uniform([40, 30], [280, 120])


def test_detects_both_tips_on_a_clean_frame():
    g, r = (200, 80), (90, 60)
    found = detect_tips(render(g, r, distractor=False))
    assert np.hypot(*np.subtract(found["green"], g)) < 1.0
    assert np.hypot(*np.subtract(found["red"], r)) < 1.0


def test_missing_tip_returns_none():
    img = render((200, 80), (90, 60), distractor=False)
    img[:, :] = (120, 130, 200)
    assert detect_tips(img) == {"green": None, "red": None}


def test_hue_range_wraps_through_zero():
    hsv = np.zeros((1, 3, 3), np.uint8)
    hsv[0, :, 0] = (175, 3, 90)
    hsv[0, :, 1:] = 200
    m = hsv_mask(hsv, HSVRange((170, 100, 100), (10, 255, 255)))
    assert m[0].tolist() == [255, 255, 0]


def test_rejects_non_bgr_images():
    with pytest.raises(InputDataError, match="8-bit BGR"):
        to_hsv(np.zeros((10, 10), np.uint8))


def test_nelder_mead_fixes_thresholds_under_lighting_changes():
    # loose start: the dark-red tissue patch is the largest red blob, so the centroid is wrong
    loose = HSVRange((165, 60, 40), (12, 255, 255))
    gains = [0.65, 0.8, 1.0, 1.15, 1.3, 0.9]
    train_imgs, train_clicks = [], []
    for i, gain in enumerate(gains):
        g, r = tip_positions(i)
        train_imgs.append(render(g, r, gain=gain, seed=i))
        train_clicks.append(r)
    best, info = optimise_thresholds(train_imgs, train_clicks, loose, max_iter=300)
    assert info["initial_error_px"] > 20
    assert info["final_error_px"] < 1.5
    # held-out frames at other illumination levels
    errs = []
    for i, gain in enumerate([0.7, 1.05, 1.25], start=10):
        g, r = tip_positions(i)
        p = detect_tip(render(g, r, gain=gain, seed=i), best)
        assert p is not None
        errs.append(np.hypot(p[0] - r[0], p[1] - r[1]))
    assert max(errs) < 2.0


def test_default_green_range_survives_dim_light():
    g, r = (150, 100), (60, 50)
    p = detect_tip(render(g, r, gain=0.6), DEFAULT_RANGES["green"])
    assert p is not None and np.hypot(p[0] - g[0], p[1] - g[1]) < 1.0
