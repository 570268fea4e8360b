"""The train-tooltips flow's task and its error-distribution figure (no Prefect server needed)."""

import cv2
import numpy as np
import pytest

from conftest import shared
from ralpmr.tooltips.evaluate import error_distribution_png


def test_error_distribution_png_draws_one_box_per_method_on_a_log_axis():
    a = np.random.default_rng(0).gamma(2, 3, 200)  # median ≈ 5 px
    png = error_distribution_png({"a": a, "b": [1.0, 2.0, 30.0]})  # median 2 px
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None and img.shape == (360, 340, 3)  # 1.2 + 1.1 in per method, 3.6 in high, 100 dpi
    # matplotlib draws each box's median as an orange (#ff7f0e) line: one per method, "a" left of "b"
    rows, cols = np.nonzero(np.all(np.abs(img.astype(int) - (14, 127, 255)) < 30, axis=2))
    left = cols < (cols.min() + cols.max()) / 2
    assert left.any() and (~left).any()
    assert len(np.unique(rows[left])) == 1 and len(np.unique(rows[~left])) == 1
    # the higher median sits higher in the image (smaller row)
    row_a, row_b = rows[left][0], rows[~left][0]
    assert row_a < row_b
    # medians 5 px and 2 px lie well apart on the log axis
    assert row_b - row_a > 20


def test_a_long_title_stays_inside_a_one_method_figure():
    # the flow's "blocked split: Euclidean error, left and right images" ran off both sides
    title = "blocked split: Euclidean error, left and right images"
    png = error_distribution_png({"pinhole": [1.0, 5.0, 40.0]}, title=title)
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_GRAYSCALE)
    title_band = img[: img.shape[0] // 12]  # above the axes
    dark = np.nonzero(title_band.min(axis=0) < 128)[0]
    assert dark.size and dark.min() > 2 and dark.max() < img.shape[1] - 3  # text, and a margin both sides


@pytest.mark.slow
def test_flow_task_fits_and_scores(tmp_path):
    flows = pytest.importorskip("ralpmr_flows.train_tooltips")
    r = flows.fit_and_score.fn(str(shared("davinci-ar-ds28")), "mlp", "random", small=True, model_dir=str(tmp_path))
    assert r["method"] == "mlp" and r["split"] == "random" and len(r["errors_px"]) == 2 * r["n_test"]
    assert (tmp_path / "mlp-random.npz").exists()
    assert flows.train_tooltips.name == "train-tooltips"
