"""The warm capture service: ``capture/ralpmr`` flow runs executed inside ``ralpmr serve`` itself.

Prefect's runner starts every flow run in a fresh interpreter, which has to import Prefect,
ralpmr, OpenCV and Open3D again (3-6 s on a 2-core machine) and re-read the case's pre-op
models, for ~1 s of work.  The surgeon's button cannot wait for that, so the ``capture``
deployment is registered with the server like the others (same name, same UI Run button) but
its flow runs are picked up by this long-lived worker instead of the runner.  It subscribes to
the server's event stream (:mod:`ralpmr.event_stream`) for new scheduled runs of that
deployment; each event wakes it at once, it claims every due run (PENDING, which the server
grants to one claimant only) and runs it with Prefect's own flow engine
(:func:`prefect.flow_engine.run_flow`) in a thread of this process, where everything is
imported and :data:`ralpmr.preop_cache.PREOP_CACHE` holds each case's pre-op models.  Without
events (the stream reconnecting) it still looks every ``poll_s`` seconds, which also claims a
run scheduled for later once it is due.  The flow run record, its task runs, logs and artifacts
are exactly those of any other Prefect run.

Ordering: runs of the same case execute one at a time in the order they were requested;
different cases run side by side, at most ``max_parallel`` at once (the machine's cores).

What Prefect's engine costs each run before the capture starts is kept small: the runs execute
on a few long-lived threads, each holding one API client for all its runs (a new client costs
a TLS context and a version check, ~40-60 ms, although the API is plain HTTP), and the run's
suspension observer is started beside the engine's own start-up, as Prefect's entrypoint does
(:func:`observer_started`), instead of after it.

A ``ralpmr serve`` killed mid-capture leaves its claimed runs PENDING or RUNNING; at the next
start :meth:`WarmCaptureService.recover` marks them CRASHED with a message saying no capture
was written (captures are written complete or not at all), so a waiting client and the UI
tell the truth, and a retry runs normally.
"""

from __future__ import annotations

import collections
import queue
import threading
import time
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass, field
from pathlib import Path

from ralpmr.log import get_logger

log = get_logger("capture-service")

CRASH_MESSAGE = (
    "ralpmr serve stopped during this capture; no capture folder was written "
    "(captures are written complete or not at all): request it again"
)

#: a serve that died after the run's capture was on disk (while it published its artifacts): said
#: so, since "no capture folder was written" was then untrue and a retry made a second capture
CRASH_AFTER_WRITE_MESSAGE = (
    "ralpmr serve stopped after this capture was written: it is complete in {folder}, "
    "but some of its artifacts may be missing (its report.md has them all)"
)


@dataclass
class ServedRun:
    """What the service tells the capture flow run it executes (through :data:`SERVED_RUN`).

    Attributes
    ----------
    claimed_at
        Epoch seconds at which the service claimed the run (``served.claimed_s``).
    released
        Set by the flow once its capture is on disk (or by the service when the run ends): the
        case's next run may start while this one publishes its artifacts.
    previous_done
        Set when the case's previous run has ended; the flow waits for it before publishing its
        own artifacts, so a case's artifacts keep the request order.
    """

    claimed_at: float | None = None
    released: threading.Event = field(default_factory=threading.Event)
    previous_done: threading.Event | None = None

    def release(self) -> None:
        self.released.set()

    def wait_for_previous(self, timeout_s: float = 120.0) -> None:
        if self.previous_done is not None:
            self.previous_done.wait(timeout_s)


#: the served run executing in this context (None outside the warm service)
SERVED_RUN: ContextVar[ServedRun | None] = ContextVar("ralpmr_served_run", default=None)


