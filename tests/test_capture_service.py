"""What the warm capture service tells about a run a dead ``ralpmr serve`` left behind."""

from __future__ import annotations

import json

from ralpmr_flows.capture_service import CRASH_AFTER_WRITE_MESSAGE, served_capture

RUN = "768d1633-fd25-4911-985d-70e3a552a828"


def _capture(captures, name, flow_run_id=None, text=None):
    folder = captures / name
    folder.mkdir(parents=True)
    doc = {"status": "ok", "served": {"flow_run_id": flow_run_id}} if flow_run_id else {"status": "ok"}
    (folder / "registration.json").write_text(text if text is not None else json.dumps(doc))
    return folder


def test_the_capture_a_killed_run_had_written_is_found_by_its_run(tmp_path):
    # serve SIGKILLed while the run published its artifacts: the restart said "no capture folder was
    # written" beside the complete capture folder, and a retry made a second one
    captures = tmp_path / "captures"
    _capture(captures, "in-process")  # not served
    _capture(captures, "other-run", "11111111-fd25-4911-985d-70e3a552a828")
    _capture(captures, "broken", text="{")
    _capture(captures, f".killed-mid.partial-{RUN}", RUN)  # a partial folder is never a capture
    assert served_capture(captures, RUN) is None
    written = _capture(captures, "killed-mid", RUN)
    assert served_capture(captures, RUN) == written
    assert str(written) in CRASH_AFTER_WRITE_MESSAGE.format(folder=written)


def test_no_captures_folder_is_no_capture(tmp_path):
    assert served_capture(tmp_path / "missing" / "captures", RUN) is None
