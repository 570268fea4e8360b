"""flows/reprocess.py: which captures `ralpmr reprocess` re-runs."""

from __future__ import annotations

from ralpmr_flows.reprocess import list_captures


def _capture(case, name, complete=True):
    folder = case / "captures" / name
    folder.mkdir(parents=True)
    if complete:
        (folder / "registration.json").write_text("{}")


def test_only_complete_captures_that_are_not_re_runs_are_listed(tmp_path):
    case = tmp_path / "case"
    _capture(case, "20261217T101010.000Z")
    _capture(case, "lm")
    _capture(case, "20261217T101010.000Z.re-20261217T111111.000Z")  # an earlier `ralpmr reprocess`
    _capture(case, "20261217T121212.000Z", complete=False)  # interrupted: no registration.json
    _capture(case, ".20261217T131313.000Z.partial")
    listed = [capture for _, capture in list_captures([str(case)])]
    assert listed == [str((case / "captures" / n).resolve()) for n in ("20261217T101010.000Z", "lm")]
