"""``reprocess`` flow: re-run a set of captures (reconstruction, registration, scenes) in parallel.

Each capture is re-run from the stereo pair stored in its folder into a *new* capture folder
``<id>.re-<timestamp>`` (captures are never overwritten). The Dask task runner spreads the
captures over ``workers`` processes — the path for data that outgrows one machine (point
``address`` at a Dask scheduler to use a cluster).

One Prefect API serves the parent and every worker: ``PREFECT_API_URL`` when it is set, else
one server that :func:`reprocess_with_dask` starts and stops.  Left to Prefect, the parent and
each Dask worker process started a temporary server of its own (5-10 s each, in series with the
work), and the scheduler's HTTP service took port 8787.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

from prefect import flow, task
from prefect.artifacts import create_table_artifact
from pydantic import Field

from ralpmr.case import RERUN_MARK
from ralpmr.log import get_logger
from ralpmr.orchestration import yield_cpu_to_captures

from ._artifacts import artifact_key
from ._input_errors import fail_on_bad_input, retry_unless_bad_input

if TYPE_CHECKING:
    from ralpmr.orchestration import ServerProcess

log = get_logger("reprocess")

#: no HTTP routes (dashboard, metrics, proxy) on the local cluster's scheduler and workers; distributed
#: still binds an HTTP service per node, so it goes to an ephemeral port on 127.0.0.1, not to 8787
QUIET_HTTP: dict[str, list] = {"distributed.scheduler.http.routes": [], "distributed.worker.http.routes": []}


def list_captures(cases: list[str]) -> list[tuple[str, str]]:
    """(case, capture folder) for every complete capture of *cases* that is not itself a re-run.

    Partial folders are skipped, and so are earlier re-runs: re-running those too made every
    ``ralpmr reprocess`` double the captures (``a``, ``a.re-1``, then ``a.re-1.re-2`` ...).
    """
    out = []
    for case in cases:
        for cap in sorted((Path(case) / "captures").glob("*")):
            if cap.name.startswith(".") or RERUN_MARK in cap.name:
                continue
            if cap.is_dir() and (cap / "registration.json").is_file():
                out.append((str(Path(case).resolve()), str(cap.resolve())))
    return out


@task(retries=1, retry_delay_seconds=2, retry_condition_fn=retry_unless_bad_input)
def reprocess_capture(case: str, capture: str) -> dict:
    from ralpmr.pipeline.capture import new_capture_id, run_capture

    cap = Path(capture)
    left = next(cap.glob("left.*"))
    right = next(cap.glob("right.*"))
    res = run_capture(case, left, right, capture_id=f"{cap.name}{RERUN_MARK}{new_capture_id()}")
    reg = res.registration
    return {
        "case": Path(case).name,
        "source": cap.name,
        "capture_id": res.capture_id,
        "status": reg.status,
        "mean_residual_mm": reg.mean_residual_mm,
        "seconds": reg.timings_s.get("total"),
    }


@flow(name="reprocess", log_prints=True)
@fail_on_bad_input
def reprocess_flow(
    cases: Annotated[list[str], Field(description='case folders whose captures to re-run, e.g. ["/data/cases/demo"]')],
) -> list[dict]:
    """Re-run every capture of *cases*; returns one row per capture (a folder that is no case with
    pre-op models fails the run, naming it, as ``ralpmr reprocess`` does)."""
    from ralpmr.case import open_case

    for case in cases:
        open_case(case, need=("preop",))
    yield_cpu_to_captures()  # served: the surgeon's captures come first
    pairs = list_captures(cases)
    futures = [reprocess_capture.submit(case, cap) for case, cap in pairs]
    rows = [f.result() for f in futures]
    create_table_artifact(table=rows, key=artifact_key("reprocess"), description="reprocessed captures")
    return rows


def warm_worker() -> None:
    """Import what a capture task needs (3-5 s cold), on a worker while the Prefect server starts."""
    import prefect.task_engine  # noqa: F401

    import ralpmr.pipeline.capture  # noqa: F401


def drain_prefect() -> None:
    """Send this process's queued Prefect logs and events now, while the server they go to still runs.

    Left queued (Prefect sends them every ~2 s), they met a stopped server at exit, and Prefect's
    log worker then retried for over a minute before the process could end.
    """
    from prefect.events.worker import EventsWorker
    from prefect.logging.handlers import APILogWorker

    APILogWorker.drain_all(timeout=5, at_exit=False)
    EventsWorker.drain_all(timeout=5, at_exit=False)


def worker_api(api_url: str) -> dict:
    """Run on a worker: does it reach *api_url*, and which API do its own settings name."""
    from prefect.settings import get_current_settings

    from ralpmr.orchestration import api_healthy

    return {"reaches": api_healthy(api_url, timeout_s=5.0), "settings_api_url": get_current_settings().api.url}


def check_workers_reach(client, api_url: str) -> dict:
    """:func:`worker_api` on every worker of *client*; raises one clear error when one cannot reach *api_url*."""
    from ralpmr.errors import RalpmrError

    answers = client.run(worker_api, api_url)
    lost = sorted(w for w, a in answers.items() if not a["reaches"])
    if lost:
        raise RalpmrError(
            f"the Dask workers {', '.join(lost)} cannot reach the Prefect API at {api_url}; "
            "set PREFECT_API_URL to a Prefect server they can reach"
        )
    return answers


@contextlib.contextmanager
def dask_client(workers: int, address: str | None, env: dict[str, str]) -> Iterator:
    """A Dask client of the scheduler at *address*, or of a local cluster of *workers* processes (closed on exit).

    *env* goes into the local workers' environment before they import anything.
    """
    import dask
    from distributed import Client, LocalCluster

    if address:
        with Client(address) as client:
            yield client
        return
    with dask.config.set(QUIET_HTTP):
        cluster = LocalCluster(
            n_workers=workers,
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            dashboard_address="127.0.0.1:0",
            scheduler_kwargs={"dashboard": False},
            env=env,
        )
    with cluster, Client(cluster) as client:
        yield client


def _api_for_run(server: ServerProcess | None) -> tuple[str, ServerProcess | None]:
    """The API URL of this run and the server to wait for and stop (None: a configured API)."""
    from prefect.settings import get_current_settings

    from ralpmr.orchestration import ServerUnreachable, api_healthy, free_port, launch_server

    configured = get_current_settings().api.url  # PREFECT_API_URL as Prefect sees it (environment or profile)
    if configured:
        if server is not None:  # launched before Prefect's settings were read, which name an API after all
            server.stop()
        if not api_healthy(configured, timeout_s=5.0):
            raise ServerUnreachable(f"no Prefect server answers at {configured} (PREFECT_API_URL)")
        return configured, None
    server = server or launch_server(free_port())
    return server.api_url, server


def _run_on_dask(cases: list[str], client, api_url: str, server: ServerProcess | None) -> list[dict]:
    """Warm the workers while *server* starts, check that they reach *api_url*, run the flow on them."""
    from prefect.settings import PREFECT_API_URL, temporary_settings
    from prefect_dask import DaskTaskRunner

    # each worker imports the pipeline while the server starts and the flow run is made; its first capture
    # task queues behind that (one thread per worker), so nothing waits for it here
    warming = [client.submit(warm_worker, workers=[w], pure=False) for w in client.scheduler_info()["workers"]]
    if server is not None:
        server.wait_healthy()
        log.info("Prefect server answers")
    check_workers_reach(client, api_url)
    log.info("%d Dask workers reach the API", len(warming))
    runner = DaskTaskRunner(address=client.scheduler.address)
    with temporary_settings(updates={PREFECT_API_URL: api_url}):
        rows = reprocess_flow.with_options(task_runner=runner)(cases)
    # a cluster's workers outlive this run: their task logs must not wait for a server about to stop
    client.gather([client.submit(drain_prefect, workers=[w], pure=False) for w in client.scheduler_info()["workers"]])
    del warming  # done long ago: the capture tasks ran after them
    return rows


def _stop_server(server: ServerProcess, *, keep_log: bool) -> None:
    """Send what this process has queued for *server*, stop it, remove its log unless *keep_log*."""
    drain_prefect()
    server.stop()
    log.info("Prefect server stopped")
    if not keep_log and server.log_path is not None:  # a log per run and port would pile up in PREFECT_HOME
        server.log_path.unlink(missing_ok=True)


def reprocess_with_dask(
    cases: list[str], workers: int = 2, address: str | None = None, server: ServerProcess | None = None
) -> list[dict]:
    """Run :func:`reprocess_flow` on a local Dask cluster of *workers* processes (or at *address*).

    The flow and its tasks use ``PREFECT_API_URL`` when it is set; otherwise one Prefect server is
    launched on a free port of 127.0.0.1 (in ``PREFECT_HOME``, like Prefect's own temporary one) and
    starts while the workers import the pipeline.  *server* is one launched by the caller for this
    (``ralpmr reprocess`` launches it before importing Prefect, so that it starts during those
    imports too).  Either is stopped before this returns, and so is the local cluster.  Every worker
    is checked to reach the API before the flow starts.  No captures: nothing is run, ``[]``.
    """
    if not list_captures(cases):
        if server is not None:
            _stop_server(server, keep_log=False)
        return []
    api_url, server = _api_for_run(server)
    log.info("Prefect API %s (%s)", api_url, "started for this run" if server else "PREFECT_API_URL")
    failed = True
    try:
        with dask_client(workers, address, {"PREFECT_API_URL": api_url}) as client:
            rows = _run_on_dask(cases, client, api_url, server)
        log.info("Dask cluster closed")
        failed = False
        return rows
    finally:
        if server is not None:
            _stop_server(server, keep_log=failed)
