"""``capture`` flow: reconstruct → register → scene for one stereo pair, with artifacts."""

from __future__ import annotations

from pathlib import Path

from prefect import flow, get_run_logger, task
from prefect.artifacts import create_link_artifact, create_markdown_artifact, create_progress_artifact, \
    create_table_artifact, update_progress_artifact

from ._artifacts import artifact_key, image_markdown, markdown_table, viewer_url


@task(retries=1, retry_delay_seconds=1)
def check_inputs(case: str, left: str, right: str, calibration: str | None) -> None:
    """Fail fast (before any work) on a missing pre-op, unreadable images or a mismatched calibration."""
    from ralpmr.case import open_case
    from ralpmr.io.calibration import load_calibration
    from ralpmr.stereo.reconstruct import load_stereo_pair

    c = open_case(case, need=("preop",))
    load_stereo_pair(left, right, load_calibration(calibration or c.require_calibration()))


@task
def run_capture_task(case: str, left: str, right: str, calibration: str | None, capture_id: str | None) -> dict:
    from ralpmr.capture import STAGES, run_capture

    progress_id = create_progress_artifact(progress=0.0, key=artifact_key("capture-progress", Path(case).name),
                                           description="capture stages done (%)")

    def on_stage(name: str, fraction: float) -> None:
        update_progress_artifact(progress_id, progress=100.0 * fraction)

    res = run_capture(case, left, right, calibration, capture_id, progress_callback=on_stage)
    update_progress_artifact(progress_id, progress=100.0)
    return {"capture_id": res.capture_id, "folder": str(res.folder), "registration": res.registration,
            "reconstruction": res.reconstruction}


@task
def publish_capture_artifacts(case: str, result: dict) -> None:
    folder = Path(result["folder"])
    reg = result["registration"]
    name = Path(case).name
    timing_rows = [{"stage": k, "seconds": float(v)} for k, v in reg.get("timings_s", {}).items()]
    reg_rows = [{"quantity": k, "value": reg.get(k)} for k in
                ("status", "reason", "mean_residual_mm", "median_residual_mm", "p95_residual_mm", "inlier_fraction",
                 "coverage") if k in reg]
    rec = result["reconstruction"]
    md = [f"# Capture {result['capture_id']} ({name})", "",
          f"**Registration {reg.get('status')}**" + (f": {reg['reason']}" if reg.get("reason") else ""), "",
          "## Registration", "", markdown_table(reg_rows), "",
          "## Reconstruction", "", markdown_table([{"points": rec.get("counts", {}).get("points"),
                                                   "valid_fraction": rec.get("valid_fraction"),
                                                   "warnings": ", ".join(rec.get("warnings", [])) or "none"}]), "",
          "## Timings", "", markdown_table(timing_rows), "", "## Overlay", "",
          image_markdown((folder / "overlay.png").read_bytes(), "overlay")]
    hist = folder / "error_histogram.png"
    if hist.is_file():
        md += ["", "## Registration error", "", image_markdown(hist.read_bytes(), "registration error histogram")]
    page = viewer_url(case, result["capture_id"])
    md += ["", f"**[Open in the viewer]({page})** (3D, endoscope view, MR planes, alignment, VR) · "
           f"Scene: [scene.glb]({(folder / 'scene.glb').resolve().as_uri()}) · folder `{folder}`"]
    create_markdown_artifact(markdown="\n".join(md), key=artifact_key("capture", name),
                             description=f"Capture {result['capture_id']}")
    create_table_artifact(table=timing_rows, key=artifact_key("capture-timings", name), description="seconds per stage")
    create_link_artifact(link=(folder / "scene.glb").resolve().as_uri(), link_text="scene.glb",
                         key=artifact_key("capture-scene", name))
    create_link_artifact(link=page, link_text=f"capture {result['capture_id']} in the viewer",
                         key=artifact_key("capture-viewer", name))


@flow(name="capture", log_prints=True)
def capture_flow(case: str, left: str, right: str, calibration: str | None = None, capture_id: str | None = None) -> dict:
    """One intra-operative capture of *case* from the stereo pair *left*/*right*."""
    logger = get_run_logger()
    check_inputs(case, left, right, calibration)
    result = run_capture_task(case, left, right, calibration, capture_id)
    publish_capture_artifacts(case, result)
    logger.info("capture %s: registration %s", result["capture_id"], result["registration"].get("status"))
    return {"capture_id": result["capture_id"], "folder": result["folder"],
            "status": result["registration"].get("status")}
