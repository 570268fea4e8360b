"""The capture flow's final state: what the UI's runs list and ``capture --via-server`` read."""

from __future__ import annotations

import pytest

from ralpmr.orchestration import parse_capture_message
from ralpmr_flows.capture import capture_completed_state


def _result(status: str, reason: str = "") -> dict:
    return {
        "capture_id": "20261218T063758.969Z",
        "folder": "/cases/s91/captures/20261218T063758.969Z",
        "registration": {"status": status, "reason": reason},
    }


def test_an_ok_registration_completes_plainly():
    state = capture_completed_state(_result("ok"))
    assert state.type.value == "COMPLETED" and state.name == "Completed"
    assert state.message == "capture 20261218T063758.969Z registration ok"
    assert parse_capture_message(state.message) == ("20261218T063758.969Z", "ok")


def test_a_failed_registration_is_named_in_the_state_and_says_why():
    # it was a green "Completed" in the runs list beside the successes, its reason only in the artifact
    reason = "gland deformed under an instrument: rigid pose unreliable (predicted rotation error 5.2° > 5°)"
    state = capture_completed_state(_result("failed", reason))
    assert state.type.value == "COMPLETED"  # the capture is written: the run did its job
    assert state.name == "Registration failed"
    assert state.message.endswith(reason)
    assert parse_capture_message(state.message) == ("20261218T063758.969Z", "failed")  # the client's reading


def test_a_failed_registration_without_a_reason_says_so():
    assert capture_completed_state(_result("failed")).message.endswith("no reason recorded")


@pytest.mark.parametrize(
    "module, name",
    [
        ("capture", "capture_flow"),
        ("calibrate", "calibrate_flow"),
        ("reprocess", "reprocess_flow"),
        ("train_tooltips", "train_tooltips"),
    ],
)
def test_every_parameter_of_the_run_form_says_what_it_wants(module, name):
    # the UI's Run forms showed bare names (case, left, right, calibration, capture_id, images, board, ...)
    import importlib

    served_flow = getattr(importlib.import_module(f"ralpmr_flows.{module}"), name)
    properties = served_flow.parameters.model_dump()["properties"]
    assert properties and all(p.get("description") for p in properties.values()), properties