class WarmCaptureService:
    """Claim and run the flow runs of one deployment in this process, woken by the server's events.

    Parameters
    ----------
    flow
        The Prefect flow (``capture_flow``).
    deployment_id
        The id of the deployment whose runs this service executes.
    api_url
        The Prefect API whose event stream announces new runs (None: no events, poll only).
    poll_s
        Seconds between looks at the API when no event came (the fallback, and runs scheduled
        for later).
    max_parallel
        Captures of different cases running at once.
    """

    def __init__(self, flow, deployment_id, *, api_url: str | None = None, poll_s: float = 2.0, max_parallel: int = 2):
        self.flow = flow
        self.deployment_id = deployment_id
        self.api_url = api_url
        self.poll_s = poll_s
        self._slots = threading.BoundedSemaphore(max_parallel)
        self._queues: dict[str, collections.deque] = {}
        self._busy: set[str] = set()
        self._last_done: dict[str, threading.Event] = {}  # per case: its latest run has ended
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._threads: list[threading.Thread] = []
        self._client = None
        # a run publishing its artifacts holds a thread but no slot: room for one such run per slot
        self._runners = RunnerThreads(2 * max_parallel)

    # -- start/stop ---------------------------------------------------------------------------
    def start(self) -> threading.Thread:
        if self.api_url:
            listener = threading.Thread(target=self._listen, name="ralpmr-capture-events", daemon=True)
            listener.start()
            self._threads.append(listener)
        t = threading.Thread(target=self._poll_loop, name="ralpmr-capture-service", daemon=True)
        t.start()
        self._threads.append(t)
        return t

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()

    def _sync_client(self):
        from prefect.client.orchestration import get_client

        if self._client is None:
            self._client = get_client(sync_client=True)
            self._client.__enter__()
        return self._client

    # -- recovery -----------------------------------------------------------------------------
    def recover(self) -> list[str]:
        """Mark runs this deployment left PENDING/RUNNING (a serve that died) as CRASHED."""
        from prefect.client.schemas.filters import (
            DeploymentFilter,
            DeploymentFilterId,
            FlowRunFilter,
            FlowRunFilterState,
            FlowRunFilterStateType,
        )
        from prefect.client.schemas.objects import StateType

        from ralpmr.io.atomic import remove_abandoned_partials

        client = self._sync_client()
        stale = client.read_flow_runs(
            deployment_filter=DeploymentFilter(id=DeploymentFilterId(any_=[self.deployment_id])),
            flow_run_filter=FlowRunFilter(
                state=FlowRunFilterState(type=FlowRunFilterStateType(any_=[StateType.PENDING, StateType.RUNNING]))
            ),
        )
        crashed = []
        for fr in stale:
            captures = Path((fr.parameters or {}).get("case", "")) / "captures"
            written = served_capture(captures, str(fr.id))
            message = CRASH_MESSAGE if written is None else CRASH_AFTER_WRITE_MESSAGE.format(folder=written)
            mark_crashed(client, fr.id, message)
            crashed.append(str(fr.id))
            log.warning(
                "flow run %s (%s) was left %s by a previous serve: marked CRASHED",
                fr.name,
                fr.id,
                fr.state.type.value if fr.state else "?",
            )
            # what the killed capture left (never a complete capture; one whose writer still runs is kept)
            remove_abandoned_partials(captures)
        return crashed

    # -- events, polling and dispatch ---------------------------------------------------------
    def _listen(self) -> None:
        """Wake the claim loop on every new scheduled run of the deployment (reconnecting as needed)."""
        from ralpmr.event_stream import EventStream, EventStreamClosed, deployment_runs_filter

        assert self.api_url is not None
        event_filter = deployment_runs_filter(str(self.deployment_id))
        while not self._stop.is_set():
            try:
                with EventStream(self.api_url, event_filter) as stream:
                    self._wake.set()  # (re)connected: anything created meanwhile is claimed now
                    while not self._stop.is_set():
                        if stream.next_event(timeout_s=1.0) is not None:
                            self._wake.set()
            except (EventStreamClosed, OSError, ValueError) as exc:
                log.info(
                    "capture service event stream closed (reconnecting; polling every %.1f s meanwhile): %s",
                    self.poll_s,
                    exc,
                )
                self._stop.wait(1.0)

    def _poll_loop(self) -> None:
        while not self._stop.is_set():
            self._wake.clear()  # before the look: an event during it makes the next wait return at once
            try:
                self.poll_once()
            except Exception as exc:  # the API restarting or busy: keep polling
                log.warning("capture service poll failed (retrying): %s: %s", type(exc).__name__, exc)
                self._stop.wait(1.0)
            self._wake.wait(self.poll_s)

    def poll_once(self) -> int:
        """Claim every scheduled run that is due and queue it behind its case; returns how many."""
        from datetime import datetime, timedelta, timezone

        from prefect.states import Pending

        client = self._sync_client()
        runs = client.get_scheduled_flow_runs_for_deployments(
            deployment_ids=[self.deployment_id], scheduled_before=datetime.now(timezone.utc) + timedelta(seconds=1)
        )
        claimed = 0
        for fr in sorted(runs, key=lambda r: (r.created or r.expected_start_time, str(r.id))):
            result = client.set_flow_run_state(fr.id, Pending())
            if result.state is None or not result.state.is_pending():
                continue  # another claimant, or the run was cancelled meanwhile
            claimed += 1
            stamp = result.state.timestamp
            self._enqueue(fr, stamp.timestamp() if stamp is not None else time.time())
        return claimed

    @staticmethod
    def case_key(flow_run) -> str:
        case = (flow_run.parameters or {}).get("case", "")
        try:
            return str(Path(case).resolve())
        except (OSError, RuntimeError, TypeError):
            return str(case)

    def _enqueue(self, fr, claimed_at: float) -> None:
        key = self.case_key(fr)
        with self._lock:
            self._queues.setdefault(key, collections.deque()).append((fr, claimed_at))
            if key in self._busy:
                return  # the case's runner thread picks it up after the current capture
            self._busy.add(key)
        t = threading.Thread(target=self._drain_case, args=(key,), name=f"ralpmr-capture-{Path(key).name}", daemon=True)
        t.start()

    def _drain_case(self, key: str) -> None:
        """Run the case's queued flow runs one after another, in request order.

        The next run starts once the current one's capture is on disk; the current one then
        finishes (artifacts, the run's end) beside it, holding no slot.
        """
        while True:
            with self._lock:
                q = self._queues.get(key)
                if not q:
                    self._busy.discard(key)
                    self._queues.pop(key, None)
                    return
                fr, claimed_at = q.popleft()
                run = ServedRun(claimed_at, previous_done=self._last_done.get(key))
                done = self._last_done[key] = threading.Event()
            with self._slots:
                self._runners.submit(self._execute, fr, run, done)
                run.released.wait()

    def _execute(self, fr, run: ServedRun | None = None, done: threading.Event | None = None) -> None:
        from prefect.flow_engine import run_flow

        run = run or ServedRun()
        SERVED_RUN.set(run)  # this thread's context: the flow reads it
        t0 = time.perf_counter()
        try:
            with observer_started(fr.id):
                state = run_flow(self.flow, flow_run=fr, parameters=dict(fr.parameters or {}), return_type="state")
            kind = getattr(getattr(state, "type", None), "value", "?")
            log.info("flow run %s: %s in %.2f s", fr.name, kind, time.perf_counter() - t0)
        except BaseException as exc:  # the engine records the failure; never let a thread die silently
            log.warning("flow run %s raised %s: %s", fr.name, type(exc).__name__, exc)
        finally:
            run.release()  # a run that ended without a capture releases its case here
            if done is not None:
                done.set()


