"""The console side of a served capture: request it, wait on its events, time each part.

``ralpmr capture --via-server`` creates a flow run of ``capture/ralpmr`` (as the UI's Run button
does) and waits on that run's events (:mod:`ralpmr.event_stream`), standard library only, so
that the command starts in a few tens of milliseconds.

What the client waits for is what the surgeon waits for: scene + overlay on disk.  The served
flow emits :data:`READY_EVENT` the moment its capture folder is complete (it appears with one
rename, so it is complete or absent), and only then publishes its artifacts and finishes the run.
The client returns on that event, after checking the folder is there, unless asked to wait for
the run's final state (``wait_completed``).  What it guarantees when it returns early:

* the capture folder it prints is complete, and its ``registration.json`` is the truth about
  the capture (its status gives the exit code);
* the flow run goes on to a final state by itself: COMPLETED with every artifact, or, if
  publishing them fails, FAILED with a message saying the capture is complete and what failed
  (in the UI, the run record and the ``ralpmr serve`` log).  ``--wait-completed`` waits for it.

A run that fails before its capture is written ends the wait with the flow's own message.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

from .errors import RalpmrError
from .orchestration import (
    FINAL_STATES,
    ServerUnreachable,
    api_healthy,
    api_request,
    flow_run_message,
    trigger_deployment,
    wait_for_flow_run,
)

#: emitted by the served capture flow when its capture folder is complete (resource: the flow run)
READY_EVENT = "ralpmr.capture.ready"
#: seconds between the client's safety reads of the run while it waits on events
SAFETY_READ_S = 2.0


def process_start_time() -> float | None:
    """Epoch seconds at which this process started (Linux ``/proc``; 10 ms resolution), or None.

    The process's age is its start in clock ticks since boot against ``/proc/uptime``, both on
    the boot clock (``/proc/stat``'s ``btime`` is rounded to a whole second: up to 1 s off).
    """
    try:
        uptime_s = float(Path("/proc/uptime").read_text().split()[0])
        fields = Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()
        started_s = int(fields[19]) / os.sysconf("SC_CLK_TCK")  # field 22 of stat(5), after the command name
        return time.time() - (uptime_s - started_s)
    except (OSError, ValueError, IndexError):
        return None


@dataclass
class ServedResult:
    """How a served capture ended, as the client saw it.

    ``state`` is ``READY`` (the capture folder is complete; the run is finishing its artifacts)
    or the run's final state type (``COMPLETED``, ``FAILED``, ``CRASHED``, ``CANCELLED``).
    ``marks`` are epoch seconds of each moment the client knows of (see :func:`served_parts`).
    """

    flow_run_id: str
    name: str
    state: str
    message: str = ""
    capture_id: str | None = None
    folder: Path | None = None
    status: str | None = None
    marks: dict = field(default_factory=dict)


def _capture_from_event(event: dict) -> tuple[str | None, Path | None, str | None, dict]:
    payload = event.get("payload") or {}
    folder = Path(payload["folder"]) if payload.get("folder") else None
    marks = {k: float(v) for k, v in (payload.get("marks") or {}).items() if isinstance(v, (int, float))}
    return payload.get("capture_id"), folder, payload.get("status"), marks


def _from_run(api_url: str, flow_run_id: str) -> dict:
    return api_request(api_url, "GET", f"flow_runs/{flow_run_id}", timeout_s=5.0)


def _wait_on_events(api_url: str, fr: dict, deadline: float, wait_completed: bool) -> ServedResult | None:
    """Follow the run's events until ready (or final); None when the stream is unavailable."""
    from .event_stream import EventStream, EventStreamClosed, flow_run_filter

    run_id, name = str(fr["id"]), fr.get("name") or str(fr["id"])
    try:
        stream = EventStream(api_url, flow_run_filter(run_id))
    except EventStreamClosed:
        return None
    with stream:
        next_read = time.monotonic()  # read the run once right after subscribing: it may be final already
        while True:
            now = time.monotonic()
            if now >= next_read:
                try:
                    run = _from_run(api_url, run_id)
                except ServerUnreachable:
                    return None  # the caller's poll names the server that went away, and the run's state
                state = (run.get("state") or {}).get("type", "?")
                if state in FINAL_STATES:
                    return ServedResult(run_id, name, state, flow_run_message(run))
                next_read = now + SAFETY_READ_S
            if now > deadline:
                raise RalpmrError(f"flow run {run_id} not finished after the timeout")
            try:
                event = stream.next_event(timeout_s=max(0.01, min(next_read, deadline) - now))
            except EventStreamClosed:
                return None
            if event is None:
                continue
            seen = time.time()
            if event.get("event") == READY_EVENT and not wait_completed:
                capture_id, folder, status, marks = _capture_from_event(event)
                return ServedResult(run_id, name, "READY", "", capture_id, folder, status, {**marks, "seen": seen})
            labels = event.get("resource") or {}
            if labels.get("prefect.state-type") in FINAL_STATES:
                return ServedResult(
                    run_id,
                    name,
                    labels["prefect.state-type"],
                    (labels.get("prefect.state-message") or "").strip()
                    or f"flow run ended {labels['prefect.state-type']}",
                    marks={"seen": seen},
                )


def request_capture(
    api_url: str, parameters: dict, *, timeout_s: float = 300.0, wait_completed: bool = False
) -> ServedResult:
    """Create a ``capture/ralpmr`` flow run and wait until its capture is on disk (or the run ends).

    Parameters
    ----------
    api_url
        The Prefect API of a running ``ralpmr serve``.
    parameters
        The flow's parameters (absolute paths: the server's working folder differs).
    timeout_s
        Seconds to wait for the run.
    wait_completed
        Wait for the run's final state (artifacts published) instead of returning on ready.

    Raises
    ------
    ServerUnreachable
        No server answers, or it stopped answering while the run was not final.
    RalpmrError
        No capture deployment, or *timeout_s* passed.
    """
    marks = {"process_start": process_start_time(), "client_start": time.time()}
    if not api_healthy(api_url, timeout_s=3.0):
        raise ServerUnreachable(f"no Prefect server answers at {api_url}; start one with `ralpmr serve`")
    fr = trigger_deployment(api_url, "capture", parameters)
    marks["accepted"] = time.time()
    deadline = time.monotonic() + timeout_s
    result = _wait_on_events(api_url, fr, deadline, wait_completed)
    if result is None:  # no event stream (an old or proxied server): follow the run's state instead
        final = wait_for_flow_run(api_url, fr["id"], timeout_s=max(1.0, deadline - time.monotonic()))
        result = ServedResult(
            str(final["id"]),
            final.get("name") or "",
            (final.get("state") or {}).get("type", "?"),
            flow_run_message(final),
            marks={"seen": time.time()},
        )
    result.marks = {**marks, **result.marks}
    if result.state == "FAILED" and not wait_completed:
        _answer_from_failed_run(result)
    if result.state == "READY":
        _check_folder(result)
    return result


def _answer_from_failed_run(result: ServedResult) -> None:
    """A run that failed only after its capture was complete still answers (its ready event may come late).

    The flow emits its ready event through Prefect's background events client, while its final
    state goes to the API directly, so the FAILED state can reach the client first.  The message
    names the complete capture, which is the answer the ready event would have given.
    """
    from .orchestration import parse_capture_complete_failed

    parsed = parse_capture_complete_failed(result.message)
    if parsed is not None:
        result.capture_id, folder, result.status = parsed
        result.folder = Path(folder)
        result.state = "READY"


def _check_folder(result: ServedResult) -> None:
    """The ready capture is on disk; its ``registration.json`` (the truth) gives the status."""
    reg_path = (result.folder or Path("?")) / "registration.json"
    try:
        reg = json.loads(reg_path.read_text())
    except (OSError, ValueError) as exc:
        raise RalpmrError(
            f"flow run {result.name} said its capture is ready, but {reg_path} is not readable "
            f"({exc}); is the server on this machine's filesystem?"
        ) from None
    result.status = reg.get("status", result.status)


#: the served round trip's parts, in order: (name, from mark, to mark); see :func:`served_parts`
PARTS = (
    ("start", "process_start", "client_start"),  # Python start + imports
    ("request", "client_start", "accepted"),  # health check, deployment lookup, run created
    ("claim", "requested", "claimed"),  # run created → claimed by the warm service
    ("engine", "claimed", "pipeline_start"),  # Prefect's engine, the input check task, the capture task
    ("pipeline", "pipeline_start", "written"),  # the capture itself, folder complete
    ("notify", "written", "seen"),  # ready event → client
    ("exit", "seen", "exit"),  # the client's answer printed
)


def served_parts(marks: dict) -> dict[str, float]:
    """Seconds per part of a served round trip (:data:`PARTS`), for the marks that are known.

    The client's marks (``process_start``, ``client_start``, ``accepted``, ``seen``) and the
    flow's (``requested``, ``claimed``, ``pipeline_start``, ``written``) are wall-clock times of
    the same machine.
    """
    out = {}
    for name, a, b in PARTS:
        if marks.get(a) is not None and marks.get(b) is not None:
            out[f"{name}_s"] = round(float(marks[b]) - float(marks[a]), 4)
    return out
