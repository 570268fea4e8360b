"""Serve every ralpmr flow as a deployment and watch ``cases/*/mri/`` for new MRI."""

from __future__ import annotations

import os
from pathlib import Path

from ralpmr.log import get_logger
from ralpmr.orchestration import DEPLOYMENT, MriWatcher, start_server

log = get_logger("serve")


def deployments():
    """The RunnerDeployments ``ralpmr serve`` serves (``<flow>/ralpmr``)."""
    from .calibrate import calibrate_flow
    from .capture import capture_flow
    from .preop import preop_flow
    from .reprocess import reprocess_flow
    from .train_tooltips import train_tooltips

    flows = [preop_flow, capture_flow, calibrate_flow, reprocess_flow, train_tooltips]
    return [f.to_deployment(name=DEPLOYMENT) for f in flows]


def trigger_preop(case_dir: Path) -> None:
    """Start the ``preop`` deployment for *case_dir* without waiting for it."""
    from prefect.deployments import run_deployment

    fr = run_deployment(f"preop/{DEPLOYMENT}", parameters={"case": str(Path(case_dir).resolve())}, timeout=0,
                        as_subflow=False)
    log.warning("MRI in %s changed: started pre-op flow run %s", case_dir, fr.name)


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


def serve_all(cases_dir: str | os.PathLike = "cases", port: int = 4200, *, settle_s: float = 3.0) -> None:
    """Start (or connect to) the local server, watch *cases_dir*, serve all deployments (blocks)."""
    from prefect import serve

    server = start_server(port)
    os.environ["PREFECT_API_URL"] = server.api_url
    watcher = MriWatcher(Path(cases_dir), trigger_preop, settle_s=settle_s)
    watcher.prime()
    import threading

    threading.Thread(target=_watch_when_served, args=(watcher,), name="ralpmr-mri-watcher", daemon=True).start()
    viewer_url, stop_viewer = _start_viewer(cases_dir)
    print(f"ralpmr serve: Prefect UI at {server.api_url[:-4]}, watching {Path(cases_dir).resolve()}/*/mri/", flush=True)
    if viewer_url:
        print(f"ralpmr serve: viewer at {viewer_url}/", flush=True)
    try:
        serve(*deployments(), print_starting_message=False)
    finally:
        stop_viewer()
        watcher.stop()
        server.stop()


def _start_viewer(cases_dir):
    """The viewer beside the flows (one command for the OR); a missing web install only costs the viewer."""
    from ralpmr.errors import RalpmrError
    from ralpmr.viewer.app import start_viewer_thread

    try:
        return start_viewer_thread(cases_dir)
    except (RalpmrError, OSError) as exc:
        print(f"ralpmr serve: viewer not started: {exc}", flush=True)
        return None, lambda: None
