"""Fault catalogue — the case folder and bad ids (every command that takes a case or an id).

Each fault: exit code, one message line naming the file (or the id) and the problem, and
every earlier output byte-identical afterwards — in this case and in any other case.
"""

from __future__ import annotations

import json
import os
import shutil

import pytest

from ralpmr.case import check_name, resolve_case
from ralpmr.errors import InputDataError

from .conftest import assert_fault, cli, snapshot


def test_case_missing(tmp_path):
    assert_fault(cli("capture", tmp_path / "nope", "--left", "l.png", "--right", "r.png"), names=tmp_path / "nope",
                 says="no such case folder")


def test_case_is_a_file(tmp_path):
    (tmp_path / "case").write_text("x")
    assert_fault(cli("nudge", tmp_path / "case", "auto"), names=tmp_path / "case", says="not a folder")


def test_case_hidden_folder(fault_case, tmp_path):
    hidden = tmp_path / ".case"
    os.rename(fault_case, hidden)
    before = snapshot(hidden)
    assert_fault(cli("nudge", hidden, "auto", "--translate-mm", "1", "0", "0"), names=hidden, says="hidden",
                 before=before, root=hidden)


def test_case_without_preop(fault_case):
    shutil.rmtree(fault_case / "preop")
    before = snapshot(fault_case)
    assert_fault(cli("capture", fault_case, "--left", fault_case / "intraop" / "left.png", "--right",
                     fault_case / "intraop" / "right.png"), names=fault_case, says="ralpmr preop", before=before,
                 root=fault_case)


def test_case_preop_json_corrupt(fault_case):
    pj = fault_case / "preop" / "preop.json"
    pj.write_text('{"organs": ')
    before = snapshot(fault_case)
    assert_fault(cli("nudge", fault_case, "auto", "--translate-mm", "1", "0", "0"), names=pj, says="not readable JSON",
                 before=before, root=fault_case)


def test_case_preop_model_missing(fault_case):
    model = fault_case / "preop" / "models" / "prostate.ply"
    model.unlink()
    before = snapshot(fault_case)
    assert_fault(cli("nudge", fault_case, "auto", "--translate-mm", "1", "0", "0"), names=model, before=before,
                 root=fault_case)


def test_case_capture_registration_corrupt(fault_case):
    reg = fault_case / "captures" / "auto" / "registration.json"
    target = reg.resolve()
    target.unlink()
    target.write_text("{")
    before = snapshot(fault_case)
    assert_fault(cli("nudge", fault_case, "auto", "--translate-mm", "1", "0", "0"), names=reg, says="not readable JSON",
                 before=before, root=fault_case)


def test_case_use_registration_file_missing(fault_case, tmp_path):
    before = snapshot(fault_case)
    assert_fault(cli("nudge", fault_case, "auto", "--use-registration", tmp_path / "r.json"), names=tmp_path / "r.json",
                 says="not found", before=before, root=fault_case)


def test_case_use_registration_without_transform(fault_case, tmp_path):
    (tmp_path / "r.json").write_text(json.dumps({"T_mri_to_camera": [[1, 0], [0, 1]]}))
    before = snapshot(fault_case)
    assert_fault(cli("nudge", fault_case, "auto", "--use-registration", tmp_path / "r.json"), names=tmp_path / "r.json",
                 says="no valid T_mri_to_camera", before=before, root=fault_case)


def test_case_use_registration_with_a_sheared_transform(fault_case, tmp_path):
    # before: accepted (exit 0), the sheared pose written into the capture and its overlay
    (tmp_path / "r.json").write_text(json.dumps({"T_mri_to_camera": [[1.5, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0],
                                                                     [0, 0, 0, 1]]}))
    before = snapshot(fault_case)
    assert_fault(cli("nudge", fault_case, "auto", "--use-registration", tmp_path / "r.json"), names=tmp_path / "r.json",
                 says="not a rigid or similarity transform", before=before, root=fault_case)


# ------------------------------------------------------------------------------------------ bad ids
@pytest.fixture
def two_cases(fault_case, tmp_path):
    other = tmp_path / "other"
    shutil.copytree(fault_case, other, symlinks=True)
    return fault_case, other


def test_id_nudge_path_into_another_case(two_cases):  # issue #16 row 1
    case, other = two_cases
    before_case, before_other = snapshot(case), snapshot(other)
    bad = "../../other/captures/auto"
    assert (case / "captures" / bad / "registration.json").is_file()  # the path does reach the other case
    assert_fault(cli("nudge", case, bad, "--translate-mm", "5", "0", "0"), names=bad, says="not a plain folder name",
                 before=before_other, root=other)
    assert snapshot(case) == before_case


