"""Fault catalogue, server path: ``ralpmr capture --via-server`` against a real ``ralpmr serve``.

Each fault asserts the catalogue's three things (exit code, one line naming the file or server
and the problem, earlier outputs byte-identical).  One real Prefect server and ``ralpmr serve``
(free loopback port, temporary ``PREFECT_HOME``) serve the whole module; the last fault kills it
mid-capture and restarts it.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from ralpmr.orchestration import api_request, free_port, server_env

from . import conftest as _h
from .conftest import REPO, assert_fault, cli, snapshot

pytestmark = [pytest.mark.integration, pytest.mark.slow]

#: ``ralpmr serve`` in a child that SIGKILLs itself the first time a capture writes its files:
#: mid-write, with the capture's hidden partial folder half full.
_SERVE_KILLED_MID_CAPTURE = textwrap.dedent("""
    import os, signal, sys
    import ralpmr.pipeline.record as record
    def killed_here(*a, **k):
        os.kill(os.getpid(), signal.SIGKILL)
    record.write_new_capture = killed_here
    from ralpmr.cli.main import main
    sys.exit(main(sys.argv[1:]))
""")


#: ``ralpmr serve`` whose capture flow cannot publish its artifacts (the artifact API failing after
#: the capture is on disk, when an early client has already returned)
_SERVE_ARTIFACTS_FAIL = textwrap.dedent("""
    import sys
    import ralpmr_flows.capture as capture
    def unavailable(*a, **k):
        raise RuntimeError("artifact store unavailable")
    capture.publish_capture_artifacts = unavailable
    from ralpmr.cli.main import main
    sys.exit(main(sys.argv[1:]))
