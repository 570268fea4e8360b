"""Registration of a surgical view (``ralpmr.register.visible``): masking and the visibility failures."""

from __future__ import annotations

import numpy as np
import pytest

from ralpmr.register.prior import transform_errors
from ralpmr.phantom.registration_problems import make_problem
from ralpmr.register.visible import ViewOptions, deformed_region, register_view, tissue_under_tips
from ralpmr.stereo.segment import instrument_ends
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


def test_a_warmed_memo_gives_the_same_view_registration_and_is_only_read(problem):
    from ralpmr.pipeline.capture import warm_registration
    from ralpmr.pipeline.records import Preop
    from ralpmr.register import ModelMemo
    from ralpmr.register.visible import warm_view

    class Counting(ModelMemo):
        builds: list = []

        def get(self, key, inputs, build):
            return super().get(key, inputs, lambda: (self.builds.append(key[0]), build())[1])

    memo = Counting()
    warm_view(memo, problem["model_points"], problem["model_normals"])
    assert sorted(memo.builds) == ["context", "image_share", "structures"]
    plain, _ = _run(problem)
    warmed, info = _run(problem, memo=memo)
    assert len(memo.builds) == 3  # every model-only part came from the memo
    assert np.array_equal(warmed.T_mri_to_camera, plain.T_mri_to_camera)
    assert warmed.extras["view"]["prostate_fraction"] == plain.extras["view"]["prostate_fraction"]
    # a pre-op the memo cannot be built for is left to the registration (which reports it)
    bad = Preop(meta={}, meshes={}, points={"prostate": np.zeros((60, 3))}, normals={"prostate": np.zeros((5, 3))})
    assert warm_registration(bad) is bad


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


def _bar_instrument(P):
    """A shaft entering from the left border, its jaws ending in the middle of the image."""
    w, h = P["image_size"]
    mask = np.zeros((h, w), bool)
    mask[h // 2 - 12 : h // 2 + 12, : w // 2] = True
    return mask


def test_the_tissue_under_the_jaws_lies_behind_them_at_the_tissue_depth(problem):
    P = problem
    ends = instrument_ends(_bar_instrument(P))
    assert len(ends) == 1
    tip_px = ends[0][0]
    contacts = tissue_under_tips(P["data_points"], P["data_pixels"], ends, P["K"], jaw_mm=12.0, spacing_mm=2.0)
    proj = P["K"] @ contacts[0]
    np.testing.assert_allclose(proj[:2] / proj[2], tip_px, atol=1e-6)  # on the tip's line of sight
    ring = np.linalg.norm(P["data_pixels"] - tip_px, axis=1) < 80.0
    assert contacts[0, 2] == pytest.approx(np.median(P["data_points"][ring, 2]))
    distal = contacts[1:]
    assert 4 <= len(distal) <= 6 and (distal[:, 0] < contacts[0, 0]).all()  # back along the shaft
    assert 9.0 < np.linalg.norm(distal[-1] - contacts[0]) < 15.0  # the last ~12 mm
    assert len(tissue_under_tips(P["data_points"], P["data_pixels"], [], P["K"])) == 0


def test_deformed_region_is_the_tissue_within_the_radius():
    pts = np.array([[0.0, 0.0, 50.0], [9.0, 0.0, 50.0], [11.0, 0.0, 50.0]])
    np.testing.assert_array_equal(deformed_region(pts, np.array([[0.0, 0.0, 50.0]]), 10.0), [True, True, False])
    assert not deformed_region(pts, np.zeros((0, 3)), 10.0).any()
    assert not deformed_region(pts, pts[:1], 0.0).any()


def test_tissue_near_the_jaws_is_seen_but_not_fitted(problem):
    P = problem
    instrument = _bar_instrument(P)
    off, info0 = _run(P, instrument=instrument, view_options=ViewOptions(deformed_radius_mm=0.0))
    assert info0["n_deformed"] == 0 and len(info0["instrument_contacts"]) >= 5
    assert "deformed_refit" not in off.extras
    result, info = _run(P, instrument=instrument, view_options=ViewOptions(deformed_radius_mm=8.0))
    deformed, keep = info["deformed"], info["keep"]
    assert info["n_deformed"] == deformed.sum() > 0 and not (deformed & keep).any()
    near = deformed_region(P["data_points"], np.asarray(info["instrument_contacts"]), 8.0)
    assert (near | ~deformed).all()  # only tissue within the radius is left out
    assert result.n_data_used <= keep.sum()
    rot = transform_errors(result.T_mri_to_camera, P["T_true"], P["center_mri"])[0]
    assert rot < 3.0  # the undeformed gland still registers without the tissue near the jaws
    # a retraction under the jaws is still possible: the predicted error says so
    assert result.extras["confidence"]["deformation_rotation_deg"] > 0.0
    refit = result.extras["deformed_refit"]
    assert refit["change_deg"] < 5.0 and refit["first_status"] in ("ok", "failed")


def test_a_pose_that_turns_without_the_deformed_tissue_fails_and_says_why(problem):
    strict = ViewOptions(deformed_radius_mm=8.0, max_refit_change_deg=0.0)
    result, _ = _run(problem, instrument=_bar_instrument(problem), view_options=strict)
    assert result.status == "failed"
    assert "when the tissue near the instruments is left out" in result.reason


def test_the_occluding_contour_joins_the_fits_of_a_view_with_instruments(problem):
    result, info = _run(problem, instrument=_bar_instrument(problem))
    assert info["n_deformed"] > 0
    rot, _ = transform_errors(result.T_mri_to_camera, problem["T_true"], problem["center_mri"])
    assert rot < 3.0, result.reason
    assert result.extras["confidence"]["contour_pairs"] > 20
    off, _ = _run(problem, instrument=_bar_instrument(problem), view_options=ViewOptions(contour=False))
    assert "contour_pairs" not in off.extras["confidence"]


def test_a_view_without_instruments_fits_the_surface_alone(problem):
    result, _ = _run(problem)
    assert "contour_pairs" not in result.extras["confidence"]
