"""Prefect flow ``train-tooltips``: train and score every tool-tip projection method.

Thin over :mod:`ralpmr.tooltips`: one task per (split, method) fits the model on
the split's training frames and scores it on its test frames.  The flow
publishes a table artifact (median / mean / p95 px per camera, latency) and a
markdown artifact with the error distribution per method as an embedded PNG
(like the seed paper's Fig. 7).  Importable without a Prefect server::

    from flows.train_tooltips import train_tooltips   # or ralpmr_flows.train_tooltips
    train_tooltips(data="../shared/data/davinci-ar-ds28", splits=["blocked"])
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

from prefect import flow, task
from prefect.artifacts import create_markdown_artifact, create_table_artifact
from pydantic import Field

from ralpmr.orchestration import yield_cpu_to_captures
from ralpmr.tooltips.data import load_recording
from ralpmr.tooltips.evaluate import PAPER_MEDIAN_PX, error_distribution_png, evaluate, projection_errors
from ralpmr.tooltips.models import METHODS, fit_model
from ralpmr.tooltips.projector import save_model
from ralpmr.tooltips.splits import split_frames

from ._artifacts import artifact_key, image_markdown
from ._input_errors import fail_on_bad_input


@task(name="fit-and-score-tooltip-model")
def fit_and_score(data: str, method: str, split: str, small: bool = False, model_dir: str | None = None) -> dict:
    rec = load_recording(data)
    train, test = split_frames(rec.n_frames, split)
    model = fit_model(method, rec, train, small=small, split=split)
    if model_dir:
        save_model(Path(model_dir) / f"{method}-{split}.npz", model, extra={"split": split, "data": str(data)})
    result = evaluate(model, rec, split, test_frames=test)
    errors, _ = projection_errors(model, rec, test)
    result["errors_px"] = errors.ravel().tolist()  # left and right pooled, for the distribution plot
    result["train_s"] = float(model.info.get("fit_s", 0.0))
    return result


@flow(name="train-tooltips")
@fail_on_bad_input
def train_tooltips(
    data: Annotated[str, Field(description="a tool-tip recording folder, e.g. ../shared/data/davinci-ar-ds28")],
    splits: Annotated[
        list[str] | None, Field(description="train/test splits, of random, blocked, tail; None: blocked")
    ] = None,
    methods: Annotated[
        list[str] | None, Field(description="of mlp, pinhole, pinhole-sync, hybrid, mlp-sync; None: all of them")
    ] = None,
    small: Annotated[bool, Field(description="quick, small models for a try-out, not the full training")] = False,
    model_dir: Annotated[str | None, Field(description="folder to save each fitted model in; None: not saved")] = None,
) -> list[dict]:
    """Train and evaluate *methods* (default: all) on *splits* (default: blocked) of a recording."""
    yield_cpu_to_captures()  # served: the surgeon's captures come first
    splits = list(splits or ["blocked"])
    methods = list(methods or METHODS)
    results = [fit_and_score(data, m, s, small, model_dir) for s in splits for m in methods]
    rows = [
        {
            "split": r["split"],
            "method": r["method"],
            "n_test": r["n_test"],
            "left_median_px": round(r["left"]["median_px"], 2),
            "left_p95_px": round(r["left"]["p95_px"], 2),
            "right_median_px": round(r["right"]["median_px"], 2),
            "right_p95_px": round(r["right"]["p95_px"], 2),
            "latency_ms": round(r["latency_ms"], 3),
            "train_s": round(r["train_s"], 1),
        }
        for r in results
    ]
    create_table_artifact(
        key=artifact_key("tooltips-errors"),
        table=rows,
        description=f"Tool-tip projection errors per method and split (paper: network "
        f"{PAPER_MEDIAN_PX['network']:.0f} px, calibration + kinematics "
        f"{PAPER_MEDIAN_PX['calibration+kinematics']:.0f} px median)",
    )
    parts = ["# Tool-tip projection error per method\n"]
    for split in splits:
        png = error_distribution_png(
            {r["method"]: r["errors_px"] for r in results if r["split"] == split},
            title=f"{split} split: Euclidean error, left and right images",
        )
        parts.append(
            f"## {split} split\n\n{image_markdown(png, f'error distribution, {split} split', max_width=None)}\n"
        )
    create_markdown_artifact(
        key=artifact_key("tooltips-error-distribution"),
        markdown="\n".join(parts),
        description="Error distribution per method (like Fig. 7 of the seed paper)",
    )
    for r in results:
        r.pop("errors_px", None)
    return results


if __name__ == "__main__":  # pragma: no cover
    import sys

    train_tooltips(sys.argv[1] if len(sys.argv) > 1 else "../shared/data/davinci-ar-ds28")