""")


class Served:
    """A ``ralpmr serve`` child on *port* with its own ``PREFECT_HOME``; ended by process group."""

    def __init__(self, cases: Path, home: Path, port: int, log: Path):
        self.cases, self.home, self.port, self.log = cases, home, port, log
        self.api_url = f"http://127.0.0.1:{port}/api"
        self.env = server_env(api_url=self.api_url, home=home)
        self.env["PYTHONPATH"] = os.pathsep.join([str(REPO / "src"), str(REPO), self.env.get("PYTHONPATH", "")])
        self.proc: subprocess.Popen | None = None

    def start(self, *, killed_mid_capture: bool = False, script: str | None = None, timeout_s: float = 240) -> None:
        args = ["serve", "--cases", str(self.cases), "--port", str(self.port)]
        script = _SERVE_KILLED_MID_CAPTURE if killed_mid_capture else script
        cmd = [sys.executable, "-c", script, *args] if script else [sys.executable, "-m", "ralpmr", *args]
        mark = self.log.stat().st_size if self.log.exists() else 0
        with open(self.log, "ab") as fh:  # the child keeps its own handle
            self.proc = subprocess.Popen(cmd, env=self.env, stdout=fh, stderr=subprocess.STDOUT,
                                         stdin=subprocess.DEVNULL, start_new_session=True)
        deadline = time.monotonic() + timeout_s
        while "Prefect UI at" not in self.log.read_bytes()[mark:].decode(errors="replace"):
            assert self.proc.poll() is None, self.log.read_text()[-3000:]
            assert time.monotonic() < deadline, "serve did not start: " + self.log.read_text()[-3000:]
            time.sleep(0.2)

    def stop(self, *, server_gone: bool = False) -> None:
        p = self.proc
        if p is None or p.poll() is not None:
            return
        try:
            os.killpg(p.pid, signal.SIGTERM)
            p.wait(timeout=20)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGKILL)
            p.wait(timeout=10)


@pytest.fixture(scope="module")
def prefect_api(tmp_path_factory):
    """One Prefect server for the module (serve restarts connect to it again; its DB survives them)."""
    from ralpmr.orchestration import start_server

    home = tmp_path_factory.mktemp("prefect-home")
    server = start_server(free_port(), home=home)
    yield server, home
    server.stop()


@pytest.fixture(scope="module")
def served(fault_base, prefect_api, tmp_path_factory):
    server, home = prefect_api
    root = tmp_path_factory.mktemp("server-path")
    cases = root / "cases"
    for name in ("case", "other"):  # two cases: captures of different cases run side by side
        shutil.copytree(fault_base, cases / name, symlinks=True)
    s = Served(cases, home, int(server.api_url.rsplit(":", 1)[1].split("/")[0]), root / "serve.log")
    s.start()
    yield s
    s.stop()


def _capture(served: Served, *extra, case: Path | None = None, left=None, right=None):
    case = case or served.cases / "case"
    return cli("capture", case, "--left", left or case / "intraop" / "left.png",
               "--right", right or case / "intraop" / "right.png", "--via-server", "--api-url", served.api_url,
               "--timeout", "240", *extra)


def test_server_down_is_one_line_naming_the_server(fault_case):
    url = f"http://127.0.0.1:{free_port()}/api"
    before = snapshot(fault_case)
    t0 = time.monotonic()
    r = cli("capture", fault_case, "--left", fault_case / "intraop" / "left.png",
            "--right", fault_case / "intraop" / "right.png", "--via-server", "--api-url", url)
    assert time.monotonic() - t0 < 10  # no hang
    assert_fault(r, rc=1, names=url, says="no Prefect server answers", before=before, root=fault_case)


def test_server_without_the_capture_deployment(fault_case, prefect_api):
    server, _ = prefect_api  # a Prefect server on which no `ralpmr serve` has registered anything yet
    deployments = api_request(server.api_url, "POST", "deployments/filter", {})
    if any(d["name"] == "ralpmr" for d in deployments):
        pytest.skip("this worker's server already has the deployments (test order)")
    before = snapshot(fault_case)
    r = cli("capture", fault_case, "--left", fault_case / "intraop" / "left.png",
            "--right", fault_case / "intraop" / "right.png", "--via-server", "--api-url", server.api_url)
    assert_fault(r, rc=1, names="capture/ralpmr", says="is `ralpmr serve` running", before=before, root=fault_case)


def test_corrupt_image_prints_the_flows_own_message(served, tmp_path):
    case = served.cases / "case"
    bad = tmp_path / "left.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 200)  # a PNG signature and nothing decodable
    before = snapshot(case)
    r = _capture(served, left=bad)
    assert_fault(r, rc=1, names=bad, says=r"FAILED: .*left\.png", before=before, root=case)


def test_missing_right_image_fails_before_any_work(served, tmp_path):
    case = served.cases / "case"
    before = snapshot(case)
    r = _capture(served, right=tmp_path / "nowhere.png")
    assert_fault(r, rc=1, names=tmp_path / "nowhere.png", says="image not found", before=before, root=case)


def test_broken_calibration_is_named(served, tmp_path):
    case = served.cases / "case"
    calib = tmp_path / "calibration.json"
    calib.write_text("{ not json")
    before = snapshot(case)
    r = _capture(served, "--calibration", calib)
    assert_fault(r, rc=1, names=calib, before=before, root=case)


def test_existing_capture_id_is_refused_by_the_flow(served):
    case = served.cases / "case"
    before = snapshot(case)
    r = _capture(served, "--id", "auto")
    assert_fault(r, rc=1, names="auto", says="already exists", before=before, root=case)


def test_capture_id_that_leaves_the_case(served):
    before = snapshot(served.cases)
    r = _capture(served, "--id", "../escaped")
    assert_fault(r, rc=1, names="escaped", before=before, root=served.cases)


def test_five_captures_at_once_on_two_cases_complete_in_order_per_case(served):
    """Deliverable 4: 3 + 2 requests at once; all complete, own folders, a case's runs one after another."""
    cases = [served.cases / "case"] * 3 + [served.cases / "other"] * 2
    before = {c: set(p.name for p in (c / "captures").iterdir()) for c in set(cases)}
    clients = [subprocess.Popen(
        [sys.executable, "-m", "ralpmr", "capture", c, "--left", c / "intraop" / "left.png",
         "--right", c / "intraop" / "right.png", "--via-server", "--api-url", served.api_url, "--timeout", "300", "-v"],
        env=served.env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL,
        start_new_session=True) for c in cases]
    t0 = time.monotonic()

    def finish(p):
        out = p.communicate(timeout=400)
        return out, p.returncode, time.monotonic() - t0

    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(len(clients)) as pool:
        finished = list(pool.map(finish, clients))
    results = [(out, rc) for out, rc, _ in finished]
    assert all(rc == 0 for _, rc in results), ([err for (_, err), rc in results if rc], served.log.read_text()[-3000:])
    folders = [Path(out.splitlines()[0]) for (out, _), _ in results]
    assert len(set(folders)) == 5 and all((f / "scene.glb").is_file() and (f / "overlay.png").is_file()
                                          for f in folders)
    for c in set(cases):
        new = set(p.name for p in (c / "captures").iterdir()) - before[c]
        assert len(new) == cases.count(c)  # one folder per request, nothing shared or overwritten
        regs = [json.loads((c / "captures" / n / "registration.json").read_text()) for n in new]
        # the clients returned on ready; the runs go on to COMPLETED (artifacts) by themselves
        runs = [(_final_run(served.api_url, r["served"]["flow_run_id"]), r) for r in regs]
        assert all(fr["state"]["type"] == "COMPLETED" for fr, _ in runs), [fr["state"] for fr, _ in runs]
        runs.sort(key=lambda pair: pair[0]["created"])  # request order
        for (earlier, reg), (later, _) in zip(runs, runs[1:]):
            # queued behind the previous capture of the case: it starts once that capture is on disk
            written = _epoch(earlier["created"]) + reg["served"]["round_trip_s"]
            assert _epoch(later["start_time"]) >= written - 0.01, (earlier, later)
            assert later["end_time"] >= earlier["end_time"]  # and a case's runs end (artifacts) in order
    round_trips = sorted(json.loads((f / "registration.json").read_text())["served"]["round_trip_s"] for f in folders)
    walls = sorted(round(w, 2) for _, _, w in finished)
    for (out, _), _, wall in finished:  # where each client's time went (-v: the round trip's parts)
        print(f"  client {wall:.2f} s: {out.splitlines()[-1].split('served parts (s): ')[-1]}")
    print(f"5 captures at once on 2 cases: served round trips {round_trips} s; client wall times {walls} s")


