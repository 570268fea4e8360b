import time

from ralpmr.orchestration import MriWatcher, api_healthy, free_port, mri_signature


def test_signature_changes_with_files(tmp_path):
    mri = tmp_path / "mri"
    mri.mkdir()
    s0 = mri_signature(mri)
    (mri / "a.dcm").write_bytes(b"x")
    s1 = mri_signature(mri)
    (mri / "a.dcm").write_bytes(b"xy")
    assert len({s0, s1, mri_signature(mri)}) == 3


def test_watcher_debounces_and_fires_once_per_change(tmp_path):
    cases = tmp_path / "cases"
    (cases / "old" / "mri").mkdir(parents=True)
    (cases / "old" / "mri" / "s.dcm").write_bytes(b"1")
    (cases / "old" / "preop").mkdir()
    (cases / "old" / "preop" / "preop.json").write_text("{}")
    fired = []
    w = MriWatcher(cases, fired.append, settle_s=2.0)
    w.prime()
    t = 0.0
    assert w.poll_once(t) == []  # an existing, modelled case does not fire
    new = cases / "new" / "mri"
    new.mkdir(parents=True)
    for i in range(3):  # files still being copied: no trigger while it keeps changing
        (new / f"{i}.dcm").write_bytes(b"x" * (i + 1))
        t += 1.0
        assert w.poll_once(t) == []
    t += 1.0
    assert w.poll_once(t) == []
    t += 2.5
    assert w.poll_once(t) == [cases / "new"]
    t += 5
    assert w.poll_once(t) == []  # once per change
    (cases / "old" / "mri" / "s.dcm").write_bytes(b"changed")
    w.poll_once(t + 1)
    assert w.poll_once(t + 4) == [cases / "old"]
    assert fired == [cases / "new", cases / "old"]


def test_unreachable_server_answers_fast():
    t0 = time.monotonic()
    assert not api_healthy(f"http://127.0.0.1:{free_port()}/api", timeout_s=2)
    assert time.monotonic() - t0 < 3


# -- the stdlib REST client of `capture --via-server` --------------------------------------------

import http.server  # noqa: E402
import json  # noqa: E402
import threading  # noqa: E402

import pytest  # noqa: E402

from ralpmr.errors import RalpmrError  # noqa: E402
from ralpmr.orchestration import (CAPTURE_COMPLETE_FAILED_MESSAGE, CAPTURE_MESSAGE, ServerUnreachable,  # noqa: E402
                                  api_request, parse_capture_complete_failed, parse_capture_message, ui_url_for,
                                  wait_for_flow_run)


class _Api:
    """A tiny HTTP server on a free loopback port answering from a script of (status, body)."""

    def __init__(self, answers):
        self.answers = list(answers)
        self.requests = []
        api = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def _answer(self):
                length = int(self.headers.get("Content-Length") or 0)
                api.requests.append((self.command, self.path, self.rfile.read(length) if length else b""))
                status, body = api.answers.pop(0) if len(api.answers) > 1 else api.answers[0]
                data = json.dumps(body).encode()
                self.send_response(status)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

            do_GET = do_POST = _answer

            def log_message(self, *args):
                pass

        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/api"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.httpd.shutdown()
        self.httpd.server_close()


def test_api_request_retries_a_busy_servers_503():
    with _Api([(503, {"exception_message": "Service Unavailable"}), (200, {"id": "x"})]) as api:
        assert api_request(api.url, "POST", "deployments/1/create_flow_run", {"a": 1}) == {"id": "x"}
        assert [r[0] for r in api.requests] == ["POST", "POST"]


def test_api_request_names_a_client_error_without_retrying():
    with _Api([(404, {"detail": "Deployment not found"})]) as api:
        with pytest.raises(RalpmrError, match="HTTP 404.*Deployment not found"):
            api_request(api.url, "GET", "deployments/name/capture/ralpmr")
        assert len(api.requests) == 1


def test_api_request_to_a_closed_port_is_server_unreachable():
    with pytest.raises(ServerUnreachable, match="does not answer"):
        api_request(f"http://127.0.0.1:{free_port()}/api", "GET", "health", retry_s=0)


def test_wait_returns_the_final_state_with_the_flows_message():
    running = {"id": "r", "state": {"type": "RUNNING"}}
    failed = {"id": "r", "state": {"type": "FAILED", "message": "/x/left.png: not an image"}}
    with _Api([(200, running), (200, running), (200, failed)]) as api:
        fr = wait_for_flow_run(api.url, "r", timeout_s=10)
    assert fr["state"]["message"] == "/x/left.png: not an image"


def test_wait_on_a_server_that_goes_away_says_so():
    with _Api([(200, {"id": "r", "state": {"type": "RUNNING"}})]) as api:
        url = api.url
    # the server is gone now (its port closed), as a killed one is
    with pytest.raises(ServerUnreachable, match="stopped answering while flow run r was"):
        wait_for_flow_run(url, "r", timeout_s=10)


def test_capture_message_round_trip():
    msg = CAPTURE_MESSAGE.format(capture_id="20261217T120136.307Z", status="ok")
    assert parse_capture_message(msg) == ("20261217T120136.307Z", "ok")
    assert parse_capture_message("Flow run completed") is None


def test_a_failed_run_names_its_complete_capture():
    msg = CAPTURE_COMPLETE_FAILED_MESSAGE.format(
        capture_id="c-1", folder="/data/my case/captures/c-1", status="failed", error="RuntimeError: store down")
    assert parse_capture_complete_failed(msg) == ("c-1", "/data/my case/captures/c-1", "failed")
    assert parse_capture_complete_failed(CAPTURE_MESSAGE.format(capture_id="c-1", status="ok")) is None
    assert parse_capture_complete_failed("left.png: not a PNG") is None


def test_ui_url_is_the_default_ui_the_server_announces():
    settings = {"api_url": "http://127.0.0.1:1/api", "default_ui": "v2", "v1_base_url": "/", "v2_base_url": "/v2"}
    with _Api([(200, settings)]) as api:
        assert ui_url_for(api.url) == api.url[:-4] + "/v2"
    with _Api([(200, dict(settings, default_ui="v1"))]) as api:
        assert ui_url_for(api.url) == api.url[:-4]


def _niceness_after_yield(env_extra: dict) -> tuple[bool, int]:
    import os
    import subprocess
    import sys

    code = (
        "import os; from ralpmr.orchestration import yield_cpu_to_captures as y; "
        "a = y(); b = y(); print(a and b if a else a, os.getpriority(os.PRIO_PROCESS, 0))"
    )
    env = {k: v for k, v in os.environ.items() if k != "PREFECT__FLOW_RUN_ID"}
    out = subprocess.run([sys.executable, "-c", code], env={**env, **env_extra}, capture_output=True, text=True,
                         check=True).stdout.split()
    return out[0] == "True", int(out[1])


def test_a_served_batch_flow_run_process_yields_the_cpu_to_captures_once():
    import os

    from ralpmr.orchestration import BATCH_NICENESS

    start = os.getpriority(os.PRIO_PROCESS, 0)
    lowered, niceness = _niceness_after_yield({"PREFECT__FLOW_RUN_ID": "2d7c6a8e-0000-4000-8000-000000000000"})
    assert lowered and niceness == max(start, BATCH_NICENESS)  # called twice: not 2 x BATCH_NICENESS
    assert _niceness_after_yield({}) == (False, start)  # a CLI command or the serve process: unchanged
