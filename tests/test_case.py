import pytest

from ralpmr.case import open_case
from ralpmr.errors import CaseError


def test_missing_empty_and_not_a_case(tmp_path):
    with pytest.raises(CaseError, match="no such case folder"):
        open_case(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CaseError, match="empty"):
        open_case(tmp_path / "empty")
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("x")
    with pytest.raises(CaseError, match="not a case folder"):
        open_case(tmp_path / "other")


def test_requirements_and_case_json(tmp_path):
    c = tmp_path / "c"
    (c / "mri").mkdir(parents=True)
    (c / "case.json").write_text('{"display_name": "Test", "roi_map": {"Prost": "prostate"}}')
    case = open_case(c)
    assert case.display_name == "Test" and case.roi_map == {"Prost": "prostate"}
    with pytest.raises(CaseError, match="no MRI"):
        open_case(c, need=("mri",))
    with pytest.raises(CaseError, match="ralpmr preop"):
        open_case(c, need=("preop",))
    with pytest.raises(CaseError, match="calibration"):
        open_case(c, need=("calibration",))
    (c / "case.json").write_text("{oops")
    with pytest.raises(CaseError, match="case.json"):
        open_case(c)
