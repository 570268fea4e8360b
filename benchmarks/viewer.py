"""The viewer's frame rate beside three.js's plain glTF viewer, on the same 125k-triangle capture scene.

    python benchmarks/viewer.py [--frames 240] [--rounds 3] [--case cases/demo]

Workload: the demo capture (made with ``ralpmr demo``'s steps if the case has none), its
scene rebuilt at the paper's budget: every pre-op structure at full resolution and the
stereo surface subdivided, written with the 125,000-triangle budget (so decimated to it).

Two pages, same scene, same canvas size (the endoscope image's aspect), same browser,
same run, alternating A/B ``--rounds`` times:

- ``viewer``: the capture page of ``ralpmr view`` in its endoscope view (structures,
  stereo surface, gizmo, measurement labels, MR planes loaded);
- ``plain``: a page with only three.js's GLTFLoader, two lights and the scene's glTF camera.

Measured: frames per second and frame time p50/p95 (requestAnimationFrame timestamps,
vsync and frame-rate limit off), page load to first frame, and JS heap growth per frame
(after a forced GC; ~0 means nothing is allocated per frame).  Headless Chromium with
software GL (SwiftShader) unless ``--gpu``: absolute numbers say little about a headset,
the ratio is the point.  Target (issue 14): viewer >= 0.9 x the plain page's frame rate.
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
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))
sys.path.insert(0, str(REPO))

PLAIN_PAGE = """<!doctype html><html><head><meta charset="utf-8"><link rel="icon" href="data:,">
<script type="importmap">{"imports": {"three": "/vendor/three/build/three.module.js",
"three/addons/": "/vendor/three/examples/jsm/"}}</script>
<style>html,body{margin:0;background:#000} canvas{display:block}</style></head><body><canvas id="c"></canvas>
<script type="module">
import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
const q = new URLSearchParams(location.search);
const w = +q.get('w'), h = +q.get('h');
const renderer = new THREE.WebGLRenderer({ canvas: document.getElementById('c'), antialias: true });
renderer.setPixelRatio(1); renderer.setSize(w, h);
const scene = new THREE.Scene();
scene.add(new THREE.HemisphereLight(0xffffff, 0x303840, 1.6));
const gltf = await new GLTFLoader().loadAsync(q.get('scene'));
scene.add(gltf.scene);
const camera = gltf.cameras[0];
camera.add(new THREE.DirectionalLight(0xffffff, 1.8)); scene.add(camera);
camera.aspect = w / h; camera.updateProjectionMatrix();
window.bench = { frames: 0 };
renderer.setAnimationLoop(() => { window.bench.frames++; renderer.render(scene, camera); });
await new Promise((r) => requestAnimationFrame(() => requestAnimationFrame(r)));
window.bench.firstFrameMs = performance.now();
</script></body></html>"""

MEASURE_JS = """async (n) => {
  const t = [];
  await new Promise((done) => {
    const step = (ts) => { t.push(ts); if (t.length <= n) requestAnimationFrame(step); else done(); };
                                requestAnimationFrame(step); });
  const dt = []; for (let i = 1; i < t.length; i++) dt.push(t[i] - t[i - 1]);
  return dt;
}"""
HEAP_JS = """async (n) => {
  gc(); await new Promise((r) => setTimeout(r, 50)); gc();
  const before = performance.memory.usedJSHeapSize;
  let k = 0;
  await new Promise((done) => { const step = () => { if (++k < n) requestAnimationFrame(step); else done(); };
                                           requestAnimationFrame(step); });
  return (performance.memory.usedJSHeapSize - before) / n;
}"""


def ensure_capture(case: Path) -> tuple[Path, str]:
    """The demo case with pre-op and a capture (made like `ralpmr demo` if missing)."""
    from ralpmr.pipeline.capture import run_capture
    from ralpmr.cli.demo import ensure_demo_case
    from ralpmr.pipeline.preop import run_preop

    ensure_demo_case(case)
    run_preop(case)
    caps = sorted(p for p in (case / "captures").glob("*") if (p / "surface.npz").is_file()) \
        if (case / "captures").is_dir() else []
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
    from ralpmr.scene.gltf import DEFAULT_MAX_TRIANGLES, build_capture_scene
    from ralpmr.pipeline.preop import load_preop

    folder = case / "captures" / capture_id
    rec = CaptureRecord(folder)
    reg = json.loads((folder / "registration.json").read_text())
    preop = load_preop(case / "preop")
    calib = load_calibration(folder / "calibration.json" if (folder / "calibration.json").is_file()
                             else case / "calibration.json")
    V, F, uv = rec.surface()
    total = sum(len(f) for _, f in preop.meshes.values()) + len(F)
    while total < 1.3 * DEFAULT_MAX_TRIANGLES:  # enough triangles that the budget, not the data, decides
        V, F, attrs = trimesh.remesh.subdivide(V, F, vertex_attributes={"uv": uv})
        uv = attrs["uv"]
        total = sum(len(f) for _, f in preop.meshes.values()) + len(F)
    left = cv2.imread(str(rec.left_image()))
    image = cv2.imencode(".png", left)[1].tobytes()
    sb = build_capture_scene(preop.meshes, np.array(reg["T_mri_to_camera"]), (V, F, uv, image),
                             {"case_id": case.name, "capture_id": capture_id}, camera_matrix=calib.left.K,
                             image_size=left.shape[1::-1])
    summary = sb.write_glb(out)
    return summary.triangles


def serve(cases_dir: Path, bench_dir: Path):
    import uvicorn
    from starlette.applications import Starlette
    from starlette.responses import FileResponse, HTMLResponse
    from starlette.routing import Mount, Route

    from ralpmr.viewer.app import create_app

    viewer = create_app(cases_dir)
    app = Starlette(routes=[
        Route("/bench/plain.html", lambda r: HTMLResponse(PLAIN_PAGE)),
        Route("/bench/scene.glb", lambda r: FileResponse(bench_dir / "scene.glb", media_type="model/gltf-binary")),
        Mount("/", viewer),
    ])
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    sock.listen(64)
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning"))
    threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True).start()
    return f"http://127.0.0.1:{sock.getsockname()[1]}", server


def stats(dt: list[float]) -> dict:
    a = np.asarray(dt[5:])  # the first frames after a navigation warm caches
    return {"fps": 1000.0 / float(a.mean()), "p50_ms": float(np.percentile(a, 50)),
            "p95_ms": float(np.percentile(a, 95))}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=240)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--case", default=None, help="demo case folder (default: a fresh one in a temporary folder)")
    ap.add_argument("--gpu", action="store_true", help="use the machine's GPU instead of SwiftShader")
    args = ap.parse_args()
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory(prefix="ralpmr-viewer-bench-") as tmp:
        tmp = Path(tmp)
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
        url, server = serve(cases, bench)
        gl = [] if args.gpu else ["--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]
        flags = gl + ["--ignore-gpu-blocklist", "--disable-gpu-vsync", "--disable-frame-rate-limit",
                      "--enable-precise-memory-info", "--js-flags=--expose-gc"]
        results = {"viewer": [], "plain": []}
        loads = {"viewer": [], "plain": []}
        heap = {"viewer": [], "plain": []}
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path="/usr/bin/chromium", headless=True, args=flags)
            def open_page():
                pg = browser.new_page(viewport={"width": 1400, "height": 860})
                pg.set_default_timeout(180_000)
                return pg

            page = open_page()
            page.goto(f"{url}/cases/{case.name}/captures/{capture_id}")
            page.wait_for_function("window.ralpmrViewer && window.ralpmrViewer.ready")
            w, h = page.evaluate("[window.ralpmrViewer.endoViewport.w, window.ralpmrViewer.endoViewport.h]")
            page.close()
            for _ in range(args.rounds):
                for name in ("viewer", "plain"):
                    page = open_page()  # one page per measurement: nothing carried over between the two
                    if name == "viewer":
                        page.goto(f"{url}/cases/{case.name}/captures/{capture_id}")
                        page.wait_for_function("window.ralpmrViewer && window.ralpmrViewer.ready")
                        loads[name].append(page.evaluate("window.ralpmrViewer.firstFrameMs"))
                    else:
                        page.goto(f"{url}/bench/plain.html?w={w}&h={h}&scene=/bench/scene.glb")
                        page.wait_for_function("window.bench && window.bench.firstFrameMs")
                        loads[name].append(page.evaluate("window.bench.firstFrameMs"))
                    results[name].append(stats(page.evaluate(MEASURE_JS, args.frames)))
                    heap[name].append(page.evaluate(HEAP_JS, args.frames))
                    page.close()
                    r = results[name][-1]
                    print(f"  round {len(results[name])} {name}: {r['fps']:.1f} fps, p50 {r['p50_ms']:.1f} ms, "
                          f"p95 {r['p95_ms']:.1f} ms, first frame {loads[name][-1]:.0f} ms", flush=True)
            browser.close()
        server.should_exit = True

    def med(name, key):
        return statistics.median(r[key] for r in results[name])

    print(f"viewer benchmark: capture scene of {triangles} triangles, canvas {w}x{h}, "
          f"{'GPU' if args.gpu else 'SwiftShader (software GL)'}, {args.frames} frames x {args.rounds} rounds, "
          f"{os.cpu_count()} CPUs")
    print(f"{'page':8s} {'fps':>7s} {'p50 ms':>8s} {'p95 ms':>8s} {'load->first frame ms':>21s} {'heap B/frame':>13s}")
    for name in ("viewer", "plain"):
        print(f"{name:8s} {med(name, 'fps'):7.1f} {med(name, 'p50_ms'):8.1f} {med(name, 'p95_ms'):8.1f} "
              f"{statistics.median(loads[name]):21.0f} {statistics.median(heap[name]):13.0f}")
    ratio = med("viewer", "fps") / med("plain", "fps")
    per_round = [a["fps"] / b["fps"] for a, b in zip(results["viewer"], results["plain"])]
    print(f"frame-rate ratio viewer / plain: {ratio:.3f} (per round: {', '.join(f'{r:.3f}' for r in per_round)}); "
          f"target >= 0.9: {'met' if ratio >= 0.9 else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
