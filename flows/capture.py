"""``capture`` flow: reconstruct → register → scene for one stereo pair, with artifacts."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

from prefect import flow, get_run_logger, task
from prefect.artifacts import (
    create_markdown_artifact,
    create_progress_artifact,
    create_table_artifact,
    update_progress_artifact,
)
from pydantic import Field

from ._artifacts import (
    artifact_key,
    image_markdown,
    live_url,
    photo_markdown,
    publish_scene_links,
    scene_url,
    viewer_url,
)
from ._input_errors import retry_unless_bad_input


@task(retries=1, retry_delay_seconds=1, retry_condition_fn=retry_unless_bad_input)
def check_inputs(case: str, left: str, right: str, calibration: str | None) -> None:
    """Fail fast (before any work) on a missing pre-op, missing images or an invalid calibration.

    Decoding the images is left to the capture, which checks them (and their size against the
    calibration) first, before any work: decoding them twice would cost the surgeon ~0.1 s.
    """
    from ralpmr.case import open_case
    from ralpmr.errors import InputDataError
    from ralpmr.io.calibration import load_calibration

    c = open_case(case, need=("preop",))
    load_calibration(calibration or c.require_calibration())
    for image in (left, right):
        if not Path(image).is_file():
            raise InputDataError("image not found", path=image)
        if Path(image).stat().st_size == 0:
            raise InputDataError("image file is empty", path=image)


class _ProgressArtifact:
    """The capture's progress artifact, updated from a thread so the API calls don't delay the stages."""

    def __init__(self, key: str):
        import queue
        import threading
        from contextvars import copy_context

        self._queue: queue.Queue = queue.Queue()
        self._thread = threading.Thread(
            target=copy_context().run, args=(self._send, key), daemon=True, name="capture-progress"
        )
        self._thread.start()

    def _send(self, key: str) -> None:
        try:
            self._publish(key)
        except Exception as exc:  # progress is for the eye: an artifact store that fails must not fail the capture
            get_run_logger().warning("capture progress is not shown: %s: %s", type(exc).__name__, exc)

    def _publish(self, key: str) -> None:
        # called from sync code: Prefect's dispatch returns the id, not a coroutine
        artifact_id: Any = create_progress_artifact(progress=0.0, key=key, description="capture stages done (%)")
        while True:
            values = [self._queue.get()]
            while not self._queue.empty():  # a backlog: only its latest value matters
                values.append(self._queue.get())
            done = None in values
            latest = [v for v in values if v is not None]
            if latest:
                update_progress_artifact(artifact_id, progress=latest[-1])
            if done:
                return

    def update(self, percent: float) -> None:
        self._queue.put(percent)

    def finish(self, timeout_s: float = 5.0) -> None:
        self._queue.put(100.0)
        self._queue.put(None)
        self._thread.join(timeout_s)


@task
def run_capture_task(
    case: str, left: str, right: str, calibration: str | None, capture_id: str | None, served: dict | None = None
) -> dict:
    import time

    from ralpmr.pipeline.capture import run_capture
    from ralpmr.preop_cache import PREOP_CACHE

    progress = _ProgressArtifact(artifact_key("capture-progress", Path(case).name))

    def on_stage(name: str, fraction: float) -> None:
        progress.update(100.0 * fraction)

    if served:
        served = {**served, "pipeline_start_s": time.time() - served["requested_at"]}
    # in `ralpmr serve` the cache is warm: the case's pre-op models are read once per change of preop/
    res = run_capture(
        case,
        left,
        right,
        calibration,
        capture_id,
        progress_callback=on_stage,
        source="flow",
        preop_loader=PREOP_CACHE.get,
        served=served,
    )
    if served:  # the surgeon's answer first; the progress artifact, the task's end and the artifacts after
        announce_ready(res.capture_id, res.folder, res.registration.status, served, written=time.time())
    progress.finish()
    return {
        "capture_id": res.capture_id,
        "folder": str(res.folder),
        "registration": res.registration.to_json(),
        "reconstruction": res.reconstruction.summary(),
    }


def _inline_image(folder: Path):
    """``image(name, alt)`` for the report renderer: the capture's PNGs inline (the UI renders them offline)."""

    def image(name: str, alt: str) -> str:
        if name == "overlay.png":
            return photo_markdown(folder / name, alt)
        return image_markdown((folder / name).read_bytes(), alt)

    return image


