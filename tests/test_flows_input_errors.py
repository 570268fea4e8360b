"""Bad input in the served flows: one line, no retry (the capture's live check: ``test_flows_integration.py``)."""

import pytest
from prefect.states import Failed

from ralpmr.errors import InputDataError
from ralpmr_flows._input_errors import retry_unless_bad_input


def test_bad_input_is_not_retried_and_anything_else_is():
    assert not retry_unless_bad_input(None, None, Failed(data=InputDataError("image not found", path="/x.png")))
    assert retry_unless_bad_input(None, None, Failed(data=OSError(5, "Input/output error")))
    assert retry_unless_bad_input(None, None, Failed(message="crashed"))


@pytest.mark.parametrize(
    "module, task", [("capture", "check_inputs"), ("calibrate", "calibrate_task"), ("reprocess", "reprocess_capture")]
)
def test_the_retried_tasks_of_the_served_flows_skip_bad_input(module, task):
    import importlib

    t = getattr(importlib.import_module(f"ralpmr_flows.{module}"), task)
    assert t.retries >= 1 and t.retry_condition_fn is retry_unless_bad_input