def _epoch(iso: str) -> float:
    from datetime import datetime

    return datetime.fromisoformat(iso.replace("Z", "+00:00")).timestamp()


def _final_run(api_url: str, flow_run_id: str, timeout_s: float = 120.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while True:
        fr = api_request(api_url, "GET", f"flow_runs/{flow_run_id}")
        if fr["state"]["type"] in ("COMPLETED", "FAILED", "CRASHED", "CANCELLED") or time.monotonic() > deadline:
            return fr
        time.sleep(0.2)


def test_the_client_returns_on_ready_and_the_run_completes_with_its_artifacts(served):
    """The answer comes when scene + overlay are on disk; the run still ends COMPLETED with every artifact."""
    case = served.cases / "case"
    r = _capture(served, "--id", "early-1", "-v")
    assert r.rc == 0, r.err + served.log.read_text()[-3000:]
    folder = Path(r.out.splitlines()[0])
    assert folder == case.resolve() / "captures" / "early-1"
    assert (folder / "scene.glb").is_file() and (folder / "overlay.png").is_file()
    assert " READY: registration ok" in r.out  # it did not wait for the run's end
    parts = json.loads(r.out.split("served parts (s): ", 1)[1])
    assert {"request_s", "claim_s", "engine_s", "pipeline_s", "notify_s"} <= set(parts), parts
    assert all(v >= -0.05 for v in parts.values()), parts  # same machine, same clock
    served_timings = json.loads((folder / "registration.json").read_text())["served"]
    assert 0 <= served_timings["claimed_s"] <= served_timings["queue_s"] <= served_timings["pipeline_start_s"]
    assert served_timings["pipeline_start_s"] <= served_timings["round_trip_s"]
    run = _final_run(served.api_url, served_timings["flow_run_id"])
    assert run["state"]["type"] == "COMPLETED", run["state"]
    assert run["state"]["message"] == "capture early-1 registration ok"
    artifacts = api_request(served.api_url, "POST", "artifacts/filter",
                            {"artifacts": {"flow_run_id": {"any_": [served_timings["flow_run_id"]]}}})
    keys = {a["key"] for a in artifacts}
    assert {"capture-case", "capture-timings-case", "capture-scene-case", "capture-viewer-case"} <= keys, keys


def test_wait_completed_returns_on_the_final_state(served):
    r = _capture(served, "--id", "waited-1", "--wait-completed", "-v")
    assert r.rc == 0, r.err + served.log.read_text()[-3000:]
    assert " COMPLETED: registration ok" in r.out
    assert Path(r.out.splitlines()[0]) == (served.cases / "case").resolve() / "captures" / "waited-1"


def test_a_new_run_is_announced_on_the_deployments_event_stream(served):
    """What wakes the warm service: the server's Scheduled event for a run of `capture/ralpmr`."""
    from ralpmr.event_stream import EventStream, deployment_runs_filter
    from ralpmr.orchestration import trigger_deployment, wait_for_flow_run

    case = served.cases / "other"
    dep = api_request(served.api_url, "GET", "deployments/name/capture/ralpmr")
    with EventStream(served.api_url, deployment_runs_filter(dep["id"])) as stream:
        fr = trigger_deployment(served.api_url, "capture", {
            "case": str(case), "left": str(case / "intraop" / "left.png"),
            "right": str(case / "intraop" / "right.png"), "capture_id": "announced-1"})
        deadline = time.monotonic() + 30
        seen = []
        while time.monotonic() < deadline and f"prefect.flow-run.{fr['id']}" not in seen:
            event = stream.next_event(timeout_s=1.0)
            if event:
                seen.append(event["resource"]["prefect.resource.id"])
                assert event["event"] == "prefect.flow-run.Scheduled"
    assert f"prefect.flow-run.{fr['id']}" in seen
    assert wait_for_flow_run(served.api_url, fr["id"], timeout_s=240)["state"]["type"] == "COMPLETED"


def test_ui_on_a_non_default_port_shows_the_capture_artifact(served):
    """Row 16: the UI `serve` prints talks to its own API on any port and shows a capture's artifact."""
    import re

    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is in the test extra")
    if chromium is None:
        pytest.skip("Debian's chromium is not installed (scripts/install.sh test installs it)")
    assert served.port != 4200
    ok = _capture(served, "--id", "ui-1")
    assert ok.rc == 0, ok.err + served.log.read_text()[-3000:]
    ui = re.search(r"Prefect UI at (\S+)", served.log.read_text()).group(1)
    assert ui.startswith(f"http://127.0.0.1:{served.port}/")
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium, headless=True, args=["--no-sandbox"])
        try:
            page = browser.new_page()
            page.goto(f"{ui}/artifacts/key/capture-case", timeout=60_000)
            page.get_by_text("Capture ui-1").first.wait_for(timeout=60_000)
            assert "Can't connect" not in page.inner_text("body")
        finally:
            browser.close()


