"""The viewer's ASGI app: the single-page viewer and a JSON API over a cases folder.

Pages (all the same single page, which reads its address)::

    /                                  index: every case and capture as links
    /cases/<case>                      the case's planning scene, MR planes, measurements
    /cases/<case>/captures/<capture>   the capture's scene, endoscope view, alignment
    /cases/<case>/live                 redirects to the newest capture, following new ones (``?follow=1``)

API::

    GET  /api/cases                                    [{id, display_name, has_preop, captures, capture_status,
                                                       damaged}]
    GET  /api/cases/<case>                             {id, display_name, preop (preop.json), captures}
    GET  /api/cases/<case>/latest?after=<capture>&wait=<s>  {id, status, time_utc} of the newest capture
                                                       (null id: none yet); with *after* its id, waits up
                                                       to *wait* s (≤ 20) for a new one
    GET  /api/cases/<case>/preop/<file>                scene.glb, mri/volume.u8
    GET  /api/cases/<case>/captures/<capture>          {registration (registration.json), files}; 409 with
                                                       the problem for a damaged capture (a broken ``current``)
    GET  /api/cases/<case>/captures/<capture>/prior    {T_mri_to_camera, started_from}: a manual alignment's start
    GET  /api/cases/<case>/captures/<capture>/<file>   scene.glb, overlay.png, scene_auto.glb, overlay_auto.png
    POST /api/cases/<case>/captures/<capture>/alignment  {"T_correction": 4x4, "user"?, "base_entry"?, "from_prior"?}
                                                         → registration
    POST /api/cases/<case>/captures/<capture>/revert     {"to_entry": i, "user"?, "base_entry"?} → registration

Unknown or malformed names answer 404, malformed bodies 400 (nothing
written); saves to one capture are serialised, so two at once both land in
the history, in the order they arrived; a body with ``base_entry`` (the history
entry the page corrected from) that is no longer the current one answers 409.
"""

from __future__ import annotations

import asyncio
import json
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path
from urllib.parse import urlencode

from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.middleware import Middleware
from starlette.middleware.gzip import DEFAULT_EXCLUDED_CONTENT_TYPES, GZipMiddleware
from starlette.requests import Request
from starlette.responses import FileResponse, HTMLResponse, JSONResponse, RedirectResponse, Response
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles

from ..errors import RalpmrError
from ..log import get_logger
from . import cases as case_index
from .alignment import BadRequest, parse_alignment, parse_revert, prior_pose, revert_alignment, save_alignment
from .security import TokenGate

log = get_logger(__name__)

__all__ = [
    "create_app",
    "end_waits_on_shutdown",
    "mount_viewer",
    "start_viewer_thread",
    "warm_up",
    "static_dir",
    "vendor_dir",
    "MissingWebLibraries",
]

_HERE = Path(__file__).resolve().parent
#: Largest request body accepted (an alignment is a few hundred bytes).
MAX_BODY_BYTES = 16_384
_NO_STORE = {"Cache-Control": "no-store"}
#: Longest a ``latest`` request waits for a new capture (under the server's 3 s graceful shutdown
#: it would hold a stopping server: a stop cuts it and the page asks again).
MAX_LATEST_WAIT_S = 20.0
#: How often a waiting ``latest`` request looks at the case's ``captures/`` (one stat).
LATEST_POLL_S = 0.1
#: Sent as they are: a PNG does not shrink (2.2 MB overlay: 0.1 % for 0.2 s of the server's loop) and a
#: scene little (4.3 MB: 14 % for 0.47 s), so gzip would only delay the overlay after every save.
_NOT_GZIPPED = (*DEFAULT_EXCLUDED_CONTENT_TYPES, "image/png", "model/gltf-binary")


class MissingWebLibraries(RalpmrError):
    """three.js / iwer are not installed (run scripts/install.sh)."""


def static_dir() -> Path:
    """The viewer's own page files."""
    return _HERE / "static"


def vendor_dir() -> Path:
    """``node_modules`` with three and iwer (``RALPMR_VIEWER_NODE_MODULES`` overrides)."""
    return Path(os.environ.get("RALPMR_VIEWER_NODE_MODULES", _HERE / "web" / "node_modules"))


def check_web_libraries() -> Path:
    """The vendor folder, or :class:`MissingWebLibraries` naming what is missing."""
    v = vendor_dir()
    needed = ("three/build/three.module.js", "three/examples/jsm/loaders/GLTFLoader.js", "iwer/build/iwer.module.js")
    for need in needed:
        if not (v / need).is_file():
            raise MissingWebLibraries(
                "missing: run scripts/install.sh (npm install of the viewer's three.js and iwer)", path=v / need
            )
    return v


