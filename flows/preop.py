"""``preop`` flow: fit the pre-op models when an MRI case arrives or changes."""

from __future__ import annotations

import json
from pathlib import Path

from prefect import flow, get_run_logger, task
from prefect.artifacts import create_markdown_artifact, create_table_artifact

from ralpmr import __version__
from ralpmr.orchestration import yield_cpu_to_captures

from ._artifacts import artifact_key, live_url, markdown_table, publish_scene_links, scene_url, viewer_url


@task(retries=2, retry_delay_seconds=2)
def hash_inputs(case: str) -> str:
    """Content hash of the MRI folder and case.json (retried: files may still be arriving)."""
    from ralpmr.pipeline.structures import preop_inputs_sha256

    return preop_inputs_sha256(case)


@task
def fit_models(case: str, inputs_sha256: str) -> dict:
    """Fit every organ (the expensive step), or reuse ``preop.json`` when it was made from these inputs.

    The one cache is the pipeline's (:func:`ralpmr.pipeline.preop.run_preop`, keyed by the inputs'
    hash, the software version and the options, with every file present); the hash is the one
    :func:`hash_inputs` computed.
    """
    from ralpmr.pipeline.preop import run_preop

    summary = run_preop(case, inputs_sha256=inputs_sha256)
    return json.loads(json.dumps(summary, default=str))


@task
def publish_preop_artifacts(case: str, summary: dict) -> None:
    case_path = Path(case)
    organs = summary.get("organs", {})
    rows = [
        {
            "organ": k,
            "method": v.get("method"),
            "n_params": v.get("n_params"),
            "mean_mm": v.get("fit_error_mm", {}).get("mean"),
            "p95_mm": v.get("fit_error_mm", {}).get("p95"),
            "max_mm": v.get("fit_error_mm", {}).get("max"),
            "contour_points": v.get("n_contour_points"),
            "seconds": v.get("seconds"),
        }
        for k, v in organs.items()
    ]
    errors = summary.get("errors", {})
    md = [
        f"# Pre-op models: {case_path.name}",
        "",
        f"ralpmr {__version__}",
        "",
        "## Fit error per organ (contour points → model surface)",
        "",
        markdown_table(rows),
    ]
    if errors:
        md += ["", "## Organs not modelled", "", markdown_table([{"organ": k, "error": v} for k, v in errors.items()])]
    if summary.get("measurements"):
        md += [
            "",
            "## Nerve sparing: shortest distances (mm)",
            "",
            markdown_table(
                [{"from → to": m["name"], "mm": m["distance_mm"]} for m in summary["measurements"]], fmt="{:.1f}"
            ),
        ]
    scene = case_path / "preop" / "scene.glb"
    md += [
        "",
        f"**[Open in the viewer]({viewer_url(case_path)})** (3D, MR planes, nerve-sparing distances, VR) · "
        f"**[Live]({live_url(case_path)})** (the newest capture, each new one as it is written) · "
        f"Planning scene: [{scene.name}]({scene_url(case_path)}) · file `{scene.resolve()}`",
    ]
    key = artifact_key("preop", case_path.name)
    create_markdown_artifact(markdown="\n".join(md), key=key, description=f"Pre-op summary of {case_path.name}")
    create_table_artifact(
        table=rows, key=artifact_key("preop-fit", case_path.name), description="fit error per organ (mm)"
    )
    publish_scene_links("preop", case_path, None, f"{case_path.name} in the viewer")


@flow(name="preop", log_prints=True)
def preop_flow(case: str) -> dict:
    """Fit the pre-op models of *case*; reruns only when the MRI/contours (or case.json) changed."""
    yield_cpu_to_captures()  # served: the surgeon's captures come first
    from ralpmr.case import open_case

    logger = get_run_logger()
    c = open_case(case, need=("mri",))
    digest = hash_inputs(str(c.root))
    # unchanged inputs with every output present are reused; anything else refits
    summary = fit_models(str(c.root), digest)
    logger.info("pre-op of %s: %d organs modelled", c.case_id, len(summary.get("organs", {})))
    publish_preop_artifacts(str(c.root), summary)
    return summary
