"""scene.images: the PNG writer round-trips through OpenCV's and Pillow's decoders."""

from __future__ import annotations

import io

import cv2
import numpy as np
import pytest
from PIL import Image

from ralpmr.scene.images import encode_png, image_mime, image_size_of


@pytest.mark.parametrize("shape", [(2, 2, 3), (3, 5, 3), (37, 61, 3), (8, 6), (5, 4, 4)])
def test_png_decodes_to_the_same_pixels(shape):
    rgb = np.random.default_rng(sum(shape)).integers(0, 256, shape, dtype=np.uint8)
    expected = rgb if rgb.ndim == 3 else np.repeat(rgb[:, :, None], 3, axis=2)
    expected = expected[:, :, :3]
    data = encode_png(rgb)
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    assert bgr is not None and bgr.shape == expected.shape
    assert np.array_equal(bgr[:, :, ::-1], expected)
    with Image.open(io.BytesIO(data)) as im:  # Pillow checks every chunk's CRC
        im.load()
        assert im.mode == "RGB" and np.array_equal(np.asarray(im), expected)
    assert image_mime(data) == "image/png" and image_size_of(data) == expected.shape[:2]


def test_png_of_a_smooth_image_is_compressed_and_every_level_decodes():
    y, x = np.mgrid[0:256, 0:320]
    rgb = np.stack([x % 256, y % 256, (x + y) % 256], axis=2).astype(np.uint8)
    sizes = []
    for level in (0, 1, 2, 3):
        data = encode_png(rgb, level)
        assert np.array_equal(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1], rgb)
        sizes.append(len(data))
    assert sizes[1] < rgb.nbytes / 10  # the Up filter makes these rows nearly constant


@pytest.mark.parametrize("level", [0, 1, 3])
def test_png_deflated_in_two_halves_decodes_to_the_same_pixels(level):
    """The top half deflated in a pool, the bottom here: one valid zlib stream (decoders check the Adler-32)."""
    import zlib
    from concurrent.futures import ThreadPoolExecutor

    rng = np.random.default_rng(level)
    rgb = np.repeat(rng.integers(0, 256, (97, 1, 3), dtype=np.uint8), 130, axis=1)
    rgb[40:60, 10:90] = rng.integers(0, 256, (20, 80, 3), dtype=np.uint8)
    with ThreadPoolExecutor(1) as pool:
        data = encode_png(rgb, level, pool=pool)
    assert data != encode_png(rgb, level)  # really the two-stream encoding
    assert np.array_equal(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1], rgb)
    with Image.open(io.BytesIO(data)) as im:
        im.load()
        assert np.array_equal(np.asarray(im), rgb)
    idat = data[33 + 8 : -12 - 4]  # after the signature + IHDR and the IDAT header; before its CRC and IEND
    assert len(zlib.decompress(idat)) == 97 * (130 * 3 + 1)
