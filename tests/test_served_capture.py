"""``ralpmr.served_capture``: the client side of a served capture (the parts of its round trip)."""

from __future__ import annotations

import json
import time

import pytest

from ralpmr.errors import RalpmrError
from ralpmr.orchestration import CAPTURE_COMPLETE_FAILED_MESSAGE
from ralpmr.served_capture import (PARTS, ServedResult, _answer_from_failed_run, _check_folder, process_start_time,
                                    served_parts)


def test_process_start_is_before_now_and_after_boot():
    start = process_start_time()
    if start is None:
        pytest.skip("no /proc on this system")
    assert start <= time.time() + 0.02
    assert time.time() - start < 24 * 3600  # this test process started today, not at the epoch


def test_parts_follow_the_marks_in_order_and_skip_what_is_unknown():
    marks = {
        "process_start": 100.0,
        "client_start": 100.1,
        "accepted": 100.15,
        "requested": 100.14,
        "claimed": 100.16,
        "pipeline_start": 100.3,
        "written": 101.3,
        "seen": 101.31,
        "exit": 101.32,
    }
    parts = served_parts(marks)
    assert list(parts) == [f"{name}_s" for name, _, _ in PARTS]
    assert parts["pipeline_s"] == pytest.approx(1.0) and parts["notify_s"] == pytest.approx(0.01)
    assert sum(parts.values()) == pytest.approx(marks["exit"] - marks["process_start"] + 0.01)  # claim starts at
    # "requested", 10 ms before "accepted": the request's answer overlaps the claim
    assert served_parts({"client_start": 1.0, "accepted": 1.5}) == {"request_s": 0.5}


def test_a_ready_capture_takes_its_status_from_registration_json(tmp_path):
    (tmp_path / "registration.json").write_text(json.dumps({"status": "failed"}))
    res = ServedResult("id", "run", "READY", folder=tmp_path, status="ok")
    _check_folder(res)
    assert res.status == "failed"  # the capture's own file is the truth, not the event


def test_a_ready_capture_that_is_not_on_this_filesystem_is_one_clear_error(tmp_path):
    res = ServedResult("id", "brave-run", "READY", folder=tmp_path / "elsewhere")
    with pytest.raises(RalpmrError, match="brave-run said its capture is ready.*registration.json"):
        _check_folder(res)


def test_a_run_that_failed_after_its_capture_was_complete_still_answers(tmp_path):
    """Its FAILED state can reach the client before its ready event: the message names the capture."""
    msg = CAPTURE_COMPLETE_FAILED_MESSAGE.format(capture_id="c-2", folder=tmp_path, status="ok", error="OSError: x")
    res = ServedResult("id", "run", "FAILED", msg)
    _answer_from_failed_run(res)
    assert (res.state, res.capture_id, res.folder, res.status) == ("READY", "c-2", tmp_path, "ok")
    failed = ServedResult("id", "run", "FAILED", "left.png: not a PNG file")
    _answer_from_failed_run(failed)
    assert failed.state == "FAILED" and failed.folder is None


def test_the_console_command_imports_no_numpy_opencv_open3d_or_prefect(tmp_path):
    """`capture --via-server` starts in tens of milliseconds: the standard library only (checked with -X importtime)."""
    import socket
    import subprocess
    import sys

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # nothing listens: the command fails fast after its imports
    r = subprocess.run(
        [
            sys.executable,
            "-X",
            "importtime",
            "-m",
            "ralpmr",
            "capture",
            str(tmp_path),
            "--left",
            "l.png",
            "--right",
            "r.png",
            "--via-server",
            "--api-url",
            f"http://127.0.0.1:{port}/api",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 1 and "no Prefect server answers" in r.stderr
    imported = {line.rsplit("|", 1)[1].strip().split(".")[0] for line in r.stderr.splitlines() if "|" in line}
    assert "ralpmr" in imported and "json" in imported  # the check sees the imports at all
    assert not imported & {"numpy", "cv2", "open3d", "prefect", "scipy", "httpx", "pydantic"}, imported
