"""ROI name → organ mapping: synonyms, case-insensitivity, tumour numbering, case.json overrides."""

from __future__ import annotations

import pytest

from ralpmr.errors import InputDataError
from ralpmr.io.rois import map_rois, organ_for_roi


@pytest.mark.parametrize("name, organ", [
    ("Prostate", "prostate"), ("PROSTATE", "prostate"), ("ctv_prostate", "prostate"),
    ("Bladder", "bladder"), ("SeminalVesicles", "seminal_vesicles"), ("Seminal Vesicles", "seminal_vesicles"),
    ("Rectum", "rectum"), ("Urethra", "urethra"), ("NVB_L", "nvb_left"), ("nvb-r", "nvb_right"),
    ("Left NVB", "nvb_left"), ("Lesion1", "tumor_1"), ("lesion 2", "tumor_2"), ("Tumour_3", "tumor_3"),
    ("GTV", "tumor_1"), ("GTV_tumour_1", "tumor_1"), ("Index lesion", "tumor_1"), ("prostate_gland", "prostate"),
    ("NVB links", "nvb_left"), ("Tumor Bed", None), ("CTV", None), ("1", None), ("BODY", None), ("Heart", None), ("Isocenter 1", None),
])
def test_synonyms(name, organ):
    assert organ_for_roi(name) == organ


def test_case_json_overrides_the_table():
    roi_map = {"CTV1": "prostate", "rectum": "ignore", "blob": "tumor_2"}
    assert organ_for_roi("ctv1", roi_map) == "prostate"
    assert organ_for_roi("Rectum", roi_map) is None
    assert organ_for_roi("Blob", roi_map) == "tumor_2"


def test_grouping_unions_and_numbers_unnumbered_tumours():
    names = ["PZ", "TZ", "Bladder", "Lesion", "Tumor", "Lesion3", "BODY"]
    groups = map_rois(names, {"PZ": "prostate", "TZ": "prostate"})
    assert groups["prostate"] == ["PZ", "TZ"]
    assert groups["bladder"] == ["Bladder"]
    assert groups["tumor_3"] == ["Lesion3"]
    assert groups["tumor_1"] == ["Lesion"] and groups["tumor_2"] == ["Tumor"]
    assert "BODY" not in str(groups)


def test_unknown_organ_in_roi_map_is_an_error():
    with pytest.raises(InputDataError, match="unknown organ 'kidney'"):
        map_rois(["A"], {"A": "kidney"})
