"""Serve every ralpmr flow as a deployment and watch ``cases/*/mri/`` for new MRI."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from ralpmr.log import get_logger
from ralpmr.orchestration import DEPLOYMENT, MriWatcher, start_server

log = get_logger("serve")


def deployments():
    """The RunnerDeployments the Prefect runner serves (``<flow>/ralpmr``); ``capture`` is the warm service's."""
    from .calibrate import calibrate_flow
    from .preop import preop_flow
    from .reprocess import reprocess_flow
    from .train_tooltips import train_tooltips

    flows = [preop_flow, calibrate_flow, reprocess_flow, train_tooltips]
    return [f.to_deployment(name=DEPLOYMENT) for f in flows]


def trigger_preop(case_dir: Path) -> None:
    """Start the ``preop`` deployment for *case_dir* without waiting for it."""
    from prefect.deployments import run_deployment

    fr = run_deployment(
        f"preop/{DEPLOYMENT}", parameters={"case": str(Path(case_dir).resolve())}, timeout=0, as_subflow=False
    )
    # a status line like serve's others (it said "ralpmr: WARNING: MRI ... changed" for a new case, which is no fault)
    print(
        f"ralpmr serve: new or changed MRI in {case_dir}: started pre-op flow run {getattr(fr, 'name', fr)}", flush=True
    )


def wait_for_deployment(name: str, timeout_s: float = 120.0) -> bool:
    """Block until deployment *name* (``flow/deployment``) exists on the server."""
    import time

    from prefect.client.orchestration import get_client

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            with get_client(sync_client=True) as client:
                client.read_deployment_by_name(name)
            return True
        except Exception:  # not registered yet (ObjectNotFound) or server busy
            time.sleep(0.5)
    return False


def _watch_when_served(watcher: MriWatcher) -> None:
    # serve() registers the deployments and then blocks; triggering before that would fail
    if not wait_for_deployment(f"preop/{DEPLOYMENT}"):
        log.warning("preop deployment never appeared; MRI watching is off")
        return
    watcher.run()


#: Extra services started with the server and stopped with it (e.g. a viewer app).  Each entry is
#: ``start(api_url: str, cases_dir: Path) -> stop`` where ``stop()`` ends what ``start`` began; an
#: ASGI app can run in a uvicorn thread or a process group of its own.  ``ralpmr serve`` starts
#: every entry after the Prefect server answers and stops them in reverse order on exit.
SIDECARS: list = []


def viewer_sidecar(api_url: str, cases_dir: Path):
    """The viewer (``ralpmr view``'s app) beside the flows on 127.0.0.1: one command for the OR.

    Its address goes to ``RALPMR_VIEWER_URL``, so the artifacts link to it; a missing web install or a
    busy port costs only the viewer, with one line saying why.
    """
    from ralpmr.errors import RalpmrError
    from ralpmr.viewer.app import start_viewer_thread

    try:
        url, stop = start_viewer_thread(cases_dir)
    except (RalpmrError, OSError) as exc:
        print(f"ralpmr serve: viewer not started: {exc}", flush=True)
        return lambda: None
    print(f"ralpmr serve: viewer at {url}/", flush=True)
    return stop


SIDECARS.append(viewer_sidecar)


def warm_up(cases_dir: Path) -> int:
    """Import the capture pipeline and load every case's pre-op into the cache; returns cases loaded.

    Done once at start so that the first capture pays neither the imports (~3-5 s) nor the read
    of its case's models.
    """
    import prefect.flow_engine  # noqa: F401
    import prefect.task_engine  # noqa: F401

    import ralpmr.pipeline.capture  # noqa: F401  (OpenCV, the scene and overlay writers)
    import ralpmr.register.fuzzy  # noqa: F401  (Open3D, scipy)
    import ralpmr.scene.plots  # noqa: F401
    import ralpmr.stereo.reconstruct  # noqa: F401
    from ralpmr.preop_cache import PREOP_CACHE

    n = 0
    for case in sorted(Path(cases_dir).glob("*/preop/preop.json")):
        try:
            PREOP_CACHE.get(case.parent)
            n += 1
        except Exception as exc:  # a broken case must not stop the server; its capture will say why
            log.warning("pre-op of %s not cached: %s", case.parent.parent, exc)
    return n


