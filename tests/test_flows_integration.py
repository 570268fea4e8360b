"""End to end through a real Prefect server on 127.0.0.1: watcher → preop, capture deployment, artifacts."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time

import pytest

from ralpmr.orchestration import ServerUnreachable, free_port, run_deployment_and_wait, start_server

pytestmark = pytest.mark.integration


def test_via_server_unreachable_is_a_clear_error_not_a_hang():
    t0 = time.monotonic()
    with pytest.raises(ServerUnreachable, match="no Prefect server answers"):
        run_deployment_and_wait("capture", {}, api_url=f"http://127.0.0.1:{free_port()}/api", timeout_s=5)
    assert time.monotonic() - t0 < 5


@pytest.fixture(scope="module")
def prefect_server(tmp_path_factory):
    home = tmp_path_factory.mktemp("prefect_home")
    old = {k: os.environ.get(k) for k in ("PREFECT_HOME", "PREFECT_API_URL")}
    os.environ["PREFECT_HOME"] = str(home)
    server = start_server(free_port(), home=home)
    os.environ["PREFECT_API_URL"] = server.api_url
    yield server, home
    server.stop()
    for k, v in old.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


def _client(api_url: str):
    """A client of the test's server by its URL: under xdist, Prefect may have read its settings before the
    fixture set ``PREFECT_API_URL``, and ``get_client`` would then start and ask an empty temporary server."""
    from prefect.client.orchestration import SyncPrefectClient

    return SyncPrefectClient(api_url)


def _flow_runs(api_url: str, flow_name: str):
    from prefect.client.schemas.filters import FlowFilter, FlowFilterName

    with _client(api_url) as client:
        return client.read_flow_runs(flow_filter=FlowFilter(name=FlowFilterName(any_=[flow_name])))


def _artifact_keys(api_url: str) -> set[str]:
    with _client(api_url) as client:
        return {a.key for a in client.read_artifacts() if a.key}


def test_serve_watch_preop_then_capture_through_deployments(prefect_server, phantom_dir, tmp_path):
    server, home = prefect_server
    cases = tmp_path / "cases"
    demo = cases / "demo"
    shutil.copytree(phantom_dir / "case", demo)
    shutil.copytree(phantom_dir / "truth", demo / "truth")
    env = dict(os.environ, PREFECT_HOME=str(home), PREFECT_API_URL=server.api_url)
    env.pop("PREFECT_LOGGING_LEVEL", None)  # the run's INFO lines are checked below, whatever ran before
    port = int(server.api_url.rsplit(":", 1)[1].split("/")[0])
    serve_log = open(tmp_path / "serve.log", "wb")
    proc = subprocess.Popen([sys.executable, "-m", "ralpmr", "serve", "--cases", str(cases), "--port", str(port),
                             "--settle-s", "1"], env=env, stdout=serve_log, stderr=subprocess.STDOUT,
                            stdin=subprocess.DEVNULL, start_new_session=True)
    try:
        # the watcher sees a case without pre-op and starts the preop deployment by itself
        deadline = time.monotonic() + 240
        state = None
        while time.monotonic() < deadline:
            assert proc.poll() is None, (tmp_path / "serve.log").read_text()[-3000:]
            runs = _flow_runs(server.api_url, "preop")
            if runs and runs[0].state and runs[0].state.is_final():
                state = runs[0].state
                break
            time.sleep(2)
        assert state is not None, "preop never finished: " + (tmp_path / "serve.log").read_text()[-3000:]
        assert state.is_completed(), state
        assert (demo / "preop" / "preop.json").is_file()
        assert len(_flow_runs(server.api_url, "preop")) == 1  # once per change
        # the run's "View at" log line opens the UI the server serves (it named the old one at / on 3.9)
        from ralpmr.orchestration import ui_url_for

        view_at = f"View at {ui_url_for(server.api_url)}/runs/flow-run/{runs[0].id}"
        assert view_at in (tmp_path / "serve.log").read_text(), (tmp_path / "serve.log").read_text()[-3000:]

        result = run_deployment_and_wait(
            "capture", {"case": str(demo), "left": str(demo / "intraop" / "left.png"),
                        "right": str(demo / "intraop" / "right.png"), "capture_id": "via-server"},
            api_url=server.api_url, timeout_s=240)
        assert result["state"] == "COMPLETED", (tmp_path / "serve.log").read_text()[-3000:]
        assert (demo / "captures" / "via-server" / "scene.glb").is_file()
        keys = _artifact_keys(server.api_url)
        assert {"preop-demo", "capture-demo", "capture-timings-demo"} <= keys, keys

        # the UI's other deployments: a missing folder fails the run with the error's own line
        missing = str(tmp_path / "no-such-folder")
        for name, parameters, says in (
            ("calibrate", {"images": missing, "board": "9x6", "square_mm": 5}, "calibration image folder not found"),
            ("reprocess", {"cases": [missing]}, "no such case folder"),  # it completed, with an empty table
            ("train-tooltips", {"data": missing, "small": True}, "not a folder"),
        ):
            result = run_deployment_and_wait(name, parameters, api_url=server.api_url, timeout_s=240)
            assert result["state"] == "FAILED", (name, result)
            assert result["message"].startswith(missing) and says in result["message"], (name, result)
    finally:
        try:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(timeout=5)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)


def test_bad_input_fails_the_capture_flows_check_at_once_without_a_retry(prefect_server, viewer_cases, tmp_path):
    # the check's retry (for a file system that hiccups) re-ran bad input too: the line came 1 s late, logged twice
    from prefect.client.schemas.filters import TaskRunFilter, TaskRunFilterFlowRunId
    from prefect.settings import PREFECT_API_URL, temporary_settings

    from ralpmr_flows.capture import capture_flow

    server, _ = prefect_server
    case = viewer_cases / "demo"  # only read: the check fails before any capture starts
    missing = str(tmp_path / "no_such_left.png")
    with temporary_settings(updates={PREFECT_API_URL: server.api_url}):
        state = capture_flow(str(case), missing, str(case / "intraop" / "right.png"), return_state=True)
    assert state.is_failed() and state.message == f"{missing}: image not found"
    deadline = time.monotonic() + 30  # task runs reach the server as events
    runs = []
    while time.monotonic() < deadline and not (runs and runs[0].state and runs[0].state.is_final()):
        with _client(server.api_url) as client:
            flt = TaskRunFilter(flow_run_id=TaskRunFilterFlowRunId(any_=[state.state_details.flow_run_id]))
            runs = [r for r in client.read_task_runs(task_run_filter=flt) if r.name.startswith("check_inputs")]
        time.sleep(0.2)
    assert len(runs) == 1 and runs[0].state.is_failed(), runs
    assert runs[0].run_count == 1  # not retried


def test_an_unreadable_image_fails_the_capture_run_with_one_line_in_its_logs_not_a_traceback(
    prefect_server, viewer_cases, tmp_path
):
    # the capture task's failure was logged with its traceback (the serve terminal, the run's logs in the UI)
    from prefect.client.schemas.filters import LogFilter, LogFilterFlowRunId
    from prefect.settings import PREFECT_API_URL, temporary_settings

    from ralpmr_flows.capture import capture_flow

    server, _ = prefect_server
    case = viewer_cases / "demo"  # only read: the images are refused before any capture is written
    garbage = tmp_path / "left.png"
    garbage.write_bytes(os.urandom(1000))
    with temporary_settings(updates={PREFECT_API_URL: server.api_url}):
        state = capture_flow(str(case), str(garbage), str(case / "intraop" / "right.png"), return_state=True)
    assert state.is_failed() and state.message.startswith(f"{garbage}: unreadable image")
    logs, deadline = [], time.monotonic() + 30  # logs reach the server in batches
    while time.monotonic() < deadline and not any("Task run failed" in log.message for log in logs):
        with _client(server.api_url) as client:
            flt = LogFilter(flow_run_id=LogFilterFlowRunId(any_=[state.state_details.flow_run_id]))
            logs = client.read_logs(log_filter=flt)
        time.sleep(0.3)
    failed = [log.message for log in logs if "Task run failed" in log.message]
    assert failed and "unreadable image" in failed[0], [log.message for log in logs]
    assert not [log.message for log in logs if "Traceback" in log.message]