def announce_ready(capture_id: str, folder: Path, status: str | None, served: dict, *, written: float) -> None:
    """Emit :data:`ralpmr.served_capture.READY_EVENT` for this flow run: its capture folder is complete.

    ``capture --via-server`` returns on it (scene + overlay are on disk); its payload carries the
    flow's marks (epoch seconds: requested, claimed, pipeline start, written) for the client's
    timings.  An event that does not go out costs only speed: the client then waits for COMPLETED.
    """
    from prefect.events import emit_event

    from ralpmr.served_capture import READY_EVENT

    requested = served["requested_at"]
    marks = {"requested": requested, "written": written}
    for mark, key in (("claimed", "claimed_s"), ("pipeline_start", "pipeline_start_s")):
        if served.get(key) is not None:
            marks[mark] = requested + served[key]
    try:
        emit_event(
            event=READY_EVENT,
            resource={"prefect.resource.id": f"prefect.flow-run.{served['flow_run_id']}"},
            payload={"capture_id": capture_id, "folder": str(folder), "status": status, "marks": marks},
        )
    except Exception as exc:  # never fail a written capture over its notification
        get_run_logger().warning("could not announce capture %s as ready: %s", capture_id, exc)
    from .capture_service import SERVED_RUN

    run = SERVED_RUN.get()
    if run is not None:
        run.release()  # the case's next capture may start: this one only publishes from here on


@task
def publish_capture_artifacts(case: str, result: dict) -> None:
    from ralpmr.case import open_case
    from ralpmr.pipeline.records import Registration
    from ralpmr.pipeline.report import report_markdown

    folder = Path(result["folder"])
    reg = Registration.from_json(result["registration"])
    name = Path(case).name
    timing_rows = [{"stage": k, "seconds": float(v)} for k, v in reg.timings_s.items()]
    timing_rows += [
        {"stage": f"served {k}", "seconds": float(v)} for k, v in (reg.get("served") or {}).items() if k.endswith("_s")
    ]
    present = {p.name for p in folder.iterdir()}
    # the one report renderer (report.md's), with the images inline and the viewer's link
    md = report_markdown(
        open_case(case).display_name,
        reg,
        result["reconstruction"],
        files=present - {"scene.glb"},
        image=_inline_image(folder),
    )
    page = viewer_url(case, result["capture_id"])
    md += (
        f"\n**[Open in the viewer]({page})** (3D, endoscope view, MR planes, alignment, VR) · "
        f"[live]({live_url(case)}) (each new capture as it is written) · "
        f"Scene: [scene.glb]({scene_url(case, result['capture_id'])}) · folder `{folder}`\n"
    )
    create_markdown_artifact(
        markdown=md, key=artifact_key("capture", name), description=f"Capture {result['capture_id']}"
    )
    create_table_artifact(table=timing_rows, key=artifact_key("capture-timings", name), description="seconds per stage")
    publish_scene_links("capture", case, result["capture_id"], f"capture {result['capture_id']} in the viewer")


def _served_info() -> dict | None:
    """Flow run id, request time and the seconds from the request to the claim and to now (None outside a run)."""
    import time

    from prefect.context import FlowRunContext

    from .capture_service import SERVED_RUN

    ctx = FlowRunContext.get()
    fr = getattr(ctx, "flow_run", None)
    if fr is None or fr.created is None:
        return None
    requested_at = fr.created.timestamp()
    info = {"flow_run_id": str(fr.id), "requested_at": requested_at, "queue_s": max(0.0, time.time() - requested_at)}
    run = SERVED_RUN.get()
    if run is not None and run.claimed_at is not None:
        info["claimed_s"] = max(0.0, run.claimed_at - requested_at)
    return info