def start_capture_service(api_url: str | None = None, poll_s: float = 2.0):
    """Register ``capture/ralpmr`` and start the warm service that runs its flow runs in this process.

    With *api_url* the service is woken by the server's events for each new run; *poll_s* is
    its fallback look at the API.
    """
    from .capture import capture_flow
    from .capture_service import WarmCaptureService

    # called from sync code: Prefect's dispatch returns the deployment, not a coroutine
    deployment: Any = capture_flow.to_deployment(name=DEPLOYMENT)
    deployment_id = deployment.apply()
    service = WarmCaptureService(capture_flow, deployment_id, api_url=api_url, poll_s=poll_s, max_parallel=2)
    service.recover()
    service.start()
    return service


def warm_events() -> None:
    """Open this process's event connection now (its first event costs ~0.5 s), not at the first capture."""
    from prefect.events import emit_event

    emit_event(event="ralpmr.serve.started", resource={"prefect.resource.id": "ralpmr.serve"})


def serve_all(
    cases_dir: str | os.PathLike = "cases", port: int = 4200, *, settle_s: float = 3.0, sidecars: list | None = None
) -> None:
    """Start (or connect to) the local server, watch *cases_dir*, serve all deployments (blocks)."""
    import gc
    import signal
    import threading

    from ralpmr.orchestration import ui_settings, ui_url_for

    def _terminate(signum, frame):  # SIGTERM ends like Ctrl-C, so the finally below stops the server
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _terminate)
    cases_dir = Path(cases_dir)
    server = start_server(port)
    # before the first Prefect import: Prefect reads its settings once, at import
    os.environ["PREFECT_API_URL"] = server.api_url
    # the runs' "View at …" log lines: the UI the server opens (/v2 on 3.9), not the old one at /
    os.environ.setdefault("PREFECT_UI_URL", ui_url_for(server.api_url))
    os.environ.setdefault("PREFECT_RUNNER_POLL_FREQUENCY", "2")  # pre-op/calibrate runs start within 2 s
    # a busy SQLite server answers 503 now and then: retry longer than Prefect's default 5 times
    os.environ.setdefault("PREFECT_CLIENT_MAX_RETRIES", "12")
    from prefect import serve
    from prefect.settings import PREFECT_API_URL, PREFECT_UI_URL, temporary_settings

    urls = {PREFECT_API_URL: server.api_url, PREFECT_UI_URL: os.environ["PREFECT_UI_URL"]}
    settings = temporary_settings(updates=urls)  # when Prefect was imported before
    settings.__enter__()
    stops = []
    service = None
    watcher = MriWatcher(cases_dir, trigger_preop, settle_s=settle_s)
    try:
        ui_api = ui_settings(server.api_url).get("api_url")
        if ui_api and ui_api.rstrip("/") != server.api_url.rstrip("/"):
            log.warning(
                "the server on port %s tells its UI the API is at %s (it was started elsewhere "
                "without PREFECT_UI_API_URL); the UI may show nothing",
                port,
                ui_api,
            )
        for start in SIDECARS if sidecars is None else sidecars:
            stops.append(start(server.api_url, cases_dir))
        warm_up(cases_dir)
        warm_events()
        service = start_capture_service(server.api_url)
        watcher.prime()
        # everything is imported and loaded: the start-up's ~200 000 objects leave the collector, so a
        # full collection that falls in a capture scans only what came since (120 ms of it -> 50 ms)
        gc.collect()
        gc.freeze()
        threading.Thread(target=_watch_when_served, args=(watcher,), name="ralpmr-mri-watcher", daemon=True).start()
        print(
            f"ralpmr serve: Prefect UI at {ui_url_for(server.api_url)} (API {server.api_url}), "
            f"watching {cases_dir.resolve()}/*/mri/",
            flush=True,
        )
        serve(*deployments(), print_starting_message=False)
    finally:
        watcher.stop()
        if service is not None:
            service.stop()
        for stop in reversed(stops):
            try:
                stop()
            except Exception as exc:  # stopping one must not keep the others running
                log.warning("could not stop a sidecar: %s", exc)
        server.stop()
        settings.__exit__(None, None, None)