class _Handlers:
    """The page and the API over one cases folder (one instance per app)."""

    def __init__(self, cases_dir: Path):
        self.stopping = threading.Event()  # set as the server stops: waiting requests answer at once
        self.cases_dir = cases_dir
        self.index_html = (static_dir() / "index.html").read_text()
        self._locks: dict[tuple[str, str], threading.Lock] = {}
        self._locks_guard = threading.Lock()

    def _lock_for(self, case_id: str, capture_id: str) -> threading.Lock:
        with self._locks_guard:
            return self._locks.setdefault((case_id, capture_id), threading.Lock())

    @staticmethod
    def _json(body, status: int = 200, headers: dict | None = None) -> Response:
        return JSONResponse(body, status_code=status, headers={**_NO_STORE, **(headers or {})})

    def _not_found(self, what: str = "not found") -> Response:
        return self._json({"error": what}, 404)

    def page(self, request: Request) -> Response:
        # Mounted under a prefix (ralpmr serve), every absolute URL of the page carries it.
        base = request.scope.get("root_path", "").rstrip("/")
        return HTMLResponse(self.index_html.replace("{{BASE}}", base), headers=_NO_STORE)

    def cases(self, request: Request) -> Response:
        return self._json(case_index.list_cases(self.cases_dir))

    def case(self, request: Request) -> Response:
        try:
            return self._json(case_index.case_summary(self.cases_dir, request.path_params["case"]))
        except case_index.NotFound:
            return self._not_found("unknown case")

    def capture(self, request: Request) -> Response:
        p = request.path_params
        try:
            return self._json(case_index.capture_summary(self.cases_dir, p["case"], p["capture"]))
        except case_index.NotFound:
            return self._not_found("unknown capture")
        except case_index.Damaged as exc:  # listed as damaged: its page says what is wrong
            return self._json({"error": str(exc)}, 409)

    async def latest(self, request: Request) -> Response:
        """The newest capture; with ``after`` naming it, wait (up to ``wait`` s) for a newer one.

        A capture appears whole (its folder is renamed into ``captures/``), which changes that
        folder's mtime: the wait stats it every 0.1 s and lists it only when it changed.
        """
        try:
            case = case_index.case_dir(self.cases_dir, request.path_params["case"])
        except case_index.NotFound:
            return self._not_found("unknown case")
        try:
            wait = min(max(float(request.query_params.get("wait", 0)), 0.0), MAX_LATEST_WAIT_S)
        except ValueError:
            return self._json({"error": "wait must be a number of seconds"}, 400)
        after = request.query_params.get("after") or None
        # stamped before the listing: a capture that lands between the two changes the stamp
        stamp, deadline = _mtime_ns(case / "captures"), time.monotonic() + wait
        known = case_index.capture_ids(case)
        # each registration.json is read: off the event loop, which serves the page's other requests
        ranked = await run_in_threadpool(case_index.newest_ranked, case, known)
        shown, newest = ranked if ranked is not None else (None, None)
        if not wait or (newest is not None and newest["id"] != after):
            return self._json(newest or {"id": None})
        while time.monotonic() < deadline and not self.stopping.is_set():
            await asyncio.sleep(LATEST_POLL_S)
            now = _mtime_ns(case / "captures")
            if now == stamp:
                continue
            stamp = now
            new = case_index.capture_ids(case) - known
            known |= new
            found = await run_in_threadpool(case_index.newest_ranked, case, new) if new else None
            # a re-run of an older capture lands as a new folder, but is not a newer view
            if found is not None and (shown is None or found[0] > shown):
                return self._json(found[1])
        return self._json(newest or {"id": None})

    def live(self, request: Request) -> Response:
        """``/cases/<case>/live``: the newest capture's page, or the case's while it has none, following."""
        base = request.scope.get("root_path", "").rstrip("/")
        case_id = request.path_params["case"]
        if not case_index.valid_id(case_id):
            return self.page(request)  # the page says the case is unknown
        try:
            newest = case_index.newest_capture(case_index.case_dir(self.cases_dir, case_id))
        except case_index.NotFound:
            newest = None
        target = f"{base}/cases/{case_id}" + (f"/captures/{newest['id']}" if newest else "")
        query = [(k, v) for k, v in request.query_params.multi_items() if k != "follow"] + [("follow", "1")]
        return RedirectResponse(f"{target}?{urlencode(query)}", status_code=307, headers=_NO_STORE)

    def preop_file(self, request: Request) -> Response:
        p = request.path_params
        try:
            path, media = case_index.preop_file(self.cases_dir, p["case"], p["name"])
        except case_index.NotFound:
            return self._not_found()
        return FileResponse(path, media_type=media, headers={"Cache-Control": "no-cache"})

    def capture_file(self, request: Request) -> Response:
        p = request.path_params
        try:
            path, media = case_index.capture_file(self.cases_dir, p["case"], p["capture"], p["name"])
        except case_index.NotFound:
            return self._not_found()
        return FileResponse(path, media_type=media, headers={"Cache-Control": "no-cache"})

    async def prior(self, request: Request) -> Response:
        """The scene prior's pose of a capture (where the page's manual alignment starts); 409 when it has none."""
        p = request.path_params
        try:
            folder = case_index.capture_dir(self.cases_dir, p["case"], p["capture"])
        except case_index.NotFound:
            return self._not_found("unknown capture")
        try:
            return self._json(await run_in_threadpool(prior_pose, folder.parent.parent, p["capture"]))
        except RalpmrError as exc:
            return self._json({"error": self._without_server_paths(str(exc))}, 409)

    async def api_not_found(self, request: Request) -> Response:
        return self._not_found()

    async def alignment(self, request: Request) -> Response:
        return await self._change(request, parse_alignment, _apply_alignment)

    async def revert(self, request: Request) -> Response:
        return await self._change(request, parse_revert, _apply_revert)

    def _without_server_paths(self, message: str) -> str:
        """*message* with the cases folder's own path left out: a client learns ``demo/captures/…``, not the disk."""
        for root in {str(Path(self.cases_dir)), str(Path(self.cases_dir).resolve())}:
            message = message.replace(root + os.sep, "")
        return message

    async def _change(self, request: Request, parse: Callable, apply: Callable) -> Response:
        """Parse the body, then run *apply* under the capture's lock in a worker thread."""
        p = request.path_params
        try:
            folder = case_index.capture_dir(self.cases_dir, p["case"], p["capture"])
        except case_index.NotFound:
            return self._not_found("unknown capture")
        try:
            args = parse(await _json_body(request))
        except BadRequest as exc:
            return self._json({"error": str(exc)}, 400)

        def locked():
            with self._lock_for(p["case"], p["capture"]):
                t0 = time.perf_counter()
                return apply(folder.parent.parent, p["capture"], args), time.perf_counter() - t0

        try:
            reg, seconds = await run_in_threadpool(locked)
        except BadRequest as exc:
            return self._json({"error": str(exc)}, 400)
        except RalpmrError as exc:
            log.warning("viewer save on %s/%s failed: %s", p["case"], p["capture"], exc)
            return self._json({"error": self._without_server_paths(str(exc))}, 409)
        # The page reports the time the capture API took beside the whole round trip.
        return self._json({"registration": reg}, headers={"Server-Timing": f"capture;dur={1000 * seconds:.1f}"})


