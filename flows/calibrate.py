"""``calibrate`` flow: Zhang calibration of the stereo endoscope from checkerboard views."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

from prefect import flow, task
from prefect.artifacts import create_markdown_artifact, create_table_artifact
from pydantic import Field

from ralpmr.orchestration import yield_cpu_to_captures

from ._artifacts import artifact_key, markdown_table
from ._input_errors import fail_on_bad_input, retry_unless_bad_input


@task(retries=1, retry_delay_seconds=1, retry_condition_fn=retry_unless_bad_input)
def calibrate_task(images: str, board: str, square_mm: float, output: str, replace: bool = False) -> dict:
    from ralpmr.pipeline.calibrate import calibrate_and_save

    return calibrate_and_save(images, board, square_mm, output, replace=replace, how="the flow's replace=true")[1]


@flow(name="calibrate", log_prints=True)
@fail_on_bad_input
def calibrate_flow(
    images: Annotated[str, Field(description="folder of checkerboard stereo pairs (left_NN.png, right_NN.png)")],
    board: Annotated[str, Field(description="inner corners COLSxROWS, e.g. 9x6")],
    square_mm: Annotated[float, Field(description="side of one checkerboard square, mm")],
    output: Annotated[
        str | None, Field(description="calibration.json to write; None: calibration.json beside the images folder")
    ] = None,
    replace: Annotated[
        bool, Field(description="replace an existing calibration.json (earlier captures keep their own copy)")
    ] = False,
) -> dict:
    """Calibrate from the stereo views in *images*; write calibration.json (+ ROS YAMLs) to *output*.

    *board* is ``"COLSxROWS"`` inner corners; *output* defaults to ``<images>/../calibration.json``.
    """
    yield_cpu_to_captures()  # served: the surgeon's captures come first
    output = output or str(Path(images).resolve().parent / "calibration.json")
    report = calibrate_task(images, board, square_mm, output, replace)
    errors = report.get("per_view_error_px", {})
    views = [{"view": v, "used": True, **errors.get(v, {})} for v in report.get("views_used", [])] + [
        {"view": r.get("view"), "used": False, "reason": r.get("reason"), **errors.get(r.get("view"), {})}
        for r in report.get("views_rejected", [])
    ]
    create_table_artifact(
        table=views,
        key=artifact_key("calibration-views", Path(images).resolve().parent.name),
        description="per-view reprojection error and whether it was used",
    )
    summary = [
        {
            "rms_px": report.get("rms_px"),
            "left_rms_px": report.get("left_rms_px"),
            "right_rms_px": report.get("right_rms_px"),
            "views_used": len(report.get("views_used", [])),
            "views_rejected": len(report.get("views_rejected", [])),
            "baseline_mm": report.get("baseline_mm"),
        }
    ]
    md = [
        f"# Stereo calibration ({Path(images).name})",
        "",
        markdown_table(summary),
        "",
        f"Written: `{output}`",
        "",
        "## Views",
        "",
        markdown_table(views) if views else "_no per-view report_",
    ]
    create_markdown_artifact(
        markdown="\n".join(md), key=artifact_key("calibration", Path(images).resolve().parent.name)
    )
    return report
