"""``reprocess`` flow: re-run a set of captures (reconstruction, registration, scenes) in parallel.

Each capture is re-run from the stereo pair stored in its folder into a *new* capture folder
``<id>.re-<timestamp>`` (captures are never overwritten). The Dask task runner spreads the
captures over ``workers`` processes — the path for data that outgrows one machine (point
``address`` at a Dask scheduler to use a cluster).
"""

from __future__ import annotations

from pathlib import Path

from prefect import flow, task
from prefect.artifacts import create_table_artifact

from ._artifacts import artifact_key

#: the part of a capture id that marks a re-run of another capture (``<id>.re-<timestamp>``)
RERUN_MARK = ".re-"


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


@task(retries=1, retry_delay_seconds=2)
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
def reprocess_flow(cases: list[str]) -> list[dict]:
    """Re-run every capture of *cases*; returns one row per capture."""
    pairs = list_captures(cases)
    futures = [reprocess_capture.submit(case, cap) for case, cap in pairs]
    rows = [f.result() for f in futures]
    create_table_artifact(table=rows, key=artifact_key("reprocess"), description="reprocessed captures")
    return rows


def reprocess_with_dask(cases: list[str], workers: int = 2, address: str | None = None) -> list[dict]:
    """Run :func:`reprocess_flow` on a local Dask cluster of *workers* processes (or at *address*)."""
    from prefect_dask import DaskTaskRunner

    runner = (
        DaskTaskRunner(address=address)
        if address
        else DaskTaskRunner(
            cluster_kwargs={"n_workers": workers, "threads_per_worker": 1, "processes": True, "dashboard_address": None}
        )
    )
    return reprocess_flow.with_options(task_runner=runner)(cases)
