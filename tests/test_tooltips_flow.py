"""The train-tooltips flow's task and its error-distribution figure (no Prefect server needed)."""

import numpy as np
import pytest

from conftest import shared
from ralpmr.tooltips.evaluate import error_distribution_png


def test_error_distribution_png():
    png = error_distribution_png({"a": np.random.default_rng(0).gamma(2, 3, 200), "b": [1.0, 2.0, 30.0]})
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 1000


@pytest.mark.slow
def test_flow_task_fits_and_scores(tmp_path):
    flows = pytest.importorskip("ralpmr_flows.train_tooltips")
    r = flows.fit_and_score.fn(str(shared("davinci-ar-ds28")), "mlp", "random", small=True, model_dir=str(tmp_path))
    assert r["method"] == "mlp" and r["split"] == "random" and len(r["errors_px"]) == 2 * r["n_test"]
    assert (tmp_path / "mlp-random.npz").exists()
    assert flows.train_tooltips.name == "train-tooltips"