@pytest.mark.parametrize("bad", ["../x", ".hidden", "a/b", "..", "", "a\\b", "x" * 200])
def test_id_capture_refuses_a_bad_id(bad, fault_case):
    before = snapshot(fault_case)
    assert_fault(cli("capture", fault_case, "--left", fault_case / "intraop" / "left.png", "--right",
                     fault_case / "intraop" / "right.png", "--id", bad),
                 says="capture id .* is not a plain folder name", before=before, root=fault_case)


def test_id_unknown_capture(fault_case):
    before = snapshot(fault_case)
    assert_fault(cli("nudge", fault_case, "nosuch", "--translate-mm", "1", "0", "0"), names=fault_case / "captures",
                 says="no capture 'nosuch'.*auto", before=before, root=fault_case)


def test_id_capture_folder_linking_out_of_the_case(two_cases):
    case, other = two_cases
    os.symlink(other / "captures" / "auto", case / "captures" / "sneaky")
    before_other = snapshot(other)
    assert_fault(cli("nudge", case, "sneaky", "--translate-mm", "1", "0", "0"), names=case / "captures" / "sneaky",
                 says="link out of the case", before=before_other, root=other)


def test_id_existing_capture_is_never_overwritten(fault_case):
    before = snapshot(fault_case)
    assert_fault(cli("capture", fault_case, "--left", fault_case / "intraop" / "left.png", "--right",
                     fault_case / "intraop" / "right.png", "--id", "auto"),
                 names=fault_case / "captures" / "auto", says="never overwritten", before=before, root=fault_case)


def test_id_revert_to_an_entry_that_does_not_exist(fault_case):
    before = snapshot(fault_case)
    assert_fault(cli("nudge", fault_case, "auto", "--revert", "5"), names=fault_case / "captures" / "auto",
                 says="history entry 5 does not exist", before=before, root=fault_case)


@pytest.mark.parametrize("bad", ["..", "../other", "a/b", ".git", "/etc"])
def test_id_case_names_are_checked_by_the_same_validator(bad, tmp_path):
    with pytest.raises(InputDataError, match="case name .* is not a plain folder name"):
        resolve_case(tmp_path, bad)
    with pytest.raises(InputDataError, match="capture id"):
        check_name(bad)
    assert check_name("20261213T071502.123Z-2") == "20261213T071502.123Z-2"


@pytest.mark.parametrize("capture_id", [["--id", "new"], []])
def test_case_captures_is_a_file(capture_id, fault_case):
    # before: `captures/new: capture new already exists (captures are never overwritten)`: mkdir's
    # FileExistsError for the file in the way was read as the id being taken
    shutil.rmtree(fault_case / "captures")
    (fault_case / "captures").write_text("not a folder")
    before = snapshot(fault_case)
    assert_fault(cli("capture", fault_case, "--left", fault_case / "intraop" / "left.png", "--right",
                     fault_case / "intraop" / "right.png", *capture_id),
                 names=fault_case / "captures", says=r"is a file, not a folder\); nothing was saved", before=before,
                 root=fault_case)


@pytest.mark.parametrize("action", [["--translate-mm", "1", "0", "0"], ["--revert", "0"]])
def test_case_capture_registration_with_a_history_that_is_not_a_list(action, fault_case):
    # valid JSON, wrong shape: before, a nudge wrote on (exit 0) and an undo was an AttributeError traceback
    reg = fault_case / "captures" / "auto" / "registration.json"
    target = reg.resolve()
    doc = json.loads(target.read_text())
    target.unlink()
    target.write_text(json.dumps({**doc, "history": "x"}))
    before = snapshot(fault_case)
    assert_fault(cli("nudge", fault_case, "auto", *action), names=reg, says="history must be a list of entries",
                 before=before, root=fault_case)


@pytest.mark.parametrize("history", [[], None])
@pytest.mark.parametrize("action", [["--translate-mm", "1", "0", "0"], ["--revert", "0"]])
def test_case_capture_registration_with_an_empty_history(action, history, fault_case):
    # before: a nudge wrote a revision whose entry 0 was the nudge, so "undo to the automatic result" restored it
    reg = fault_case / "captures" / "auto" / "registration.json"
    target = reg.resolve()
    doc = json.loads(target.read_text())
    doc = {k: v for k, v in doc.items() if k != "history"} if history is None else {**doc, "history": history}
    target.unlink()
    target.write_text(json.dumps(doc))
    before = snapshot(fault_case)
    assert_fault(cli("nudge", fault_case, "auto", *action), names=reg, says="history is empty or missing",
                 before=before, root=fault_case)
