"""flows/reprocess.py: which captures `ralpmr reprocess` re-runs, and what one run starts and leaves behind."""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

from ralpmr.errors import RalpmrError
from ralpmr.orchestration import api_healthy, free_port
from ralpmr_flows.reprocess import check_workers_reach, dask_client, list_captures, worker_api


@pytest.fixture(autouse=True)
def _log_levels_stay_in_the_test(monkeypatch):
    """``ralpmr reprocess`` quiets Prefect and Dask for its own process (``os.environ``): run in-process
    here, that leaked into every later test of the worker, and a ``ralpmr serve`` started by one of them
    logged no INFO line (test_flows_integration's "View at" check failed in the full suite)."""
    for name in ("PREFECT_LOGGING_LEVEL", "DASK_DISTRIBUTED__LOGGING__DISTRIBUTED"):
        monkeypatch.setenv(name, "")  # records the value before the test, restored after it
        monkeypatch.delenv(name)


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


def test_local_workers_get_the_api_url_and_one_that_no_worker_reaches_is_one_clear_error():
    dead = f"http://127.0.0.1:{free_port()}/api"
    with dask_client(1, None, {"PREFECT_API_URL": dead}) as client:
        http_port = client.scheduler_info()["services"]["dashboard"]
        assert http_port != 8787  # not Dask's default dashboard port
        for route in ("status", "health", "metrics"):  # and it serves nothing: no dashboard, no metrics
            with pytest.raises(urllib.error.HTTPError, match="404"):
                urllib.request.urlopen(f"http://127.0.0.1:{http_port}/{route}", timeout=5)
        with pytest.raises(
            RalpmrError, match=f"cannot reach the Prefect API at {re.escape(dead)}; set PREFECT_API_URL"
        ):
            check_workers_reach(client, dead)
        # the workers' own Prefect settings name it too (from their environment, before any task came)
        [answer] = client.run(worker_api, dead).values()
    assert answer == {"reaches": False, "settings_api_url": dead}


def _children(root: int, known: dict[int, str]) -> None:
    """Add every live descendant of *root* (pid → command line) to *known*; those already there stay.

    A live one's command line is read again on every call: a child seen between its fork and its
    exec still shows its parent's command line, and the server would then never be recognised.
    """
    parents = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text().rsplit(")", 1)[1].split()
                cmd = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            except OSError:
                continue
            parents[int(entry.name)] = (int(stat[1]), cmd)
    tree: set[int] = set()
    grew = True
    while grew:
        grew = False
        for pid, (ppid, cmd) in parents.items():
            if pid not in tree and (ppid == root or ppid in tree or ppid in known):
                tree.add(pid)
                if cmd or pid not in known:  # a zombie's command line is empty: keep what it ran
                    known[pid] = cmd
                grew = True


def _is_server(cmd: str) -> bool:
    return "prefect server start" in cmd or "uvicorn" in cmd


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _reprocess_run(viewer_cases, tmp_path, *, ephemeral_server: bool):
    """A copy of the demo case and the environment of a reprocess with no PREFECT_API_URL and its own PREFECT_HOME."""
    case = tmp_path / "demo"
    shutil.copytree(viewer_cases / "demo", case, symlinks=True)
    env = {k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"}
    allow = "true" if ephemeral_server else "false"
    env.update(PREFECT_HOME=str(tmp_path / "prefect"), PREFECT_SERVER_ALLOW_EPHEMERAL_MODE=allow)
    return case, env


@pytest.mark.integration
@pytest.mark.slow  # a fresh PREFECT_HOME: the server migrates its database first (10-30 s)
@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="watches processes through /proc")
def test_reprocess_starts_one_server_its_workers_reach_and_leaves_nothing_behind(viewer_cases, tmp_path):
    """Prefect's temporary server is off (conftest): a worker that did not reach the parent's server fails."""
    case, env = _reprocess_run(viewer_cases, tmp_path, ephemeral_server=False)
    cmd = [sys.executable, "-m", "ralpmr", "reprocess", str(case), "--workers", "2", "-v"]
    log = tmp_path / "reprocess.log"
    with open(log, "wb") as fh:  # a file, not a pipe: -v output must never block the command
        proc = subprocess.Popen(cmd, env=env, stdout=fh, stderr=subprocess.STDOUT, start_new_session=True)
    started: dict[int, str] = {}
    try:
        while proc.poll() is None:
            _children(proc.pid, started)
            time.sleep(0.1)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    out = log.read_text(errors="replace")
    assert proc.returncode == 0, out[-3000:]
    assert re.search(r"^demo/first -> first\.re-\S+: ok ", out, re.M), out[-3000:]
    servers = [c for c in started.values() if _is_server(c)]
    assert len(servers) == 1, servers
    api_url = re.search(r"Prefect API (\S+) \(started for this run\)", out).group(1)
    assert ":8787" not in out  # no dashboard on Dask's default port
    deadline = time.monotonic() + 10
    while any(_alive(p) for p in started) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert [started[p] for p in started if _alive(p)] == []
    assert not api_healthy(api_url, timeout_s=1.0)
    assert not list((tmp_path / "prefect").glob("server-*.log"))  # a clean run leaves no server log behind


