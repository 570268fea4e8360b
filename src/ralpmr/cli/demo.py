"""``ralpmr demo``: the main job on the bundled demo case (a digital phantom)."""

from __future__ import annotations

import time
from pathlib import Path

HELP = "generate the demo phantom case (first use), run pre-op and one intra-op capture on it"


def add_parser(sub, parent):
    p = sub.add_parser(
        "demo",
        parents=[parent],
        help=HELP,
        description=(
            "The whole pipeline on a digital phantom with exact ground truth: generates CASE "
            "(default cases/demo) with `ralpmr phantom` if it has no MRI yet, fits the pre-op models "
            "(skipped when its inputs are unchanged), then captures CASE/intraop/left.png + right.png. "
            "Prints where the outputs are and the registration error against the phantom's truth."
        ),
        epilog="example: ralpmr demo /tmp/cases/demo && ralpmr view --cases /tmp/cases",
    )
    p.add_argument(
        "case", nargs="?", default="cases/demo", metavar="CASE", help="demo case folder (default: %(default)s)"
    )
    p.add_argument("--seed", type=int, default=3, help="phantom seed when generating the case (default: %(default)s)")
    p.set_defaults(func=run)
    return p


def ensure_demo_case(case_dir, seed: int = 3):
    """Generate the phantom into *case_dir* (with its ``truth/`` inside) unless it is already there."""
    import shutil
    import tempfile

    from ..phantom import make_phantom

    case_dir = Path(case_dir)
    if (case_dir / "mri").is_dir() and (case_dir / "calibration.json").is_file():
        return case_dir, False
    if case_dir.exists() and any(case_dir.iterdir()):
        from ..errors import CaseError

        raise CaseError(
            "exists but is not a complete demo case (no mri/ or calibration.json); remove it or pick another folder",
            path=case_dir,
        )
    case_dir.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=case_dir.parent, prefix=f".{case_dir.name}.partial-") as tmp:
        make_phantom(tmp, seed=seed)
        shutil.move(str(Path(tmp) / "truth"), str(Path(tmp) / "case" / "truth"))
        if case_dir.exists():
            case_dir.rmdir()
        Path(tmp, "case").rename(case_dir)
    return case_dir, True


def run(args) -> int:
    from ..pipeline.capture import run_capture
    from ..pipeline.preop import run_preop

    # -q: only the capture folder (what a script reads, as `ralpmr capture` prints it) and errors
    say = (lambda _line: None) if args.quiet else print
    t0 = time.perf_counter()
    case_dir, made = ensure_demo_case(args.case, args.seed)
    if made:
        say(f"demo: generated phantom case (seed {args.seed}) in {case_dir}")
    summary = run_preop(case_dir)
    say(f"demo: pre-op models in {case_dir / 'preop'}" + (" (unchanged, reused)" if summary.get("cached") else ""))
    res = run_capture(case_dir, case_dir / "intraop" / "left.png", case_dir / "intraop" / "right.png")
    reg = res.registration
    say(f"demo: capture {res.capture_id}: registration {reg.status}" + (f" ({reg.reason})" if reg.reason else ""))
    if reg.mean_residual_mm is not None:
        say(
            f"demo:   mean residual {reg.mean_residual_mm:.2f} mm, coverage {reg.get('coverage', float('nan')):.2f}, "
            f"capture {reg.timings_s['total']:.2f} s"
        )
    te = reg.truth_errors
    if te:
        say("demo:   vs truth: " + ", ".join(f"{k} {v:.2f}" for k, v in te.items()))
    if args.quiet:
        print(res.folder)
    say(f"demo: outputs in {res.folder}: overlay.png, scene.glb, report.md, registration.json")
    say(f"demo: done in {time.perf_counter() - t0:.1f} s")
    return 0 if res.status == "ok" else 3
