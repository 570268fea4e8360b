"""Scene understanding (``ralpmr.stereo.segment``): instruments, fat, speculars, blood, smoke."""

from __future__ import annotations

import cv2
import numpy as np

from ralpmr.phantom.surgical import LABEL_VALUES
from ralpmr.stereo.segment import (
    SegmentParams,
    instrument_ends,
    instrument_points,
    instrument_tips,
    mask_iou,
    segment_scene,
)


def _left(d):
    return cv2.cvtColor(cv2.imread(str(d / "case" / "intraop" / "left.png")), cv2.COLOR_BGR2RGB)


def _labels(d):
    return cv2.imread(str(d / "truth" / "labels_left.png"), cv2.IMREAD_GRAYSCALE)


def test_instrument_and_fat_masks_match_the_truth_on_the_surgical_phantom(surgical_dir):
    masks = segment_scene(_left(surgical_dir))
    labels = _labels(surgical_dir)
    assert mask_iou(masks.instrument, labels == LABEL_VALUES["instrument"]) >= 0.9
    assert mask_iou(masks.fat, labels == LABEL_VALUES["fat"]) >= 0.8
    # the exclusion covers what must stay out of the fit, and leaves most of the gland
    assert masks.excluded[labels == LABEL_VALUES["instrument"]].mean() > 0.98
    assert masks.excluded[labels == LABEL_VALUES["organ"]].mean() < 0.2


def test_clean_view_has_no_instruments_or_fat(phantom_dir):
    masks = segment_scene(_left(phantom_dir))
    assert masks.instrument.mean() < 0.005 and masks.fat.mean() < 0.01 and masks.excluded.mean() < 0.05


def _tissue(h=240, w=320, seed=0):
    rng = np.random.default_rng(seed)
    img = np.empty((h, w, 3), np.float32)
    img[...] = (200, 120, 100)
    img *= rng.uniform(0.7, 1.1, (h, w, 1))
    return np.clip(img, 0, 255).astype(np.uint8)


def test_grey_shaft_from_the_border_is_an_instrument_but_a_grey_blob_inside_is_not():
    img = _tissue()
    shaft = np.zeros(img.shape[:2], np.uint8)
    cv2.line(shaft, (0, 200), (170, 110), 1, 30)
    blob = np.zeros_like(shaft)
    cv2.circle(blob, (260, 50), 12, 1, -1)
    img[shaft > 0] = (150, 150, 152)
    img[blob > 0] = (170, 170, 170)
    masks = segment_scene(img, SegmentParams(work_width=0))
    assert mask_iou(masks.instrument, shaft > 0) > 0.9
    assert not masks.instrument[blob > 0].any()


def test_yellow_is_fat_and_dark_red_is_blood():
    img = _tissue(seed=1)
    fat = np.zeros(img.shape[:2], np.uint8)
    cv2.ellipse(fat, (100, 80), (50, 25), 0, 0, 360, 1, -1)
    blood = np.zeros_like(fat)
    cv2.circle(blood, (240, 170), 25, 1, -1)
    img[fat > 0] = (245, 215, 120)
    img[blood > 0] = (90, 8, 12)
    masks = segment_scene(img, SegmentParams(work_width=0))
    assert mask_iou(masks.fat, fat > 0) > 0.85
    assert mask_iou(masks.blood, blood > 0) > 0.8
    assert not masks.instrument.any()


def test_points_in_front_of_the_tissue_next_to_an_instrument():
    h, w = 200, 300
    inst = np.zeros((h, w), bool)
    inst[90:110, :150] = True
    v, u = np.mgrid[0:h:4, 0:w:4]
    px = np.column_stack([u.ravel(), v.ravel()]).astype(float)
    z = np.full(len(px), 80.0)
    edge = (np.abs(px[:, 1] - 100) < 16) & (px[:, 0] < 150) & ~inst[px[:, 1].astype(int), px[:, 0].astype(int)]
    z[edge] = 55.0  # the shaft's disparity spilling over its edge
    pts = np.column_stack([px * z[:, None] / 1000.0, z])
    flagged = instrument_points(pts, px, inst)
    on_mask = inst[px[:, 1].astype(int), px[:, 0].astype(int)]
    assert flagged[on_mask].all() and flagged[edge].all()
    assert not flagged[~on_mask & ~edge].any()