class RunnerThreads:
    """Up to *size* daemon threads that run the submitted calls; each first runs *initializer* once.

    Like a ``ThreadPoolExecutor`` (an idle thread takes the next call; a new one starts while
    none is idle), but daemon threads: a ``ralpmr serve`` that stops does not wait for a run
    still talking to the server it has just stopped.  The calls and *initializer* must not
    raise.  The default *initializer* gives each thread one API client for its life.
    """

    def __init__(self, size: int, initializer=None):
        self._initializer = initializer or enter_api_client_context
        self._calls: queue.SimpleQueue = queue.SimpleQueue()
        self._idle = threading.Semaphore(0)
        self._size = size
        self._started = 0
        self._lock = threading.Lock()

    def submit(self, fn, *args) -> None:
        self._calls.put((fn, args))
        if self._idle.acquire(blocking=False):
            return  # an idle thread takes it
        with self._lock:
            if self._started < self._size:
                self._started += 1
                threading.Thread(target=self._work, name=f"ralpmr-run-{self._started}", daemon=True).start()

    def _work(self) -> None:
        self._initializer()
        while True:
            fn, args = self._calls.get()
            fn(*args)
            self._idle.release()


def enter_api_client_context() -> None:
    """Enter a Prefect API client for this thread's life: every flow run on the thread reuses it.

    The engine takes the client of the thread's ``SyncClientContext`` when there is one.  Never
    raises (a runner thread whose start failed would break its pool): without the context the
    engine makes its own client per run, as it does outside this service.
    """
    from prefect.context import SyncClientContext

    try:
        SyncClientContext().__enter__()
    except Exception as exc:  # the API not answering yet: each run then opens its own client
        log.info("capture runner thread without a shared API client (%s: %s)", type(exc).__name__, exc)


