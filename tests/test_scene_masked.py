"""Masked regions in the overlay and the scene (``ralpmr.scene.masked``)."""

from __future__ import annotations

import numpy as np

from ralpmr.scene.builder import SceneBuilder
from ralpmr.scene.glb import read_glb
from ralpmr.scene.masked import (
    MASK_COLOURS,
    add_masked_points,
    label_masked_regions,
    tint_masked_regions,
)


class _Masks:
    def __init__(self, h, w):
        self.instrument = np.zeros((h, w), bool)
        self.fat = np.zeros((h, w), bool)
        self.instrument[10:30, 10:60] = True
        self.fat[50:70, 40:90] = True


def test_overlay_tints_each_masked_class_and_leaves_the_rest():
    img = np.full((100, 120, 3), 100, np.uint8)
    m = _Masks(100, 120)
    out, shown = tint_masked_regions(img, m)
    assert shown == ["instrument", "fat"]
    inner = out[15:25, 15:55].reshape(-1, 3).astype(int)
    expect = np.round(100 * 0.65 + np.asarray(MASK_COLOURS["instrument"]) * 0.35)
    assert np.allclose(np.median(inner, axis=0), expect, atol=1)
    expect_fat = np.round(100 * 0.65 + np.asarray(MASK_COLOURS["fat"]) * 0.35)
    assert np.allclose(out[60, 60], expect_fat, atol=1)
    assert np.array_equal(out[90:, :], img[90:, :])  # outside the masks: untouched
    assert np.array_equal(img, np.full_like(img, 100))  # input not modified


def test_tinting_in_two_steps_draws_the_same_image():
    """A capture tints the scene masks before its pose, ``deformed`` after it: the same overlay."""
    img = np.random.default_rng(3).integers(0, 255, (100, 120, 3), dtype=np.uint8)
    m = _Masks(100, 120)
    m.deformed = np.zeros((100, 120), bool)
    m.deformed[20:60, 30:50] = True  # overlaps both
    first, shown = tint_masked_regions(img, m, ("instrument", "fat"))
    second, more = tint_masked_regions(first, m, ("deformed",))
    label_masked_regions(second, shown + more)
    assert shown + more == ["instrument", "fat", "deformed"]
    at_once, all_shown = tint_masked_regions(img, m)
    label_masked_regions(at_once, all_shown)
    assert np.array_equal(second, at_once) and not np.array_equal(at_once, first)


def test_masked_points_go_into_the_scene_as_a_point_cloud():
    sb = SceneBuilder({})
    root = sb.add_node("camera")
    assert root == 0 and add_masked_points(sb, np.empty((0, 3))) is None
    add_masked_points(sb, np.array([[0.0, 0.0, 50.0], [1.0, 2.0, np.nan], [3.0, 1.0, 60.0]]))
    gltf, _ = read_glb(sb.to_glb())
    node = next(n for n in gltf["nodes"] if n.get("name") == "masked_points")
    mesh = gltf["meshes"][node["mesh"]]
    assert mesh["primitives"][0].get("mode") == 0  # POINTS
    assert gltf["accessors"][mesh["primitives"][0]["attributes"]["POSITION"]]["count"] == 2


def test_the_masked_label_writes_each_name_in_its_tint():
    # the label listed "instrument, fat, …" in white: nothing said which tint was which
    img = np.full((200, 900, 3), 100, np.uint8)
    label_masked_regions(img, ["instrument", "fat"])
    label = img[150:, :]
    for name in ("instrument", "fat"):
        near = np.abs(label.astype(int) - np.asarray(MASK_COLOURS[name])).max(axis=2) < 30
        assert near.sum() > 20, name


def test_the_tints_keep_clear_of_the_outlined_structures_colours():
    # the instrument tint was the right bundle's light blue, the fat's the prostate's yellow
    from ralpmr.organs import ORGANS, TUMOR_COLOR
    from ralpmr.scene.overlay import OUTLINED_STRUCTURES

    outlined = [np.asarray(ORGANS[k][0][:3]) * 255 for k in OUTLINED_STRUCTURES] + [np.asarray(TUMOR_COLOR[:3]) * 255]
    for name in ("instrument", "fat", "deformed"):
        nearest = min(np.abs(np.asarray(MASK_COLOURS[name]) - c).max() for c in outlined)
        assert nearest > 60, name
