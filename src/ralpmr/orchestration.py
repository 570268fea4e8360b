"""Running ralpmr's flows on a local Prefect server: start/connect, trigger, watch for MRI.

The flows themselves are in ``flows/`` (installed as :mod:`ralpmr_flows`); this module is the
plumbing ``ralpmr serve``, ``ralpmr capture --via-server`` and the integration tests share.
"""

from __future__ import annotations

import contextlib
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
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from .errors import RalpmrError
from .io.folder import files_under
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


def check_scheduler_reachable(address: str, timeout_s: float = 3.0) -> None:
    """Raise :class:`ServerUnreachable` unless a TCP connection to the Dask scheduler at *address* opens.

    *address* is ``[tcp://]host:port``, as ``distributed.Client`` takes it.  Dask itself would wait 30 s
    (its connect timeout) before saying the same.
    """
    from urllib.parse import urlsplit

    split = urlsplit(address if "://" in address else f"tcp://{address}")
    try:
        host, port = split.hostname, split.port
    except ValueError:  # a port that is not a number
        host, port = None, None
    if not host or port is None:
        raise ServerUnreachable(f"{address!r} is not a Dask scheduler address (tcp://HOST:PORT)")
    try:
        socket.create_connection((host, port), timeout=timeout_s).close()
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__.replace("Error", " error").lower()
        raise ServerUnreachable(f"no Dask scheduler answers at {address} ({reason})") from None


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

    def wait_healthy(self, timeout_s: float = 240.0) -> ServerProcess:
        """Wait until the API answers (returns self); stops the server and raises when it exits or never answers."""
        proc = self.process
        if proc is None:  # one that already answered when launch_server looked
            return self
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                tail = self.log_path.read_text(errors="replace")[-800:] if self.log_path else ""
                raise RalpmrError(
                    f"Prefect server exited with code {proc.returncode}; log {self.log_path}: {tail.strip()}"
                )
            if api_healthy(self.api_url, timeout_s=1.0):
                return self
            time.sleep(0.5)
        self.stop()
        raise RalpmrError(
            f"Prefect server did not answer at {self.api_url} within {timeout_s:.0f} s (log: {self.log_path})"
        )

    def stop(self, grace_s: float = 5.0) -> None:
        p = self.process
        if p is None or p.poll() is not None:
            return
        try:
            os.killpg(p.pid, signal.SIGTERM)
            p.wait(timeout=grace_s)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            # uvicorn workers can ignore SIGTERM for ~25 s: don't wait for them
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGKILL)
            p.wait(timeout=10)


