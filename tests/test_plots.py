"""Report figures: PNG bytes, summary numbers, data URIs."""

from __future__ import annotations

import base64

import cv2
import numpy as np
import pytest

from ralpmr.scene.plots import distance_summary, error_histogram_png, markdown_image, png_data_uri


def decode(png: bytes) -> np.ndarray:
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None
    return img


def test_error_histogram_png():
    rng = np.random.default_rng(0)
    d = np.abs(rng.normal(0.0, 1.5, 5000))
    d[:5] = [np.nan, np.inf, 40.0, 45.0, 50.0]
    png = error_histogram_png(d, title="prostate", width_px=640, height_px=360)
    img = decode(png)
    assert img.shape == (360, 640, 3)
    # Blue histogram bars and the three coloured marker lines are drawn.
    bars = np.all(np.abs(img.astype(int) - (176, 114, 76)) < 8, axis=2).sum()  # #4c72b0 in BGR
    assert bars > 5000
    for bgr in ((82, 78, 196), (82, 132, 221), (104, 168, 85)):  # mean, median, p95 colours
        assert np.all(np.abs(img.astype(int) - bgr) < 10, axis=2).sum() > 50
    # The histogram falls off: more bar pixels in the left third of the plot than in the right.
    cols = np.flatnonzero(np.all(np.abs(img.astype(int) - (176, 114, 76)) < 8, axis=2).any(axis=0))
    heights = np.all(np.abs(img.astype(int) - (176, 114, 76)) < 8, axis=2).sum(axis=0)
    third = (cols.max() - cols.min()) // 3
    assert heights[cols.min() : cols.min() + third].sum() > 3 * heights[cols.max() - third : cols.max()].sum()


def test_distance_summary_numbers():
    d = np.array([0.5, 1.0, 1.5, 2.0, np.nan, 10.0])
    s = distance_summary(d)
    assert s["n"] == 5
    assert s["mean"] == pytest.approx(3.0)
    assert s["median"] == pytest.approx(1.5)
    assert s["p95"] == pytest.approx(np.percentile([0.5, 1, 1.5, 2, 10], 95))
    assert s["max"] == 10.0
    assert np.isnan(distance_summary([])["mean"])


def _bar_pixels(img: np.ndarray) -> int:
    return int(np.all(np.abs(img.astype(int) - (176, 114, 76)) < 8, axis=2).sum())  # #4c72b0 in BGR


def test_empty_inputs_give_a_full_size_figure_without_bars():
    for png in (error_histogram_png([]), error_histogram_png([np.nan])):
        img = decode(png)
        assert img.shape == (400, 720, 3)
        assert _bar_pixels(img) == 0  # nothing to plot: no bars, only the frame and a message
        assert (img.min(axis=2) < 100).sum() > 200  # the title/message text is drawn
    assert _bar_pixels(decode(error_histogram_png([1.0, 2.0, 2.5]))) > 100  # same call with data does draw bars


def test_png_data_uri_roundtrip():
    png = error_histogram_png([1.0])
    uri = png_data_uri(png)
    assert uri.startswith("data:image/png;base64,")
    assert base64.b64decode(uri.split(",", 1)[1]) == png
    md = markdown_image(png, alt="timings [s]")
    assert md.startswith("![timings (s)](data:image/png;base64,")
    with pytest.raises(ValueError, match="not a PNG"):
        png_data_uri(b"GIF89a")
