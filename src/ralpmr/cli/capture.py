"""``ralpmr capture``: one intra-operative capture (reconstruct → register → scene)."""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

from . import number_type

HELP = "reconstruct a stereo pair, register the pre-op models to it and write scene + overlay"


def add_parser(sub, parent):
    p = sub.add_parser(
        "capture",
        parents=[parent],
        help=HELP,
        description=(
            "Reconstruct the stereo pair, register the case's pre-op prostate to it, and write "
            "CASE/captures/<id>/ (left.png, right.png, points.ply, registration.json, scene.glb, "
            "overlay.png, error_histogram.png, report.md). An existing capture is never overwritten. "
            "Exit code 3 when the registration reports failed (the overlay then carries a banner)."
        ),
        epilog="example: ralpmr capture case --left case/intraop/left.png --right case/intraop/right.png -v",
    )
    p.add_argument("case", metavar="CASE", help="case folder with preop/ (run `ralpmr preop CASE` first)")
    p.add_argument("--left", required=True, metavar="L", help="left endoscope image")
    p.add_argument("--right", required=True, metavar="R", help="right endoscope image")
    p.add_argument("--calibration", metavar="C", help="stereo calibration (default: CASE/calibration.json)")
    p.add_argument("--id", dest="capture_id", metavar="ID", help="capture id (default: a UTC timestamp)")
    p.add_argument(
        "--use-registration",
        metavar="registration.json",
        help="use this transform (e.g. from `ralpmr register --landmarks`) instead of the automatic registration",
    )
    p.add_argument(
        "--via-server",
        action="store_true",
        help="run through the `capture` deployment of a running `ralpmr serve` and wait for it",
    )
    p.add_argument(
        "--api-url",
        metavar="URL",
        help="Prefect API URL for --via-server (default: PREFECT_API_URL or http://127.0.0.1:4200/api)",
    )
    p.add_argument(
        "--timeout",
        type=number_type(float, above=0),
        default=300.0,
        metavar="S",
        help="seconds to wait with --via-server (default: %(default)s)",
    )
    p.add_argument(
        "--wait-completed",
        action="store_true",
        help="with --via-server: return when the flow run is COMPLETED (artifacts published), "
        "not as soon as scene + overlay are on disk",
    )
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    if args.via_server:
        return _run_via_server(args)

    from ..pipeline.capture import run_capture
    from . import console_number, image_quality_lines

    res = run_capture(
        args.case, args.left, args.right, args.calibration, args.capture_id, registration_path=args.use_registration
    )
    reg = res.registration
    print(f"{res.folder}")
    if args.verbose:
        print(
            f"  registration {reg.status}: mean residual {console_number(reg.mean_residual_mm)} mm, "
            f"coverage {console_number(reg.get('coverage'))}, total {reg.timings_s.get('total', float('nan')):.2f} s"
        )
    for line in image_quality_lines(res.reconstruction.quality, {"left": args.left, "right": args.right}):
        print(f"ralpmr capture: warning: {line}", file=sys.stderr)
    if not reg.ok:
        print(f"ralpmr capture: registration failed: {reg.reason} (overlay carries a banner)", file=sys.stderr)
        return 3
    return 0


def _run_via_server(args) -> int:
    """Trigger the served ``capture`` deployment, wait until its capture is on disk, report like the CLI."""
    from ..errors import RalpmrError
    from ..orchestration import DEFAULT_PORT, api_url_for
    from ..served_capture import request_capture, served_parts

    if args.use_registration:
        raise RalpmrError("--use-registration is not available with --via-server; run the capture in-process")
    absolute = lambda p: None if p is None else str(Path(p).resolve())  # noqa: E731  (the server's cwd differs)
    params = {
        "case": absolute(args.case),
        "left": absolute(args.left),
        "right": absolute(args.right),
        "calibration": absolute(args.calibration),
        "capture_id": args.capture_id,
    }
    api_url = args.api_url or os.environ.get("PREFECT_API_URL") or api_url_for(DEFAULT_PORT)
    res = request_capture(api_url, params, timeout_s=args.timeout, wait_completed=args.wait_completed)
    if res.state not in ("READY", "COMPLETED"):
        # the flow's own message (e.g. the file and what is wrong with it), not just its state
        raise RalpmrError(f"capture flow run {res.name} {res.state}: {res.message}")
    if res.state == "COMPLETED":
        folder, status = _completed_capture(args.case, res.name, res.message)
    else:
        folder, status = res.folder, res.status
    print(folder)
    if args.verbose:
        parts = served_parts({**res.marks, "exit": time.time()})
        print(
            f"  flow run {res.name} ({res.flow_run_id}) {res.state}: registration {status}; "
            f"served parts (s): {json.dumps(parts)}"
        )
    if status != "ok":
        print(
            "ralpmr capture: registration failed (overlay carries a banner); see the capture's report.md",
            file=sys.stderr,
        )
        return 3
    return 0


def _completed_capture(case, run_name: str, message: str):
    """``(folder, status)`` named by a COMPLETED capture run's message."""
    from ..errors import RalpmrError
    from ..orchestration import parse_capture_message

    parsed = parse_capture_message(message)
    if parsed is None:
        raise RalpmrError(
            f"capture flow run {run_name} completed without naming its capture "
            f"({message!r}); is the server running this version of ralpmr?"
        )
    capture_id, status = parsed
    return Path(case).resolve() / "captures" / capture_id, status
