"""Running ralpmr's flows on a local Prefect server: start/connect, trigger, watch for MRI.

The flows themselves are in ``flows/`` (installed as :mod:`ralpmr_flows`); this module is the
plumbing ``ralpmr serve``, ``ralpmr capture --via-server`` and the integration tests share.
"""

from __future__ import annotations

import hashlib
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from .errors import RalpmrError
from .log import get_logger

log = get_logger("orchestration")

DEFAULT_PORT = 4200
DEPLOYMENT = "ralpmr"  # every flow is served as "<flow-name>/ralpmr"


class ServerUnreachable(RalpmrError):
    """The Prefect API does not answer."""


def api_url_for(port: int, host: str = "127.0.0.1") -> str:
    return f"http://{host}:{port}/api"


def free_port(host: str = "127.0.0.1") -> int:
    """A free TCP port on the loopback interface."""
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def api_healthy(api_url: str, timeout_s: float = 2.0) -> bool:
    """True when ``<api_url>/health`` answers (no exception, no hang)."""
    try:
        with urllib.request.urlopen(f"{api_url.rstrip('/')}/health", timeout=timeout_s) as r:
            return r.status == 200
    except (urllib.error.URLError, OSError, ValueError):
        return False


def server_env(api_url: str | None = None, home: str | os.PathLike | None = None) -> dict:
    """Environment for a Prefect client/server (UI pop-ups off, telemetry off)."""
    env = dict(os.environ)
    env.setdefault("PREFECT_SERVER_UI_SHOW_PROMOTIONAL_CONTENT", "false")
    env["PREFECT_SERVER_ANALYTICS_ENABLED"] = "false"
    env.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")
    if home is not None:
        env["PREFECT_HOME"] = str(home)
    if api_url is not None:
        env["PREFECT_API_URL"] = api_url
    return env


@dataclass
class ServerProcess:
    """A Prefect server this process started (killed with its process group on :meth:`stop`)."""

    api_url: str
    process: subprocess.Popen | None = None
    log_path: Path | None = None

    def stop(self, grace_s: float = 5.0) -> None:
        p = self.process
        if p is None or p.poll() is not None:
            return
        try:
            os.killpg(p.pid, signal.SIGTERM)
            p.wait(timeout=grace_s)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            # uvicorn workers can ignore SIGTERM for ~25 s: don't wait for them
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.wait(timeout=10)


def start_server(port: int | None = None, *, home: str | os.PathLike | None = None, host: str = "127.0.0.1",
                 timeout_s: float = 90.0) -> ServerProcess:
    """Connect to the Prefect server on *host:port*, or start one there and wait until it answers.

    The server uses SQLite in ``PREFECT_HOME`` unless ``PREFECT_API_DATABASE_CONNECTION_URL`` is
    set (e.g. to PostgreSQL).
    """
    port = port or DEFAULT_PORT
    url = api_url_for(port, host)
    if api_healthy(url):
        log.info("using the Prefect server already running at %s", url)
        return ServerProcess(url)
    env = server_env(home=home)
    env.pop("PREFECT_API_URL", None)
    log_dir = Path(env.get("PREFECT_HOME", Path.home() / ".prefect"))
    log_dir.mkdir(parents=True, exist_ok=True)
    log_path = log_dir / f"server-{port}.log"
    fh = open(log_path, "ab")
    cmd = [sys.executable, "-m", "prefect", "server", "start", "--host", host, "--port", str(port)]
    proc = subprocess.Popen(cmd, env=env, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                            start_new_session=True)
    server = ServerProcess(url, proc, log_path)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            tail = log_path.read_text(errors="replace")[-800:]
            raise RalpmrError(f"Prefect server exited with code {proc.returncode}; log {log_path}: {tail.strip()}")
        if api_healthy(url, timeout_s=1.0):
            return server
        time.sleep(0.5)
    server.stop()
    raise RalpmrError(f"Prefect server did not answer at {url} within {timeout_s:.0f} s (log: {log_path})")


