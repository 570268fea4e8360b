"""``ralpmr reprocess``: re-run many captures through Prefect with the Dask task runner."""

from __future__ import annotations

import argparse
import os

HELP = "re-run registration + scenes for every capture of the given cases (parallel, Dask)"


def _workers(text: str) -> int:
    """A worker count: a local cluster of none would wait for a worker for ever."""
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number of at least 1, got {text!r}")
    return n


def add_parser(sub, parent):
    p = sub.add_parser(
        "reprocess",
        parents=[parent],
        help=HELP,
        description=(
            "Re-run every complete capture of CASES from its stored stereo pair into a new capture folder "
            "<id>.re-<timestamp> (nothing is overwritten; earlier re-runs are not re-run again), spread over "
            "--workers Dask processes, as the "
            "Prefect flow `reprocess`. The flow and every worker use PREFECT_API_URL when it is set; "
            "otherwise one Prefect server is started for the run (127.0.0.1, PREFECT_HOME) and stopped "
            "at its end. Prints one line per capture."
        ),
        epilog="example: ralpmr reprocess cases/demo --workers 2",
    )
    p.add_argument("cases", nargs="+", metavar="CASE", help="case folder(s) whose captures are re-run")
    p.add_argument(
        "--workers", type=_workers, default=2, metavar="N", help="Dask worker processes (default: %(default)s)"
    )
    p.add_argument("--dask-address", metavar="ADDR", help="an existing Dask scheduler instead of a local cluster")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    from ..case import open_case

    if not args.verbose:  # quiet by default: Prefect's and Dask's INFO lines only with -v
        os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")
        os.environ.setdefault("DASK_DISTRIBUTED__LOGGING__DISTRIBUTED", "warning")

    for c in args.cases:
        open_case(c, need=("preop",))
    from ..orchestration import check_scheduler_reachable, free_port, launch_server

    if args.dask_address:  # before anything is started: Dask would wait 30 s to say the same
        check_scheduler_reachable(args.dask_address)

    # One server for the parent and every worker (Prefect would start one per process), launched before
    # Prefect's imports so that it starts while they run; reprocess_with_dask uses PREFECT_API_URL instead
    # when Prefect's settings name one, and stops the server.
    server = None if os.environ.get("PREFECT_API_URL") else launch_server(free_port())
    try:
        from ralpmr_flows.reprocess import reprocess_with_dask

        rows = reprocess_with_dask(args.cases, workers=args.workers, address=args.dask_address, server=server)
    finally:
        if server is not None:
            server.stop()  # stopped already, unless the import failed
    if not rows:
        print("reprocess: no captures found")
        return 0
    from . import console_number

    for r in rows:
        print(
            f"{r['case']}/{r['source']} -> {r['capture_id']}: {r['status']} "
            f"(mean residual {console_number(r['mean_residual_mm'])} mm, {r['seconds']:.2f} s)"
        )
    return 0 if all(r["status"] == "ok" for r in rows) else 3