def _mtime_ns(folder: Path) -> int | None:
    try:
        return folder.stat().st_mtime_ns
    except OSError:
        return None


def _apply_alignment(case_path: Path, capture_id: str, args: dict) -> dict:
    return save_alignment(
        case_path, capture_id, args["T_correction"], args["user"], args["base_entry"], args["from_prior"]
    )


def _apply_revert(case_path: Path, capture_id: str, args: dict) -> dict:
    return revert_alignment(case_path, capture_id, args["to_entry"], args["user"], args["base_entry"])


async def _json_body(request: Request):
    raw = await request.body()
    if len(raw) > MAX_BODY_BYTES:
        raise BadRequest("body too large")
    try:
        return json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise BadRequest("body is not JSON") from None


def _routes(h: _Handlers, vendor: Path) -> list:
    three = vendor / "three"
    return [
        Route("/", h.page),
        Route("/cases/{case}", h.page),
        Route("/cases/{case}/live", h.live),
        Route("/cases/{case}/captures/{capture}", h.page),
        Route("/api/cases", h.cases),
        Route("/api/cases/{case}", h.case),
        Route("/api/cases/{case}/latest", h.latest),
        Route("/api/cases/{case}/preop/{name:path}", h.preop_file),
        Route("/api/cases/{case}/captures/{capture}", h.capture),
        Route("/api/cases/{case}/captures/{capture}/prior", h.prior),
        Route("/api/cases/{case}/captures/{capture}/alignment", h.alignment, methods=["POST"]),
        Route("/api/cases/{case}/captures/{capture}/revert", h.revert, methods=["POST"]),
        Route("/api/cases/{case}/captures/{capture}/{name}", h.capture_file),
        Route("/api/{rest:path}", h.api_not_found, methods=["GET", "POST"]),
        Mount("/static", StaticFiles(directory=static_dir())),
        Mount("/vendor/three/build", StaticFiles(directory=three / "build")),
        Mount("/vendor/three/examples/jsm", StaticFiles(directory=three / "examples" / "jsm")),
        Mount("/vendor/iwer", StaticFiles(directory=vendor / "iwer" / "build")),
    ]


