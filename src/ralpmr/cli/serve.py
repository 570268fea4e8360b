"""``ralpmr serve``: local Prefect server + deployments of all flows + MRI watcher."""

from __future__ import annotations

import os

from . import number_type

HELP = "serve all flows on a local Prefect server and run pre-op when MRI arrives"


def add_parser(sub, parent):
    p = sub.add_parser(
        "serve",
        parents=[parent],
        help=HELP,
        description=(
            "Start (or connect to) a Prefect server on 127.0.0.1:PORT (SQLite in PREFECT_HOME by default; set "
            "PREFECT_API_DATABASE_CONNECTION_URL for PostgreSQL), serve the deployments preop/ralpmr, "
            "capture/ralpmr, calibrate/ralpmr, reprocess/ralpmr and train-tooltips/ralpmr, and watch "
            "CASES/*/mri/ so that a new or changed MRI runs the pre-op flow once (after the files settle). "
            "Captures run in this process, warm (imports done, each case's pre-op models in memory). "
            "The viewer (`ralpmr view`) starts beside it on http://127.0.0.1:4280 (a busy port costs only "
            "the viewer, with one line saying so); the artifacts link to its pages. "
            "Open the UI URL it prints (http://127.0.0.1:PORT/v2 on Prefect 3.9) to inspect runs and artifacts. "
            "Stop with Ctrl-C."
        ),
        epilog=(
            "example: ralpmr serve --cases cases, then open http://127.0.0.1:4200/v2 and, from another shell, "
            "ralpmr capture cases/demo --left L.png --right R.png --via-server"
        ),
    )
    p.add_argument("--cases", default="cases", metavar="DIR", help="folder of cases to watch (default: %(default)s)")
    p.add_argument(
        "--port",
        type=number_type(int, at_least=1, at_most=65535),
        default=4200,
        metavar="P",
        help="server port on 127.0.0.1 (default: %(default)s)",
    )
    p.add_argument(
        "--settle-s",
        type=number_type(float, at_least=0),
        default=3.0,
        metavar="S",
        help="seconds an MRI folder must stay unchanged before pre-op starts (default: %(default)s)",
    )
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    from . import cases_folder

    cases_folder(args.cases)
    os.environ.setdefault("PREFECT_SERVER_UI_SHOW_PROMOTIONAL_CONTENT", "false")
    from ralpmr_flows.serve import serve_all

    serve_all(args.cases, args.port, settle_s=args.settle_s)
    return 0
