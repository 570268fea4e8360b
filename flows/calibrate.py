"""``calibrate`` flow: Zhang calibration of the stereo endoscope from checkerboard views."""

from __future__ import annotations

from pathlib import Path

from prefect import flow, task
from prefect.artifacts import create_markdown_artifact, create_table_artifact

from ._artifacts import artifact_key, markdown_table


@task(retries=1, retry_delay_seconds=1)
def calibrate_task(images: str, board: str, square_mm: float, output: str) -> dict:
    from ralpmr.stereo.calibrate import calibrate_and_save

    return calibrate_and_save(images, board, square_mm, output)


@flow(name="calibrate", log_prints=True)
def calibrate_flow(images: str, board: str, square_mm: float, output: str | None = None) -> dict:
    """Calibrate from the stereo views in *images*; write calibration.json (+ ROS YAMLs) to *output*.

    *board* is ``"COLSxROWS"`` inner corners; *output* defaults to ``<images>/../calibration.json``.
    """
    output = output or str(Path(images).resolve().parent / "calibration.json")
    report = calibrate_task(images, board, square_mm, output)
    views = report.get("views", [])
    create_table_artifact(table=views, key=artifact_key("calibration-views", Path(images).resolve().parent.name),
                          description="per-view reprojection error and whether it was used")
    summary = [{k: report.get(k) for k in ("rms_px", "rms_left_px", "rms_right_px", "n_used", "n_rejected", "baseline_mm")}]
    md = [f"# Stereo calibration ({Path(images).name})", "", markdown_table(summary), "",
          f"Written: `{output}`", "", "## Views", "", markdown_table(views) if views else "_no per-view report_"]
    create_markdown_artifact(markdown="\n".join(md), key=artifact_key("calibration", Path(images).resolve().parent.name))
    return report