@pytest.mark.parametrize("workers", ["0", "-1", "two"])
def test_a_worker_count_below_one_is_a_usage_error(workers, tmp_path, capsys):
    from ralpmr.cli.main import main

    with pytest.raises(SystemExit) as exc:
        main(["reprocess", str(tmp_path), "--workers", workers])
    assert exc.value.code == 2
    assert "--workers: expected a whole number of at least 1" in capsys.readouterr().err


def test_a_scheduler_address_is_checked_before_anything_starts(viewer_cases, tmp_path, monkeypatch, capsys):
    """A dead --dask-address: one line at once (Dask waits 30 s to say it), and no Prefect server was launched."""
    import socket

    from ralpmr import orchestration
    from ralpmr.cli.main import main

    launched = []
    monkeypatch.setattr(orchestration, "launch_server", lambda *a, **k: launched.append(a))
    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    dead = f"tcp://127.0.0.1:{free_port()}"  # nothing listens there
    assert main(["reprocess", str(viewer_cases / "demo"), "--dask-address", dead]) == 1
    assert capsys.readouterr().err.strip() == f"ralpmr reprocess: error: no Dask scheduler answers at {dead} (Connection refused)"
    assert launched == []
    assert main(["reprocess", str(viewer_cases / "demo"), "--dask-address", "tcp://127.0.0.1:port"]) == 1
    assert "is not a Dask scheduler address (tcp://HOST:PORT)" in capsys.readouterr().err
    with socket.socket() as listening:  # an address that accepts passes the check
        listening.bind(("127.0.0.1", 0))
        listening.listen()
        orchestration.check_scheduler_reachable(f"127.0.0.1:{listening.getsockname()[1]}")


@pytest.mark.integration
@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="watches processes through /proc")
def test_a_killed_reprocess_leaves_no_server_or_worker_behind(viewer_cases, tmp_path):
    """SIGKILL once its server and workers run: nothing may be left (Prefect's own temporary server was)."""
    # Prefect's temporary server allowed here: whichever server a reprocess runs must die with it
    case, env = _reprocess_run(viewer_cases, tmp_path, ephemeral_server=True)
    cmd = [sys.executable, "-m", "ralpmr", "reprocess", str(case), "--workers", "2"]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    started: dict[int, str] = {}
    deadline = time.monotonic() + 120
    try:
        while proc.poll() is None and time.monotonic() < deadline:
            _children(proc.pid, started)
            if any(map(_is_server, started.values())) and any("spawn_main" in c for c in started.values()):
                break
            time.sleep(0.05)
        assert proc.poll() is None, "reprocess ended before its server and workers were seen"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        deadline = time.monotonic() + 15
        while any(_alive(p) for p in started) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert [started[p] for p in started if _alive(p)] == []
    finally:
        for pid in started:  # whatever a failed run left: its own process groups (the server's is its own)
            if _alive(pid):
                with contextlib.suppress(OSError):
                    os.killpg(os.getpgid(pid), signal.SIGKILL)