def test_artifacts_failing_after_the_answer_fail_the_run_and_say_the_capture_is_complete(served):
    """An early answer is kept honest: a later failure of the run is its final state, naming the good capture."""
    case = served.cases / "case"
    served.stop()
    served.start(script=_SERVE_ARTIFACTS_FAIL)
    try:
        r = _capture(served, "--id", "no-artifacts")
        assert r.rc == 0, r.err + served.log.read_text()[-3000:]  # scene + overlay were on disk: the answer stands
        folder = case.resolve() / "captures" / "no-artifacts"
        assert Path(r.out.strip()) == folder and (folder / "scene.glb").is_file()
        run_id = json.loads((folder / "registration.json").read_text())["served"]["flow_run_id"]
        run = _final_run(served.api_url, run_id)
        assert run["state"]["type"] == "FAILED", run["state"]
        assert re.search(r"capture no-artifacts is complete in .*no-artifacts \(registration ok\); publishing its "
                         r"artifacts failed: RuntimeError: artifact store unavailable", run["state"]["message"])
        waited = _capture(served, "--id", "no-artifacts-2", "--wait-completed")  # who waits for the end is told
        assert waited.rc == 1 and "FAILED: capture no-artifacts-2 is complete" in waited.err, waited.err
    finally:
        served.stop()
        served.start()


