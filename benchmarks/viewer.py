"""The viewer's frame rate beside three.js's plain glTF viewer on the same 125k-triangle capture scene,
what each of the viewer's pieces costs, what it allocates per frame, its page weight and its save round trip.

    python benchmarks/viewer.py [--frames 100] [--rounds 7] [--case cases/demo] [--without gizmo,labels,...] [--saves 5]

Workload: the demo capture's scene rebuilt at the 125,000-triangle budget from full-resolution parts.

Pages, same scene, same canvas (the endoscope image's aspect), same browser, same run, one at a time:

- ``plain``: a page with only three.js's GLTFLoader, two lights and the scene's glTF camera;
- ``viewer``: the capture page of ``ralpmr view`` in its endoscope view (structures, stereo
  surface, gizmo, measurement lines and labels, MR planes loaded, the panel beside it);
- ``viewer-X`` for each X of ``--without``: the viewer with that piece left out
  (``?without=X``), ``viewer-all`` with all of them left out: the ablation.

Robustness under load: ``--rounds`` cycles of a warm-up burst and ``--frames`` measured frames per
page, order rotated per cycle; ratios to ``plain`` in the same cycle, median (and quartiles) over cycles.

Measured: frames per second and frame time p50/p95 (requestAnimationFrame times, vsync and
frame-rate limit off) and the browser's CPU time per frame; page load to first frame; bytes
allocated per frame by each script (V8's sampling heap profiler, collected objects included);
the page's weight (every file it loads besides the API's scenes and data); ``--saves`` save round
trips (Save click -> registration back -> re-rendered overlay on screen, the capture API's own
time from ``Server-Timing``) beside ``nudge_capture`` in-process, with the load average.
SwiftShader unless ``--gpu``: the ratio is the point.  Targets (issue 14): viewer >= 0.9 x the
plain page's frame rate; save round trip <= 1.5 s; page and assets <= 3 MB besides the scenes.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path
from urllib.parse import urlparse

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))
sys.path.insert(0, str(REPO))

#: three.js's plain glTF viewer: GLTFLoader, two lights, the scene's camera; nothing else.
PLAIN_PAGE = (Path(__file__).with_name("viewer_plain.html")).read_text()

import viewer_frames  # noqa: E402
from viewer_frames import Bench, allocations_per_frame, measure_frame_rates, print_allocations, report  # noqa: E402


def ensure_capture(case: Path) -> tuple[Path, str]:
    """The demo case with pre-op and a capture (made like `ralpmr demo` if missing)."""
    from ralpmr.cli.demo import ensure_demo_case
    from ralpmr.pipeline.capture import run_capture
    from ralpmr.pipeline.preop import run_preop

    ensure_demo_case(case)
    run_preop(case)
    caps = (
        sorted(p for p in (case / "captures").glob("*") if (p / "surface.npz").is_file())
        if (case / "captures").is_dir()
        else []
    )
    if not caps:
        res = run_capture(case, case / "intraop" / "left.png", case / "intraop" / "right.png")
        return case, res.capture_id
    return case, caps[-1].name


def budget_scene(case: Path, capture_id: str, out: Path) -> int:
    """Rebuild the capture's scene at the 125k-triangle budget; returns the triangles written."""
    import cv2
    import trimesh.remesh

    from ralpmr.io.calibration import load_calibration
    from ralpmr.pipeline.record import CaptureRecord
    from ralpmr.pipeline.records import load_preop
    from ralpmr.scene import DEFAULT_MAX_TRIANGLES, build_capture_scene

    folder = case / "captures" / capture_id
    rec = CaptureRecord(folder)
    reg = json.loads((folder / "registration.json").read_text())
    preop = load_preop(case / "preop")
    calib = load_calibration(
        folder / "calibration.json" if (folder / "calibration.json").is_file() else case / "calibration.json"
    )
    V, F, uv = rec.surface()
    total = sum(len(f) for _, f in preop.meshes.values()) + len(F)
    while total < 1.3 * DEFAULT_MAX_TRIANGLES:  # enough triangles that the budget, not the data, decides
        V, F, attrs = trimesh.remesh.subdivide(V, F, vertex_attributes={"uv": uv})
        uv = attrs["uv"]
        total = sum(len(f) for _, f in preop.meshes.values()) + len(F)
    left = cv2.imread(str(rec.left_image()))
    image = cv2.imencode(".png", left)[1].tobytes()
    sb = build_capture_scene(
        preop.meshes,
        np.array(reg["T_mri_to_camera"]),
        (V, F, uv, image),
        {"case_id": case.name, "capture_id": capture_id},
        camera_matrix=calib.left.K,
        image_size=left.shape[1::-1],
    )
    out.write_bytes(sb.to_glb())
    return sb.last_summary.triangles