def test_mask_iou():
    a = np.zeros((4, 4), bool)
    assert mask_iou(a, a) == 1.0
    b = a.copy()
    b[:2] = True
    c = a.copy()
    c[1:3] = True
    assert mask_iou(b, c) == 4 / 12


def test_instrument_tips_are_the_ends_farthest_from_the_border():
    mask = np.zeros((400, 640), bool)
    mask[180:200, :300] = True  # a shaft from the left border, tip at x ≈ 300
    mask[250:400, 500:520] = True  # from the bottom border, tip at y ≈ 250
    mask[50:80, 300:330] = True  # a blob not touching the border: no instrument tip
    tips = instrument_tips(mask)
    assert len(tips) == 2
    tips = tips[np.argsort(tips[:, 0])]
    assert abs(tips[0, 0] - 300) < 6 and 180 <= tips[0, 1] <= 200
    assert abs(tips[1, 1] - 250) < 6 and 500 <= tips[1, 0] <= 520
    assert len(instrument_tips(np.zeros((100, 100), bool))) == 0


def test_instrument_ends_give_the_distal_part_measured_back_from_the_tip():
    mask = np.zeros((400, 640), bool)
    mask[180:200, :300] = True
    (tip, distal), = instrument_ends(mask)
    assert abs(tip[0] - 300) < 6
    # distance back from the tip along the shaft: about the x distance from the tip
    np.testing.assert_allclose(distal[:, 2], tip[0] - distal[:, 0], atol=6.0)
    assert distal[:, 2].min() == 0 and distal[:, 2].max() > 280


def _bfs_from_border(region):
    """Reference: 8-connected breadth-first steps from the border pixels of *region* (−1 elsewhere)."""
    from collections import deque

    h, w = region.shape
    dist = np.full(region.shape, -1, int)
    queue = deque()
    for i, j in zip(*np.nonzero(region)):
        if i in (0, h - 1) or j in (0, w - 1):
            dist[i, j] = 0
            queue.append((i, j))
    while queue:
        i, j = queue.popleft()
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                a, b = i + di, j + dj
                if 0 <= a < h and 0 <= b < w and region[a, b] and dist[a, b] < 0:
                    dist[a, b] = dist[i, j] + 1
                    queue.append((a, b))
    return dist


def test_geodesic_steps_from_the_border_are_the_breadth_first_ones():
    from ralpmr.stereo.segment import _geodesic_from_border

    rng = np.random.default_rng(4)
    yy, xx = np.mgrid[:60, :80]
    for _ in range(6):
        region = np.zeros((60, 80), bool)
        for _ in range(3):  # overlapping discs, some at the border, one U-bend or more
            cy, cx, r = rng.integers(0, 60), rng.integers(0, 80), rng.integers(4, 25)
            region |= (yy - cy) ** 2 + (xx - cx) ** 2 < r * r
        region[20:24, 10:70] &= False
        expected = _bfs_from_border(region)
        got = _geodesic_from_border(region)
        if (expected == 0).any():
            np.testing.assert_array_equal(got, expected)
        else:
            assert got is None
    full = np.ones((30, 40), bool)
    np.testing.assert_array_equal(_geodesic_from_border(full), _bfs_from_border(full))


def test_instrument_tips_on_the_surgical_phantom_lie_on_the_instruments(surgical_dir):
    labels = cv2.imread(str(surgical_dir / "truth" / "labels_left.png"), cv2.IMREAD_GRAYSCALE)
    instrument = labels == LABEL_VALUES["instrument"]
    tips = instrument_tips(instrument)
    assert 1 <= len(tips) <= 2
    ij = np.round(tips).astype(int)
    near = cv2.dilate(instrument.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
    assert near[ij[:, 1], ij[:, 0]].all()


def test_pixels_mask_draws_discs_about_the_pixels_inside_the_image():
    from ralpmr.stereo.segment import pixels_mask

    m = pixels_mask(np.array([[10.0, 20.0], [-50.0, 5.0], [99.4, 49.4]]), (50, 100), 2.0)
    assert m.shape == (50, 100) and m[20, 10] and m[20, 12] and not m[20, 13]
    assert m[49, 99] and m.sum() == 17 + 7  # a disc of radius 2 (OpenCV's ellipse), one cut by the corner