def test_served_capture_then_server_killed_mid_capture_then_retry_after_restart(served):
    case = served.cases / "case"
    ok = _capture(served, "--id", "served-1")
    assert ok.rc == 0, ok.err + served.log.read_text()[-3000:]
    assert Path(ok.out.strip()) == case.resolve() / "captures" / "served-1"
    reg = json.loads((case / "captures" / "served-1" / "registration.json").read_text())
    assert reg["served"]["queue_s"] >= 0 and reg["served"]["round_trip_s"] >= reg["timings_s"]["total"]
    assert "| round_trip_s |" in (case / "captures" / "served-1" / "report.md").read_text()

    # kill `ralpmr serve` in the middle of the next capture while a client waits on it
    served.stop()
    served.start(killed_mid_capture=True)
    before = snapshot(case)
    client = subprocess.Popen(
        [sys.executable, "-m", "ralpmr", "capture", case, "--left", case / "intraop" / "left.png",
         "--right", case / "intraop" / "right.png", "--id", "killed", "--via-server", "--api-url", served.api_url,
         "--timeout", "240"], env=served.env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        stdin=subprocess.DEVNULL, start_new_session=True)
    try:
        served.proc.wait(timeout=120)
        assert served.proc.returncode == -signal.SIGKILL, served.log.read_text()[-3000:]
        assert client.poll() is None  # still waiting: the run is RUNNING on a server nobody serves

        # restart: the dead run is marked CRASHED with the truth, the waiting client says so
        served.start()
        out, err = client.communicate(timeout=60)
    finally:
        if client.poll() is None:
            os.killpg(client.pid, signal.SIGKILL)
            client.wait()
    assert_fault(_h.CliResult(client.returncode, out, err), rc=1, names="CRASHED",
                 says="no capture folder was written.*request it again", before=before, root=case)
    # in the UI: the run's Logs tab (where it opens) says why, and no task of it is left RUNNING
    runs = api_request(served.api_url, "POST", "flow_runs/filter",
                       {"flow_runs": {"state": {"type": {"any_": ["CRASHED"]}}}})
    dead = [r for r in runs if (r.get("parameters") or {}).get("capture_id") == "killed"]
    assert len(dead) == 1, runs
    only_this = {"flow_runs": {"id": {"any_": [dead[0]["id"]]}}}
    tasks = api_request(served.api_url, "POST", "task_runs/filter", only_this)
    assert tasks and all(t["state_type"] in ("COMPLETED", "FAILED", "CRASHED", "CANCELLED") for t in tasks), tasks
    logs = api_request(served.api_url, "POST", "logs/filter", {"logs": {"flow_run_id": {"any_": [dead[0]["id"]]}}})
    assert any("no capture folder was written" in line["message"] for line in logs), logs

    # and the retry runs, with the same id, into a complete capture
    retry = _capture(served, "--id", "killed")
    assert retry.rc == 0, retry.err + served.log.read_text()[-3000:]
    assert (case / "captures" / "killed" / "scene.glb").is_file()
    assert not [p for p in (case / "captures").iterdir() if ".partial-" in p.name]