def serve(cases_dir: Path, bench_dir: Path):
    import uvicorn
    from starlette.applications import Starlette
    from starlette.responses import FileResponse, HTMLResponse
    from starlette.routing import Mount, Route

    from ralpmr.viewer.app import create_app

    viewer = create_app(cases_dir)
    app = Starlette(
        routes=[
            Route("/bench/plain.html", lambda r: HTMLResponse(PLAIN_PAGE)),
            Route("/bench/scene.glb", lambda r: FileResponse(bench_dir / "scene.glb", media_type="model/gltf-binary")),
            Mount("/", viewer),
        ]
    )
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    sock.listen(64)
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning"))
    threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True).start()
    return f"http://127.0.0.1:{sock.getsockname()[1]}", server


#: What the page loaded (Resource Timing): the document and every file, with bytes unpacked and as sent.
LOADED_JS = """() => [performance.getEntriesByType('navigation')[0], ...performance.getEntriesByType('resource')]
  .map((e) => [e.name, e.decodedBodySize, e.encodedBodySize])"""


def page_weight(page) -> tuple[int, int, list[tuple[str, int]]]:
    """Bytes the page loaded besides the API (scenes, MR volume, JSON): unpacked, as sent, per file."""
    files, unpacked, sent = [], 0, 0
    for url, body, encoded in page.evaluate(LOADED_JS):
        path = urlparse(url).path
        if "/api/" in path:
            continue
        unpacked += body
        sent += encoded
        files.append((path, body))
    return unpacked, sent, sorted(files, key=lambda f: -f[1])


def save_round_trips(bench: Bench, case: Path, capture_id: str, n: int) -> list[dict]:
    """Save clicks on the live page (1 mm moves, alternating) beside nudge_capture called in-process."""
    from ralpmr.pipeline.nudge import nudge_capture

    page, out = bench.page, []
    bench.loop(True)
    for i in range(n):
        d = 1.0 if i % 2 == 0 else -1.0
        page.evaluate(
            "(d) => { const V = window.ralpmrViewer; V.pivot.position.x += d; V.pivot.updateMatrix(); V.markDirty(); }",
            d,
        )
        load = os.getloadavg()[0]
        page.click("#btn-save")
        page.wait_for_function(
            "window.ralpmrViewer.lastSave && window.ralpmrViewer.lastSave.overlayMs !== null", polling=20
        )
        s = page.evaluate("window.ralpmrViewer.lastSave")
        T = np.eye(4)
        T[0, 3] = d
        t0 = time.perf_counter()
        nudge_capture(case, capture_id, T_correction=T, source="benchmark")
        direct = time.perf_counter() - t0
        out.append(
            {
                "saved_s": s["savedMs"] / 1000,
                "overlay_s": s["overlayMs"] / 1000,
                "server_s": s["timing"].get("capture", float("nan")) / 1000,
                "direct_s": direct,
                "load": load,
            }
        )
        r = out[-1]
        print(
            f"  save {i + 1} (load {load:.1f}): click -> saved {r['saved_s']:.2f} s (capture API "
            f"{r['server_s']:.2f} s), -> overlay on screen {r['overlay_s']:.2f} s; nudge_capture in-process "
            f"{direct:.2f} s",
            flush=True,
        )
    bench.loop(False)
    return out


def make_benches(
    url: str, case: str, capture_id: str, w: int, h: int, without: list[str], extra: list[str], all_too: bool = True
):
    page = f"{url}/cases/{case}/captures/{capture_id}"
    ready = "window.ralpmrViewer && window.ralpmrViewer.ready"
    plain_ready = "window.bench && window.bench.firstFrameMs"
    benches = [
        Bench("plain", f"{url}/bench/plain.html?w={w}&h={h}&scene=/bench/scene.glb", plain_ready, "window.bench"),
        Bench("viewer", page, ready, "window.ralpmrViewer"),
    ]
    for x in without:
        benches.append(Bench(f"viewer-{x}", f"{page}?without={x}", ready, "window.ralpmrViewer"))
    if len(without) > 1 and all_too:
        benches.append(Bench("viewer-all", f"{page}?without={','.join(without)}", ready, "window.ralpmrViewer"))
    for spec in extra:
        name, _, query = spec.partition("=")
        benches.append(Bench(f"viewer+{name}", f"{page}?{query}", ready, "window.ralpmrViewer"))
    return benches


def probe_page(browser, url: str):
    """Open the capture page once: the canvas size the endoscope view takes, and what the page loads."""
    page = browser.new_page(viewport={"width": 1400, "height": 860})
    page.set_default_timeout(300_000)
    page.goto(url)
    page.wait_for_function("window.ralpmrViewer && window.ralpmrViewer.ready", polling=200)
    w, h = page.evaluate("[window.ralpmrViewer.endoViewport.w, window.ralpmrViewer.endoViewport.h]")
    weight = page_weight(page)
    page.close()
    return (w, h), weight