def _die_with_parent() -> None:
    """In a child before exec: SIGKILL it when the thread that started it dies (Linux prctl)."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # not Linux: the server outlives a killed parent
        pass


#: CPU niceness of the flow runs ``ralpmr serve``'s runner starts in processes of their own
BATCH_NICENESS = 10


def yield_cpu_to_captures() -> bool:
    """In a flow run process of the served runner, lower its CPU priority to :data:`BATCH_NICENESS`.

    The runner starts each pre-op, calibration, re-processing or training run in a process of
    its own (Prefect sets ``PREFECT__FLOW_RUN_ID`` there), while the surgeon's captures run in
    the ``ralpmr serve`` process at normal priority: on 2 cores a served re-processing run made
    the surgeon's button 39-47 % slower at equal priority, 18-22 % at this one (``docs/ui.md``).
    Anywhere else (a CLI command, the serve process) it does nothing.  Returns whether this
    process now runs at that niceness.
    """
    if not os.environ.get("PREFECT__FLOW_RUN_ID") or not hasattr(os, "setpriority"):
        return False
    try:
        if os.getpriority(os.PRIO_PROCESS, 0) < BATCH_NICENESS:
            os.setpriority(os.PRIO_PROCESS, 0, BATCH_NICENESS)
        return True
    except OSError:  # not allowed here: the run goes on at the priority it has
        return False


def start_server(
    port: int | None = None, *, home: str | os.PathLike | None = None, host: str = "127.0.0.1", timeout_s: float = 240.0
) -> ServerProcess:
    """Connect to the Prefect server on *host:port*, or start one there and wait until it answers.

    The server uses SQLite in ``PREFECT_HOME`` unless ``PREFECT_API_DATABASE_CONNECTION_URL`` is
    set (e.g. to PostgreSQL).  *timeout_s* is generous: a fresh server needs 20 s on a quiet 2-core
    machine and over 90 s when that machine is busy.  A server started here dies with the process that started it, even
    when that one is SIGKILLed: a waiting ``capture --via-server`` then sees the server go away
    instead of a run that stays RUNNING forever.
    """
    return launch_server(port, home=home, host=host).wait_healthy(timeout_s)


def launch_server(
    port: int | None = None, *, home: str | os.PathLike | None = None, host: str = "127.0.0.1"
) -> ServerProcess:
    """:func:`start_server` without the wait: the server starts while the caller goes on.

    Call :meth:`ServerProcess.wait_healthy` before using it.  The server dies with the *thread*
    that launched it (``PR_SET_PDEATHSIG``): launch it from one that lives as long as the server.
    """
    port = port or DEFAULT_PORT
    url = api_url_for(port, host)
    if api_healthy(url):
        log.info("using the Prefect server already running at %s", url)
        return ServerProcess(url)
    env = server_env(home=home)
    env.pop("PREFECT_API_URL", None)
    # The UI asks /ui-settings where its API is; without these it says port 4200 whatever --port was.
    env["PREFECT_UI_API_URL"] = url
    env["PREFECT_SERVER_API_HOST"] = host
    env["PREFECT_SERVER_API_PORT"] = str(port)
    # SQLite on a busy 2-core machine: wait for the lock rather than answer 503 after 10 s
    env.setdefault("PREFECT_SERVER_DATABASE_TIMEOUT", "30")
    log_dir = Path(env.get("PREFECT_HOME", Path.home() / ".prefect"))
    log_dir.mkdir(parents=True, exist_ok=True)
    log_path = log_dir / f"server-{port}.log"
    cmd = [sys.executable, "-m", "prefect", "server", "start", "--host", host, "--port", str(port)]
    with open(log_path, "ab") as fh:  # the child has its own copy of the descriptor
        proc = subprocess.Popen(
            cmd,
            env=env,
            stdout=fh,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
            preexec_fn=_die_with_parent,
        )
    return ServerProcess(url, proc, log_path)


#: HTTP answers of a busy server (SQLite locked, still starting): the request is retried
RETRY_STATUS = (429, 502, 503, 504)


def api_request(
    api_url: str, method: str, path: str, body: dict | None = None, *, timeout_s: float = 10.0, retry_s: float = 20.0
):
    """One JSON request to the Prefect REST API (stdlib only, so a client needs no Prefect import).

    A busy server's 429/502/503/504 is retried with back-off for up to *retry_s* seconds (a
    POST that must not run twice carries an idempotency key).

    Raises
    ------
    ServerUnreachable
        The API does not answer (refused, reset, timed out).
    RalpmrError
        The API answered with an HTTP error (its detail in the message).
    """
    import json

    url = f"{api_url.rstrip('/')}/{path.lstrip('/')}"
    data = None if body is None else json.dumps(body).encode()
    deadline = time.monotonic() + retry_s
    delay = 0.1
    while True:
        req = urllib.request.Request(url, data=data, method=method, headers={"Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(req, timeout=timeout_s) as r:
                raw = r.read()
            return json.loads(raw) if raw else None
        except urllib.error.HTTPError as exc:
            detail = exc.read().decode(errors="replace")[:300]
            if exc.code in RETRY_STATUS and time.monotonic() + delay < deadline:
                time.sleep(delay)
                delay = min(2.0, delay * 2)
                continue
            raise RalpmrError(f"Prefect API {method} {path}: HTTP {exc.code} {detail}") from None
        except (urllib.error.URLError, OSError) as exc:
            raise ServerUnreachable(f"the Prefect server at {api_url} does not answer ({exc})") from None


def trigger_deployment(api_url: str, flow_name: str, parameters: dict) -> dict:
    """Create a flow run of ``<flow_name>/ralpmr`` (as the UI's Run button does); returns the flow run."""
    try:
        dep = api_request(api_url, "GET", f"deployments/name/{flow_name}/{DEPLOYMENT}")
    except RalpmrError as exc:
        if isinstance(exc, ServerUnreachable):
            raise
        raise RalpmrError(
            f"no deployment {flow_name}/{DEPLOYMENT} at {api_url}: is `ralpmr serve` running? ({exc})"
        ) from None
    import uuid

    params = {k: v for k, v in parameters.items() if v is not None}
    # the key makes a retried POST (a busy server's 503) return the same run instead of a second one
    return api_request(
        api_url,
        "POST",
        f"deployments/{dep['id']}/create_flow_run",
        {"parameters": params, "idempotency_key": uuid.uuid4().hex},
    )


FINAL_STATES = {"COMPLETED", "FAILED", "CRASHED", "CANCELLED"}


def wait_for_flow_run(
    api_url: str, flow_run_id: str, *, timeout_s: float = 300.0, poll_s: float = 0.05, max_poll_s: float = 0.25
) -> dict:
    """Poll the flow run's state until it is final; returns the flow run.

    The poll starts at *poll_s* and backs off to *max_poll_s*: a capture done in 1 s is seen
    within ~50-250 ms, and a long run costs the API a few requests a second.

    Raises
    ------
    ServerUnreachable
        The server stopped answering while the run was not final (a server killed mid-capture).
    RalpmrError
        *timeout_s* passed.
    """
    deadline = time.monotonic() + timeout_s
    delay = poll_s
    state = "?"
    while True:
        try:
            fr = api_request(api_url, "GET", f"flow_runs/{flow_run_id}", timeout_s=5.0)
        except ServerUnreachable:
            raise ServerUnreachable(
                f"the Prefect server at {api_url} stopped answering while flow run {flow_run_id} was {state}; "
                "a capture is only written complete, so none was; restart `ralpmr serve` and request it again"
            ) from None
        state = (fr.get("state") or {}).get("type", "?")
        if state in FINAL_STATES:
            return fr
        if time.monotonic() > deadline:
            raise RalpmrError(f"flow run {flow_run_id} still {state} after {timeout_s:.0f} s")
        time.sleep(delay)
        delay = min(max_poll_s, delay * 1.5)


def flow_run_message(fr: dict) -> str:
    """The final state's own message (the flow's error for a failed run)."""
    st = fr.get("state") or {}
    return (st.get("message") or "").strip() or f"flow run ended {st.get('type', '?')}"


def ui_settings(api_url: str, timeout_s: float = 5.0) -> dict:
    """The server's ``/ui-settings`` (where its UI looks for the API, which UIs it serves)."""
    import json

    root = api_url.rstrip("/").removesuffix("/api")
    try:
        with urllib.request.urlopen(f"{root}/ui-settings", timeout=timeout_s) as r:
            return json.loads(r.read())
    except (urllib.error.URLError, OSError, ValueError):
        return {}


def ui_url_for(api_url: str) -> str:
    """The URL of the UI this server opens by default (``/v2`` on Prefect 3.x with the new UI)."""
    root = api_url.rstrip("/").removesuffix("/api")
    settings = ui_settings(api_url)
    default = settings.get("default_ui")
    base = settings.get(f"{default}_base_url") if default else None
    if base is None:
        base = settings.get("v2_base_url") or settings.get("v1_base_url") or "/"
    return root + ("" if base == "/" else "/" + base.strip("/"))


def run_deployment_and_wait(
    flow_name: str, parameters: dict, *, api_url: str | None = None, timeout_s: float = 300.0
) -> dict:
    """Trigger ``<flow_name>/ralpmr`` on a running server and wait for a final state.

    Returns
    -------
    dict
        ``flow_run_id``, ``name``, ``state`` (e.g. ``COMPLETED``), ``message`` (the final state's
        message: the flow's own error when it failed), ``created``/``start_time``/``end_time``.

    Raises
    ------
    ServerUnreachable
        When the API does not answer (checked first, so this never hangs) or stops answering.
    """
    api_url = api_url or os.environ.get("PREFECT_API_URL") or api_url_for(DEFAULT_PORT)
    if not api_healthy(api_url, timeout_s=3.0):
        raise ServerUnreachable(f"no Prefect server answers at {api_url}; start one with `ralpmr serve`")
    fr = trigger_deployment(api_url, flow_name, parameters)
    final = wait_for_flow_run(api_url, fr["id"], timeout_s=timeout_s)
    st = final.get("state") or {}
    return {
        "flow_run_id": str(final["id"]),
        "state": st.get("type", "UNKNOWN"),
        "name": final.get("name"),
        "message": flow_run_message(final),
        "created": final.get("created"),
        "start_time": final.get("start_time"),
        "end_time": final.get("end_time"),
    }


#: how the capture flow's final message names its capture (written by the flow, read by the client)
CAPTURE_MESSAGE = "capture {capture_id} registration {status}"


#: a run whose capture is on disk but whose artifacts failed ends FAILED with this message
CAPTURE_COMPLETE_FAILED_MESSAGE = (
    "capture {capture_id} is complete in {folder} (registration {status}); publishing its artifacts failed: {error}"
)


def parse_capture_complete_failed(message: str) -> tuple[str, str, str] | None:
    """``(capture_id, folder, status)`` from a run that failed only after its capture was complete, or None."""
    import re

    m = re.match(
        r"^capture (\S+) is complete in (.+) \(registration (\S+)\); publishing its artifacts failed", message or ""
    )
    return (m.group(1), m.group(2), m.group(3)) if m else None


def parse_capture_message(message: str) -> tuple[str, str] | None:
    """``(capture_id, status)`` from a completed capture flow run's message, or None."""
    import re

    m = re.match(r"^capture (\S+) registration (\S+)", message or "")
    return (m.group(1), m.group(2)) if m else None


def mri_signature(mri_dir: Path) -> str:
    """A cheap signature of an MRI folder (relative paths, sizes, mtimes): changes when files do."""
    h = hashlib.sha1()
    if not mri_dir.is_dir():
        return ""
    for p in files_under(mri_dir):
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
        return [
            c
            for c in sorted(self.cases_dir.iterdir())
            if c.is_dir() and (c / "mri").is_dir() and not c.name.startswith(".")
        ]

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