def _reason(result: dict) -> str:
    return result["registration"].get("reason") or "no reason recorded"


def capture_completed_state(result: dict):
    """The final state of a capture run whose capture is written: COMPLETED, named for its registration.

    A failed registration still completes the run (the capture, its banner overlay and report are
    written), but a green "Completed" beside the successes in the UI's runs list hid it: the state
    is then named ``Registration failed`` and its message ends with the reason. The message starts
    with ``capture <id> registration <status>`` either way (what ``capture --via-server`` reads).
    """
    from prefect.states import Completed

    from ralpmr.orchestration import CAPTURE_MESSAGE

    status = result["registration"].get("status")
    summary = {"capture_id": result["capture_id"], "folder": result["folder"], "status": status}
    message = CAPTURE_MESSAGE.format(capture_id=result["capture_id"], status=status)
    if status == "ok":
        return Completed(message=message, data=summary)
    return Completed(message=f"{message} — {_reason(result)}", data=summary, name=f"Registration {status}")


# persist_result=False: nothing reads a capture run's result (clients read its message), and the
# default would cost an API read of the server's result storage per run
@flow(name="capture", log_prints=True, persist_result=False)
def capture_flow(
    case: Annotated[str, Field(description="the case folder, e.g. /data/cases/demo (with preop/ already fitted)")],
    left: Annotated[str, Field(description="left endoscope image (PNG/JPEG), e.g. /data/cases/demo/intraop/left.png")],
    right: Annotated[str, Field(description="right endoscope image of the same instant")],
    calibration: Annotated[
        str | None, Field(description="stereo calibration JSON; None: the case's calibration.json")
    ] = None,
    capture_id: Annotated[
        str | None, Field(description="name of the capture folder; None: the UTC time, e.g. 20261218T063738.555Z")
    ] = None,
):
    """One intra-operative capture of *case* from the stereo pair *left*/*right*.

    Completes with the message ``capture <id> registration <status>`` (what ``capture --via-server``
    reads; a failed registration names the state and gives the reason, see
    `capture_completed_state`); bad input fails the run with the one-line error the CLI would print
    as its message.
    """
    from prefect.states import Failed

    from ralpmr.errors import RalpmrError, os_error_line
    from ralpmr.orchestration import CAPTURE_COMPLETE_FAILED_MESSAGE

    from .capture_service import SERVED_RUN

    logger = get_run_logger()
    served = _served_info()
    try:
        check_inputs(case, left, right, calibration)
        result = run_capture_task(case, left, right, calibration, capture_id, served)
    except RalpmrError as exc:
        logger.error("capture of %s failed: %s", case, exc)
        return Failed(message=str(exc))
    except OSError as exc:  # disk full, permission denied: name the file, as the CLI does
        logger.error("capture of %s failed: %s", case, os_error_line(exc))
        return Failed(message=os_error_line(exc))
    status = result["registration"].get("status")
    run = SERVED_RUN.get()
    if run is not None:
        run.wait_for_previous()  # the case's artifacts in request order (its previous run may still publish)
    try:
        publish_capture_artifacts(case, result)
    except Exception as exc:  # the capture is complete (a client may have returned on it): say both
        logger.error("capture %s is complete but its artifacts failed: %s", result["capture_id"], exc)
        return Failed(
            message=CAPTURE_COMPLETE_FAILED_MESSAGE.format(
                capture_id=result["capture_id"],
                folder=result["folder"],
                status=status,
                error=f"{type(exc).__name__}: {exc}",
            )
        )
    state = capture_completed_state(result)
    if status == "ok":
        logger.info("capture %s: registration %s", result["capture_id"], status)
    else:
        logger.warning("capture %s: registration %s: %s", result["capture_id"], status, _reason(result))
    return state
