"""Registration of a surgical view (``ralpmr.register.visible``): masking and the visibility failures."""

from __future__ import annotations

import numpy as np
import pytest

from ralpmr.register.synthetic import make_problem
from ralpmr.register.visible import ViewOptions, register_view
from ralpmr.transforms import apply_transform


@pytest.fixture(scope="module")
def problem():
    return make_problem(1, outlier_fraction=0.1)


def _run(P, keep=None, **kw):
    keep = np.ones(len(P["data_points"]), bool) if keep is None else keep
    return register_view(P["model_points"], P["model_normals"], P["data_points"][keep], P["data_pixels"][keep],
                         P["image_size"], P["K"], target_mri=P["tumour_mri"], step_px=4, **kw)


def test_a_view_of_the_gland_registers(problem):
    result, info = _run(problem)
    assert result.status == "ok", result.reason
    assert info["prostate_fraction"] >= 0.10 and info["tissue_fraction"] > info["prostate_fraction"]
    assert result.extras["view"]["prostate_fraction"] == info["prostate_fraction"]


def test_everything_masked_is_prostate_not_visible(problem):
    w, h = problem["image_size"]
    excluded = np.ones((h, w), bool)
    result, info = _run(problem, excluded=excluded)
    assert result.status == "failed" and result.reason.startswith("prostate not visible")
    assert info["n_masked"] == len(problem["data_points"]) and result.confidence == 0.0


def test_masked_points_stay_out_of_the_fit(problem):
    w, h = problem["image_size"]
    excluded = np.zeros((h, w), bool)
    excluded[:, : w // 2] = True
    result, info = _run(problem, excluded=excluded)
    kept = info["keep"]
    assert not kept[problem["data_pixels"][:, 0] < w // 2 - 1].any()
    assert result.n_data_used <= kept.sum()


def test_a_view_of_tissue_without_the_gland_is_prostate_not_visible(problem):
    """Only the tissue around the gland (the gland's own points removed): nothing to fit it to."""
    P = problem
    res_true = np.linalg.norm(P["data_points"] - apply_transform(P["T_true"], P["center_mri"]), axis=1)
    on_gland = res_true < 30.0
    result, _ = _run(P, keep=~on_gland)
    assert result.status == "failed" and "prostate not visible" in result.reason


def test_a_gland_covering_little_of_the_image_fails_with_that_reason(problem):
    P = problem
    front = apply_transform(P["T_true"], P["center_mri"])
    d = P["data_points"]
    keep = np.hypot(d[:, 0] - front[0], d[:, 1] - front[1]) < 12.0  # a small patch of the gland only
    result, info = _run(P, keep=keep, view_options=ViewOptions(min_prostate_fraction=0.10))
    assert info["prostate_fraction"] < 0.10
    assert result.status == "failed"
    assert "prostate covers only" in result.reason or "prostate not visible" in result.reason