@contextmanager
def observer_started(flow_run_id):
    """Start Prefect's suspension observer for *flow_run_id* now, for the engine to adopt.

    The engine waits for that observer's first look at the run (its own thread, API client and
    event subscription) before the flow starts; started here, it connects while the engine
    sets the run up.  Prefect's own entrypoint does the same.  With a Prefect that lacks the
    hook, the engine starts its observer itself, as before.
    """
    try:
        from prefect._flow_run_suspension import prestart_flow_run_suspension_observer
    except ImportError:
        yield
        return
    with prestart_flow_run_suspension_observer(flow_run_id):
        yield


def served_capture(captures_dir: Path, flow_run_id: str) -> Path | None:
    """The complete capture in *captures_dir* that flow run *flow_run_id* wrote, or None.

    Served captures record their run in ``registration.json`` (``served.flow_run_id``); the
    hidden partial folders are never complete captures and are not looked at.
    """
    from ralpmr.errors import RalpmrError
    from ralpmr.io.json import read_json_object

    if not captures_dir.is_dir():
        return None
    for reg in sorted(captures_dir.glob("[!.]*/registration.json")):
        try:
            served = read_json_object(reg).get("served")
        except RalpmrError:
            continue
        if isinstance(served, dict) and served.get("flow_run_id") == flow_run_id:
            return reg.parent
    return None


def mark_crashed(client, flow_run_id, message: str) -> None:
    """Mark a dead serve's run CRASHED with *message*, and its unfinished task runs with it.

    The message also goes to the run's log: the UI opens a run on its Logs tab, which was empty
    (the dead process never sent its queued logs), and the task that was running stayed RUNNING
    in the run's timeline for ever.
    """
    from datetime import datetime, timezone

    from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterId
    from prefect.states import Crashed

    client.set_flow_run_state(flow_run_id, Crashed(message=message), force=True)
    tasks = client.read_task_runs(flow_run_filter=FlowRunFilter(id=FlowRunFilterId(any_=[flow_run_id])))
    for tr in tasks:
        if tr.state is None or not tr.state.is_final():
            client.set_task_run_state(tr.id, Crashed(message=message), force=True)
    when = datetime.now(timezone.utc).isoformat()
    client.create_logs(
        [{"name": "ralpmr.serve", "level": 40, "message": message, "timestamp": when, "flow_run_id": str(flow_run_id)}]
    )
