"""``ralpmr capture``: one intra-operative capture (reconstruct → register → scene)."""

from __future__ import annotations

HELP = "reconstruct a stereo pair, register the pre-op models to it and write scene + overlay"


def add_parser(sub, parent):
    p = sub.add_parser(
        "capture", parents=[parent], help=HELP,
        description=(
            "Reconstruct the stereo pair, register the case's pre-op prostate to it, and write "
            "CASE/captures/<id>/ (left.png, right.png, points.ply, registration.json, scene.glb, "
            "overlay.png, error_histogram.png, report.md). An existing capture is never overwritten. "
            "Exit code 3 when the registration reports failed (the overlay then carries a banner)."
        ),
    )
    p.add_argument("case", metavar="CASE", help="case folder with preop/ (run `ralpmr preop CASE` first)")
    p.add_argument("--left", required=True, metavar="L", help="left endoscope image")
    p.add_argument("--right", required=True, metavar="R", help="right endoscope image")
    p.add_argument("--calibration", metavar="C", help="stereo calibration (default: CASE/calibration.json)")
    p.add_argument("--id", dest="capture_id", metavar="ID", help="capture id (default: a UTC timestamp)")
    p.add_argument("--use-registration", metavar="registration.json",
                   help="use this transform (e.g. from `ralpmr register --landmarks`) instead of the automatic registration")
    p.add_argument("--via-server", action="store_true",
                   help="run through the `capture` deployment of a running `ralpmr serve` and wait for it")
    p.add_argument("--api-url", metavar="URL", help="Prefect API URL for --via-server (default: PREFECT_API_URL or http://127.0.0.1:4200/api)")
    p.add_argument("--timeout", type=float, default=300.0, metavar="S", help="seconds to wait with --via-server (default: %(default)s)")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    import sys

    if args.via_server:
        from ..orchestration import run_deployment_and_wait

        state = run_deployment_and_wait(
            "capture", {"case": str(args.case), "left": str(args.left), "right": str(args.right),
                        "calibration": args.calibration, "capture_id": args.capture_id},
            api_url=args.api_url, timeout_s=args.timeout,
        )
        print(f"capture flow run {state['flow_run_id']}: {state['state']}")
        return 0 if state["state"] == "COMPLETED" else 1

    from ..capture import run_capture

    res = run_capture(args.case, args.left, args.right, args.calibration, args.capture_id,
                      registration_path=args.use_registration)
    reg = res.registration
    print(f"{res.folder}")
    if args.verbose:
        t = reg.get("timings_s", {})
        print(f"  registration {reg.get('status')}: mean residual {reg.get('mean_residual_mm')} mm, "
              f"coverage {reg.get('coverage')}, total {t.get('total', float('nan')):.2f} s")
    if res.status != "ok":
        print(f"ralpmr capture: registration failed: {reg.get('reason', '')} (overlay carries a banner)", file=sys.stderr)
        return 3
    return 0