def run_browser(args, url, case, capture_id):
    from playwright.sync_api import sync_playwright

    gl = [] if args.gpu else ["--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]
    unlimited = gl + ["--ignore-gpu-blocklist", "--disable-gpu-vsync", "--disable-frame-rate-limit"]
    page_url = f"{url}/cases/{case.name}/captures/{capture_id}"
    benches: list[Bench] = []
    saves: list[dict] = []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path="/usr/bin/chromium", headless=True, args=unlimited)
        (w, h), weight = probe_page(browser, page_url)
        if not args.saves_only:
            benches = make_benches(url, case.name, capture_id, w, h, args.without, args.variant, not args.no_all)
            for b in benches[:2]:
                b.open(browser)
                b.alloc = allocations_per_frame(b, args.frames)
                b.page.close()
                print_allocations(b)
            measure_frame_rates(browser, benches, args.rounds, args.frames, args.warmup)
        browser.close()
        if args.saves:
            # Saves in a browser as a surgeon's runs it (frames paced by the display): with the frame-rate
            # limit off, the render loop takes every turn of the page's main thread, and the save's
            # response and the new overlay wait behind it for tens of seconds (measured: 52 s).
            browser = p.chromium.launch(executable_path="/usr/bin/chromium", headless=True, args=gl)
            bench = Bench("viewer", page_url, "window.ralpmrViewer && window.ralpmrViewer.ready", "window.ralpmrViewer")
            bench.open(browser)
            if args.saves_only:  # one tab: what the viewer allocates per frame, as a surgeon's browser runs it
                bench.alloc = allocations_per_frame(bench, args.frames)
                print_allocations(bench)
            saves = save_round_trips(bench, case, capture_id, args.saves)
            browser.close()
    return benches, w, h, weight, saves


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=100, help="measured frames per burst")
    ap.add_argument("--warmup", type=int, default=30, help="frames run unmeasured before each burst")
    ap.add_argument("--rounds", type=int, default=7, help="measurement cycles (the median of their ratios is reported)")
    ap.add_argument("--case", default=None, help="demo case folder (default: a fresh one in a temporary folder)")
    ap.add_argument(
        "--without",
        type=lambda s: [x for x in s.split(",") if x],
        default=[],
        help="ablation: also measure the viewer without each of these (gizmo,labels,lines,mri,panel)",
    )
    ap.add_argument(
        "--variant",
        action="append",
        default=[],
        metavar="NAME=QUERY",
        help="also measure the viewer page with this query string",
    )
    ap.add_argument("--saves", type=int, default=5, help="save round trips to time (0: none)")
    ap.add_argument("--no-all", action="store_true", help="no viewer-all page (everything of --without left out)")
    ap.add_argument("--saves-only", action="store_true", help="time the save round trip only")
    ap.add_argument("--gpu", action="store_true", help="use the machine's GPU instead of SwiftShader")
    ap.add_argument(
        "--sync", action="store_true", help="wait for each frame to be drawn (one pixel read back; use few --frames)"
    )
    ap.add_argument("-v", "--verbose", action="store_true", help="print every burst as it ends")
    args = ap.parse_args()
    viewer_frames.VERBOSE = args.verbose
    viewer_frames.SYNC = args.sync

    with tempfile.TemporaryDirectory(prefix="ralpmr-viewer-bench-") as tmp_name:
        tmp = Path(tmp_name)
        cases = tmp / "cases"
        cases.mkdir()
        if args.case:
            src = Path(args.case)
            shutil.copytree(src, cases / src.name, symlinks=True)
            case = cases / src.name
        else:
            case = cases / "demo"
        case, capture_id = ensure_capture(case)
        triangles = budget_scene(case, capture_id, case / "captures" / capture_id / "scene.glb")
        # The capture now shows the budget scene: both pages load the very same file.
        bench = tmp / "bench"
        bench.mkdir()
        shutil.copyfile(case / "captures" / capture_id / "scene.glb", bench / "scene.glb")
        from ralpmr.viewer.app import warm_up

        warm_up()  # as `ralpmr view` does at start: the first save does not pay for imports
        url, server = serve(cases, bench)
        benches, w, h, weight, saves = run_browser(args, url, case, capture_id)
        server.should_exit = True
    if benches:
        report(benches, triangles, w, h, args)
    unpacked, sent, files = weight
    print(
        f"page and assets besides the scenes: {unpacked / 1e6:.2f} MB unpacked, {sent / 1e6:.2f} MB sent, "
        f"{len(files)} files; target <= 3 MB: {'met' if unpacked <= 3e6 else 'NOT met'}"
    )
    for path, size in files:
        print(f"  {size / 1e3:9.1f} kB  {path}")
    if saves:
        med = statistics.median
        print(
            f"save round trip (median of {len(saves)}, load {med(s['load'] for s in saves):.1f}): click -> saved "
            f"{med(s['saved_s'] for s in saves):.2f} s (capture API {med(s['server_s'] for s in saves):.2f} s), "
            f"-> overlay on screen {med(s['overlay_s'] for s in saves):.2f} s; nudge_capture in-process "
            f"{med(s['direct_s'] for s in saves):.2f} s; target <= 1.5 s: "
            f"{'met' if med(s['overlay_s'] for s in saves) <= 1.5 else 'NOT met'}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
