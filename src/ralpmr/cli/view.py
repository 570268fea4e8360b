"""``ralpmr view``: the mixed-reality viewer over a cases folder, in a browser or a headset."""

from __future__ import annotations

import os
import sys
from pathlib import Path

from . import number_type

HELP = "open every case's scenes in a browser or a WebXR headset, with hands-on alignment"


def add_parser(sub, parent):
    from ..viewer import DEFAULT_PORT

    p = sub.add_parser(
        "view",
        parents=[parent],
        help=HELP,
        description=(
            "Serve the viewer on http://HOST:PORT: every case and capture of CASES as a page with its glTF "
            "scene, the endoscope view, MR planes, nerve-sparing distances and manual alignment (saved like "
            "`ralpmr nudge`), and an Enter VR button. Listens on 127.0.0.1 by default. Another --host (a "
            "headset on the OR network) needs --tls (WebXR needs a secure context; a self-signed certificate "
            "is created once and reused) and prints an access token once: open the printed link on the "
            "headset. Stop with Ctrl-C."
        ),
        epilog=(
            "pages: / (every case and capture), /cases/CASE (planning scene, MR planes, distances), "
            "/cases/CASE/captures/CAPTURE (endoscope view, alignment; add ?view=overview to open orbiting), "
            "/cases/CASE/live (the newest capture, and each new one as it is written: the console's page); "
            "?xr=emulate on a page emulates a headset (iwer) to try the VR controls without one. "
            "Keys: W move, E rotate, Esc view only, F or Home frame all. See docs/viewer.md. "
            "example: ralpmr demo && ralpmr view --cases cases"
        ),
    )
    p.add_argument("--cases", default="cases", metavar="DIR", help="folder of cases (default: %(default)s)")
    p.add_argument("--host", default="127.0.0.1", metavar="H", help="address to listen on (default: %(default)s)")
    p.add_argument(
        "--port",
        type=number_type(int, at_least=0, at_most=65535),
        default=DEFAULT_PORT,
        metavar="P",
        help="port (default: %(default)s; 0 = any free)",
    )
    p.add_argument("--tls", action="store_true", help="HTTPS with a self-signed certificate (required off loopback)")
    p.add_argument(
        "--cert-dir", metavar="DIR", help="where the certificate is kept (default: $XDG_CONFIG_HOME/ralpmr/viewer-tls)"
    )
    p.set_defaults(func=run)
    return p


def _cert_dir(args):
    if args.cert_dir:
        return Path(args.cert_dir)
    base = os.environ.get("XDG_CONFIG_HOME") or os.path.join(os.path.expanduser("~"), ".config")
    return Path(base) / "ralpmr" / "viewer-tls"


def run(args) -> int:
    import socket

    from ..viewer.app import create_app
    from ..viewer.security import ensure_self_signed_certificate, is_loopback, new_token
    from . import cases_folder, usage_error

    cases = cases_folder(args.cases)
    loopback = is_loopback(args.host)
    if not loopback and not args.tls:
        return usage_error(
            args,
            f"--host {args.host} is reachable from the network: add --tls "
            "(WebXR needs a secure context, and the access token must not travel in clear)",
        )
    token = None if loopback else new_token()
    app = create_app(cases, token=token, secure_cookie=args.tls)
    cert, key = ensure_self_signed_certificate(_cert_dir(args), args.host) if args.tls else (None, None)
    import uvicorn

    sock = socket.socket(socket.AF_INET6 if ":" in args.host else socket.AF_INET)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((args.host, args.port))
        sock.listen(128)  # connections wait in the backlog from the moment the address is printed
    except OSError as exc:
        print(f"ralpmr view: error: cannot listen on {args.host}:{args.port} ({exc.strerror})", file=sys.stderr)
        return 1
    port = sock.getsockname()[1]
    scheme = "https" if args.tls else "http"
    url = f"{scheme}://{args.host}:{port}/" + (f"?token={token}" if token else "")
    # One line, always: the address is the command's output (and the token is shown only here).
    print(f"ralpmr view: {url}", flush=True)
    config = uvicorn.Config(
        app,
        log_level="info" if args.verbose else "warning",
        access_log=args.verbose >= 2,
        timeout_graceful_shutdown=3,
        ssl_certfile=None if cert is None else str(cert),
        ssl_keyfile=None if key is None else str(key),
    )
    server = uvicorn.Server(config)
    import threading

    from ..viewer.app import end_waits_on_shutdown, warm_up

    end_waits_on_shutdown(server, app)

    # The first save would otherwise pay for importing the capture pipeline (seconds).
    threading.Thread(target=warm_up, name="viewer-warm-up", daemon=True).start()
    server.run(sockets=[sock])
    return 0