def run_deployment_and_wait(flow_name: str, parameters: dict, *, api_url: str | None = None,
                            timeout_s: float = 300.0) -> dict:
    """Trigger ``<flow_name>/ralpmr`` on a running server and wait for a final state.

    Raises
    ------
    ServerUnreachable
        When the API does not answer (checked first, so this never hangs).
    """
    api_url = api_url or os.environ.get("PREFECT_API_URL") or api_url_for(DEFAULT_PORT)
    if not api_healthy(api_url, timeout_s=3.0):
        raise ServerUnreachable(f"no Prefect server answers at {api_url}; start one with `ralpmr serve`")
    os.environ["PREFECT_API_URL"] = api_url
    from prefect.deployments import run_deployment

    params = {k: v for k, v in parameters.items() if v is not None}
    try:
        fr = run_deployment(f"{flow_name}/{DEPLOYMENT}", parameters=params, timeout=timeout_s, poll_interval=1,
                            as_subflow=False)
    except Exception as exc:  # ObjectNotFound etc.: name the deployment
        raise RalpmrError(f"could not run deployment {flow_name}/{DEPLOYMENT} at {api_url}: {exc}") from None
    state = fr.state.type.value if fr.state else "UNKNOWN"
    return {"flow_run_id": str(fr.id), "state": state, "name": fr.name}


def mri_signature(mri_dir: Path) -> str:
    """A cheap signature of an MRI folder (relative paths, sizes, mtimes): changes when files do."""
    h = hashlib.sha1()
    if not mri_dir.is_dir():
        return ""
    for p in sorted(mri_dir.rglob("*")):
        if p.is_file() and not p.name.startswith("."):
            st = p.stat()
            h.update(f"{p.relative_to(mri_dir)}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    return h.hexdigest()


@dataclass
class MriWatcher:
    """Polls ``<cases>/*/mri/`` and calls ``on_ready(case_dir)`` once per settled change.

    A change is acted on only after the folder's signature has stayed the same for
    ``settle_s`` seconds, so a series still being copied triggers once, at the end.
    Cases that already have ``preop/preop.json`` when the watcher starts are not triggered
    until they change; new cases and cases without pre-op are.
    """

    cases_dir: Path
    on_ready: Callable[[Path], None]
    poll_s: float = 1.0
    settle_s: float = 3.0
    _seen: dict = field(default_factory=dict)
    _pending: dict = field(default_factory=dict)
    _stop: threading.Event = field(default_factory=threading.Event)

    def prime(self) -> None:
        for case in self._case_dirs():
            if (case / "preop" / "preop.json").is_file():
                self._seen[case] = mri_signature(case / "mri")

    def _case_dirs(self):
        if not self.cases_dir.is_dir():
            return []
        return [c for c in sorted(self.cases_dir.iterdir()) if c.is_dir() and (c / "mri").is_dir()
                and not c.name.startswith(".")]

    def poll_once(self, now: float | None = None) -> list[Path]:
        """One polling step; returns the cases triggered."""
        now = time.monotonic() if now is None else now
        fired = []
        for case in self._case_dirs():
            sig = mri_signature(case / "mri")
            if not sig or sig == self._seen.get(case):
                self._pending.pop(case, None)
                continue
            last_sig, since = self._pending.get(case, (None, now))
            if sig != last_sig:
                self._pending[case] = (sig, now)
                continue
            if now - since >= self.settle_s:
                try:
                    self.on_ready(case)
                except Exception as exc:  # a failed trigger must not kill the watcher; retried next poll
                    log.warning("could not trigger pre-op for %s (will retry): %s: %s", case, type(exc).__name__, exc)
                    continue
                self._seen[case] = sig
                self._pending.pop(case, None)
                fired.append(case)
        return fired

    def run(self) -> None:
        while not self._stop.is_set():
            self.poll_once()
            self._stop.wait(self.poll_s)

    def start(self) -> threading.Thread:
        t = threading.Thread(target=self.run, name="ralpmr-mri-watcher", daemon=True)
        t.start()
        return t

    def stop(self) -> None:
        self._stop.set()