def create_app(cases_dir, *, token: str | None = None, secure_cookie: bool = True, gzip: bool = True) -> Starlette:
    """Build the viewer app over *cases_dir*.

    Parameters
    ----------
    cases_dir
        Folder holding one folder per case.
    token
        Access token non-loopback clients must present (None: only loopback
        clients are served).
    secure_cookie
        Mark the token cookie ``Secure`` (set when serving over TLS).
    gzip
        Compress responses (the page's libraries shrink ~4x on the wire).

    Returns
    -------
    starlette.applications.Starlette
    """
    cases_dir = Path(cases_dir).resolve()
    vendor = check_web_libraries()
    middleware = [Middleware(TokenGate, token=token, secure_cookie=secure_cookie)]
    if gzip:
        middleware.append(Middleware(GZipMiddleware, minimum_size=1024, exclude_content_types=_NOT_GZIPPED))
    handlers = _Handlers(cases_dir)
    app = Starlette(routes=_routes(handlers, vendor), middleware=middleware)
    app.state.cases_dir = cases_dir
    app.state.stopping = handlers.stopping
    return app


def end_waits_on_shutdown(server, app: Starlette) -> None:
    """Make the uvicorn *server* of *app* answer the requests waiting for a capture as it stops.

    Otherwise a page's ``latest`` request (up to 20 s) holds the stop for uvicorn's graceful
    timeout and is then cancelled with a traceback in the log.
    """
    shutdown = server.shutdown

    async def shutdown_after_waits(*args, **kwargs):
        app.state.stopping.set()
        await shutdown(*args, **kwargs)

    server.shutdown = shutdown_after_waits


def warm_up() -> None:
    """Import what a save runs (capture pipeline, Open3D, OpenCV) so the first save is as quick as the rest."""
    import numpy as np

    from ..pipeline import nudge  # noqa: F401
    from ..shape.metrics import point_to_mesh_distance

    point_to_mesh_distance(np.zeros((1, 3)), np.eye(3), np.array([[0, 1, 2]]))


def mount_viewer(parent_app, cases_dir, *, path: str = "/viewer", token: str | None = None):
    """Mount the viewer under *path* of another Starlette/FastAPI app (``ralpmr serve``).

    The page's URLs carry the mount path (the app fills it in from the ASGI
    ``root_path``), so the same page works at ``/`` and under *path*.
    """
    parent_app.router.routes.append(Mount(path, app=create_app(cases_dir, token=token)))
    return parent_app


def start_viewer_thread(cases_dir, *, host: str = "127.0.0.1", port: int | None = None):
    """Run the viewer beside another server (``ralpmr serve``): uvicorn in a daemon thread on loopback.

    Returns
    -------
    (url, stop)
        The viewer's base URL and a function that stops it.  Sets ``RALPMR_VIEWER_URL`` so
        the flows' artifacts link to this viewer.
    """
    import socket

    import uvicorn

    from . import DEFAULT_PORT

    app = create_app(cases_dir)
    sock = socket.socket(socket.AF_INET)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((host, DEFAULT_PORT if port is None else port))
    sock.listen(128)
    url = f"http://{host}:{sock.getsockname()[1]}"
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", timeout_graceful_shutdown=3))
    end_waits_on_shutdown(server, app)
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, name="ralpmr-viewer", daemon=True)
    thread.start()
    threading.Thread(target=warm_up, name="viewer-warm-up", daemon=True).start()
    os.environ["RALPMR_VIEWER_URL"] = url

    def stop():
        server.should_exit = True
        thread.join(timeout=10)

    return url, stop
