"""The viewer page in a real browser: Debian's Chromium (headless, software GL) driven by Playwright,
against a live ``ralpmr view`` on a free loopback port over the demo case."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ralpmr.viewer.app import vendor_dir

CHROMIUM = Path(os.environ.get("RALPMR_CHROMIUM", "/usr/bin/chromium"))
pytestmark = [
    pytest.mark.skipif(not CHROMIUM.is_file(), reason=f"{CHROMIUM} not installed (scripts/install.sh test)"),
    pytest.mark.skipif(not (vendor_dir() / "three" / "build" / "three.module.js").is_file(),
                       reason="viewer web libraries not installed (scripts/install.sh)"),
]
playwright_api = pytest.importorskip("playwright.sync_api")

#: Software GL that works on machines without a GPU (CI).
CHROMIUM_ARGS = ["--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"]
VIEWPORT = {"width": 1100, "height": 700}
CAPTURE = "/cases/demo/captures/first"


@pytest.fixture(scope="module")
def cases(viewer_cases, tmp_path_factory):
    out = tmp_path_factory.mktemp("viewer-browser") / "cases"
    shutil.copytree(viewer_cases, out, symlinks=True)  # a capture's current revision is a link
    return out


@contextlib.contextmanager
def running_view(cases):
    """``ralpmr view`` on *cases* (a free port, its own process group): its base URL."""
    proc = subprocess.Popen([sys.executable, "-m", "ralpmr", "view", "--cases", str(cases), "--port", "0"],
                            stdout=subprocess.PIPE, text=True, start_new_session=True)
    try:
        line = proc.stdout.readline().strip()
        assert line.startswith("ralpmr view: http://127.0.0.1:"), line
        yield line.split(" ", 2)[-1].rstrip("/")
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=30)


@pytest.fixture(scope="module")
def server(cases):
    with running_view(cases) as url:
        yield url


@pytest.fixture(scope="module")
def browser():
    with playwright_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS)
        yield b
        b.close()


class Page:
    """A page with its console messages collected."""

    def __init__(self, browser, url):
        self.page = browser.new_page(viewport=VIEWPORT)
        self.messages = []
        self.page.on("console", lambda m: self.messages.append((m.type, m.text)))
        self.page.on("pageerror", lambda e: self.messages.append(("pageerror", str(e))))
        self.page.set_default_timeout(90_000)  # software GL on a shared CI machine can be slow
        self.page.goto(url, wait_until="domcontentloaded")
        self.page.wait_for_function("window.ralpmrViewer && (window.ralpmrViewer.ready || window.ralpmrViewer.error)",
                                    timeout=90_000)
        assert self.js("window.ralpmrViewer.error || null") is None, self.js("window.ralpmrViewer.error")

    def js(self, code, arg=None):
        return self.page.evaluate(code, arg)

    def frames(self, n=3):
        start = self.js("window.ralpmrViewer.frames")
        # polled on a timer: an immersive session may pause the window's animation frames
        self.page.wait_for_function(f"window.ralpmrViewer.frames >= {start + n}", polling=50, timeout=90_000)

    def canvas(self) -> np.ndarray:
        import cv2

        self.frames()
        png = self.page.locator("#view").screenshot()
        return cv2.cvtColor(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)

    def errors(self):
        return [m for m in self.messages if m[0] in ("error", "pageerror")]

    def close(self):
        self.page.close()


@pytest.fixture(scope="module")
def capture_page(browser, server):
    """One page for the capture tests (loading costs seconds under software GL); each test undoes its changes."""
    p = Page(browser, server + CAPTURE)
    yield p
    p.close()


def _registration(cases):
    return json.loads((cases / "demo" / "captures" / "first" / "registration.json").read_text())


def test_index_lists_every_case_and_capture_as_links(browser, server):
    p = Page(browser, server + "/")
    hrefs = p.js("[...document.querySelectorAll('#case-list a')].map(a => a.getAttribute('href'))")
    assert hrefs == ["/cases/demo", "/cases/demo/live", CAPTURE]  # the case, its live page, its capture
    assert p.errors() == []
    p.close()


def test_demo_capture_loads_with_no_console_errors_and_lists_the_scene_nodes(capture_page, cases):
    from ralpmr.scene.glb import read_glb

    p = capture_page
    p.frames(5)
    assert p.errors() == [], p.messages
    gltf, _ = read_glb((cases / "demo" / "captures" / "first" / "scene.glb").read_bytes())
    nodes = gltf["nodes"]
    preop = next(n for n in nodes if n.get("name") == "preop")
    expected = [nodes[i]["name"] for i in preop["children"]] + ["stereo_surface"]
    listed = p.js("[...document.querySelectorAll('#structures tr')].map(tr => tr.dataset.node)")
    assert listed == expected
    # the prostate is the scene's wireframe, the stereo surface unlit
    assert p.js("window.ralpmrViewer.structures.find(o => o.name === 'prostate').isLineSegments")
    assert p.js("window.ralpmrViewer.structures.find(o => o.name === 'stereo_surface').material.type") == \
        "MeshBasicMaterial"


def test_the_page_and_what_it_loads_besides_the_scenes_fit_in_3_mb_from_this_server(capture_page, server):
    # Everything the page loaded, as the browser counts it (Resource Timing), not a list of expected files.
    loaded = capture_page.js("""() => [performance.getEntriesByType('navigation')[0],
        ...performance.getEntriesByType('resource')].map((e) => [e.name, e.decodedBodySize])""")
    assert all(url.startswith(server + "/") for url, _ in loaded), loaded  # nothing from the internet
    page = {url[len(server):]: size for url, size in loaded if "/api/" not in url}
    assert {"/static/viewer.js", "/vendor/three/build/three.core.js", "/vendor/three/build/three.module.js",
            "/vendor/three/examples/jsm/controls/TransformControls.js"} <= set(page), page
    assert sum(page.values()) <= 3_000_000, page


def test_hiding_a_structure_changes_the_pixels_where_it_was(capture_page):
    p = capture_page
    before = p.canvas()
    p.page.locator("#structures tr[data-node='prostate'] input[type=checkbox]").uncheck()
    after = p.canvas()
    changed = np.abs(before.astype(int) - after.astype(int)).sum(axis=2) > 30
    assert changed.sum() > 2000
    # ... and only where the prostate is drawn: inside the box of the prostate's projection
    box = p.js("""(() => { const V = window.ralpmrViewer; const o = V.structures.find(s => s.name === 'prostate');
        const b = new o.geometry.boundingBox.constructor().setFromObject(o, true); const c = V.endoCam;
        const xs = [], ys = []; for (const x of [b.min.x, b.max.x]) for (const y of [b.min.y, b.max.y])
        for (const z of [b.min.z, b.max.z]) {
          const v = b.min.clone().set(x, y, z).project(c); xs.push(v.x); ys.push(v.y); }
        return [Math.min(...xs), Math.max(...xs), Math.min(...ys), Math.max(...ys)]; })()""")
    h, w = changed.shape
    ys, xs = np.nonzero(changed)
    nx, ny = xs / w * 2 - 1, 1 - ys / h * 2
    inside = (nx >= box[0] - 0.02) & (nx <= box[1] + 0.02) & (ny >= box[2] - 0.02) & (ny <= box[3] + 0.02)
    assert inside.mean() > 0.99
    p.page.locator("#structures tr[data-node='prostate'] input[type=checkbox]").check()


def test_endoscope_view_silhouette_matches_the_overlay(capture_page, cases):
    """The page's prostate through the endoscope camera vs the silhouette overlay.png outlines."""
    import cv2

    from ralpmr.io.calibration import load_calibration
    from ralpmr.pipeline.records import load_preop
    from ralpmr.scene.overlay import silhouette_mask
    from ralpmr.transforms import apply_transform

    p = capture_page
    p.js("""(() => { const V = window.ralpmrViewer; V.enterEndoscopeView();
        for (const o of V.structures) o.visible = o.name === 'prostate';
        for (const m of V.measurements) m.group.visible = false;
        V.gizmo.getHelper().visible = false; document.getElementById('overlay-img').hidden = true;
        V.renderer.setClearColor(0x000000); })()""")
    img = p.canvas()
    drawn = (img.max(axis=2) > 40).astype(np.uint8)
    # The wireframe is lines: close the gaps between edges and fill the inside to get its silhouette.
    closed = cv2.morphologyEx(drawn, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (25, 25)))
    contours, _ = cv2.findContours(closed, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    page_mask = np.zeros_like(closed)
    cv2.drawContours(page_mask, [max(contours, key=cv2.contourArea)], -1, 1, thickness=-1)

    calib = load_calibration(cases / "demo" / "calibration.json")
    V, F = load_preop(cases / "demo" / "preop").meshes["prostate"]
    T = np.array(_registration(cases)["T_mri_to_camera"])
    w_img, h_img = calib.image_size
    truth = silhouette_mask(apply_transform(T, V), F, calib.left.K, calib.left.dist, (w_img, h_img)).astype(np.uint8)
    truth = cv2.resize(truth, (page_mask.shape[1], page_mask.shape[0]), interpolation=cv2.INTER_NEAREST)
    iou = (truth & page_mask).sum() / (truth | page_mask).sum()
    print(f"endoscope view IoU with the overlay silhouette: {iou:.3f}")
    p.js("""(() => { const V = window.ralpmrViewer; for (const o of V.structures) o.visible = true;
        for (const m of V.measurements) m.group.visible = true; V.gizmo.getHelper().visible = true;
        document.getElementById('overlay-img').hidden = false; V.renderer.setClearColor(0x05080b); })()""")
    assert iou >= 0.9


def test_mr_plane_renders_at_the_tumour_and_moves_with_the_slider(browser, server, cases):
    p = Page(browser, server + "/cases/demo")
    preop = json.loads((cases / "demo" / "preop" / "preop.json").read_text())
    geo = preop["mri_volume"]
    expected = round((preop["tumor_centroid_mri"][2] - geo["origin_lps_mm"][2]) / geo["spacing_mm"])
    assert p.js("window.ralpmrViewer.mri.planes.axial.index") == expected
    # the distance labels are page elements over the canvas (in its screenshot too), not the plane's pixels
    p.js("document.getElementById('labels').hidden = true")
    with_plane = p.canvas()
    p.page.locator("#mri-show").uncheck()
    without = p.canvas()
    p.js("document.getElementById('labels').hidden = false")
    assert (np.abs(with_plane.astype(int) - without.astype(int)).sum(axis=2) > 30).sum() > 5000
    p.page.locator("#mri-show").check()
    p.page.select_option("#mri-orientation", "sagittal")
    p.page.locator("#mri-slice").fill("10")
    assert p.js("window.ralpmrViewer.mri.planes.sagittal.index") == 10
    assert p.js("window.ralpmrViewer.mri.planes.sagittal.mesh.visible")
    assert not p.js("window.ralpmrViewer.mri.planes.axial.mesh.visible")
    assert p.errors() == []
    p.close()


def _find_gizmo_handle(p, axis="X"):
    """Hover along the screen from the pivot until the gizmo's *axis* handle lights up."""
    cx, cy = p.js("""(() => { const V = window.ralpmrViewer; const r = V.renderer.domElement.getBoundingClientRect();
        const v = V.pivot.getWorldPosition(V.pivot.position.clone()).project(V.endoscopeMode ? V.endoCam : V.camera);
        return [r.left + (v.x + 1) / 2 * r.width, r.top + (1 - v.y) / 2 * r.height]; })()""")
    for dx in range(8, 200, 4):
        p.page.mouse.move(cx + dx, cy)
        if p.js("window.ralpmrViewer.gizmo.axis") == axis:
            return cx + dx, cy
    raise AssertionError("gizmo handle not found")


def drag_gizmo_x(p, steps=8, step_px=8):
    """Drag the gizmo's x handle to the right by *steps* × *step_px* screen pixels."""
    x, y = _find_gizmo_handle(p, "X")
    p.page.mouse.down()
    for k in range(1, steps + 1):
        p.page.mouse.move(x + step_px * k, y)
    p.page.mouse.up()


def test_gizmo_drag_and_save_writes_the_expected_history_entry(capture_page, cases):
    p = capture_page
    n0 = len(_registration(cases)["history"])
    T0 = np.array(_registration(cases)["T_mri_to_camera"])
    # view only by default: no gizmo in the scene until Move (or Rotate) is chosen
    in_scene = "(() => { const V = window.ralpmrViewer; return V.gizmo.getHelper().parent === V.scene; })()"
    assert p.js("window.ralpmrViewer.tool") is None and not p.js(in_scene)
    p.page.locator("#btn-move").click()
    assert p.js("window.ralpmrViewer.tool") == "translate" and p.js(in_scene)
    drag_gizmo_x(p)
    T_page = np.array(p.js("window.ralpmrViewer.currentTransform()"))
    dt = T_page[:3, 3] - T0[:3, 3]
    assert abs(dt[0]) > 1.0 and abs(dt[1]) < 0.05 and abs(dt[2]) < 0.05  # along the camera's x axis only
    np.testing.assert_allclose(T_page[:3, :3], T0[:3, :3], atol=1e-5)
    p.page.locator("#btn-save").click()
    p.page.wait_for_function("document.getElementById('status').textContent.startsWith('alignment saved')",
                             timeout=60_000)
    reg = _registration(cases)
    assert len(reg["history"]) == n0 + 1
    entry = reg["history"][-1]
    assert entry["source"] == "viewer" and entry["action"] == "nudge"
    np.testing.assert_allclose(entry["T_mri_to_camera"], T_page, atol=1e-3)
    np.testing.assert_allclose(np.array(entry["T_correction"]) @ T0, T_page, atol=1e-3)
    # Move again (or Esc) switches the tool off: the gizmo is detached and leaves the scene
    p.page.locator("#btn-move").click()
    assert p.js("window.ralpmrViewer.tool") is None and not p.js(in_scene)
    assert p.js("window.ralpmrViewer.gizmo.object === undefined")
    p.page.keyboard.press("e")
    assert p.js("window.ralpmrViewer.tool") == "rotate" and p.js(in_scene)
    p.page.keyboard.press("Escape")
    assert p.js("window.ralpmrViewer.tool") is None and not p.js(in_scene)
    print(f"save round trip (gizmo -> history -> re-rendered capture): {p.js('window.ralpmrViewer.lastSaveMs'):.0f} ms")
    # undo from the page: a new entry restoring the one before
    p.page.locator("#history li").nth(n0 - 1).locator("button").click()
    p.page.wait_for_function("document.getElementById('status').textContent.startsWith('restored')", timeout=60_000)
    reg = _registration(cases)
    assert len(reg["history"]) == n0 + 2 and reg["history"][-1]["action"] == "revert"
    np.testing.assert_allclose(reg["T_mri_to_camera"], T0, atol=1e-6)
    np.testing.assert_allclose(p.js("window.ralpmrViewer.currentTransform()"), T0, atol=1e-3)
    assert p.errors() == []


def _xr_frames(p, n=4):
    p.frames(n)


def test_webxr_session_under_an_emulated_headset_grab_scale_lock_and_save(browser, server, cases):
    p = Page(browser, server + CAPTURE + "?xr=emulate&view=overview")
    p.page.wait_for_function("!document.getElementById('btn-vr').disabled", timeout=30_000)
    p.page.locator("#btn-vr").click()
    p.page.wait_for_function("window.ralpmrViewer.xr.session !== null", timeout=30_000)
    n0 = len(_registration(cases)["history"])
    T0 = np.array(p.js("window.ralpmrViewer.currentTransform()"))
    k = p.js("window.ralpmrViewer.world.scale.x")
    set_pos = "([x, y, z]) => window.ralpmrViewer.xr.device.controllers.right.position.set(x, y, z)"
    button = "([id, v]) => window.ralpmrViewer.xr.device.controllers.right.updateButtonValue(id, v)"
    p.js(set_pos, [0.1, 1.2, -0.3])
    _xr_frames(p)
    # locked: a squeeze does not move the models
    p.js("window.ralpmrViewer.setLocked(true)")
    p.js(button, ["squeeze", 1.0])
    _xr_frames(p)
    p.js(set_pos, [0.2, 1.2, -0.3])
    _xr_frames(p)
    p.js(button, ["squeeze", 0.0])
    _xr_frames(p)
    np.testing.assert_allclose(p.js("window.ralpmrViewer.currentTransform()"), T0, atol=1e-6)
    p.js("window.ralpmrViewer.setLocked(false)")
    # squeeze-grab, move the controller by a known offset, let go
    p.js(set_pos, [0.1, 1.2, -0.3])
    _xr_frames(p)
    p.js(button, ["squeeze", 1.0])
    _xr_frames(p)
    assert p.js("window.ralpmrViewer.xrState.grabbedBy") >= 0
    offset = np.array([0.05, -0.02, 0.03])  # metres, in the room
    p.js(set_pos, (np.array([0.1, 1.2, -0.3]) + offset).tolist())
    _xr_frames(p)
    p.js(button, ["squeeze", 0.0])
    _xr_frames(p)
    # room metres -> camera mm: undo the world scale, glTF metres -> mm, glTF (y up, -z) -> OpenCV (y down, z)
    expected_mm = offset / k * 1000.0 * np.array([1.0, -1.0, -1.0])
    T_page = np.array(p.js("window.ralpmrViewer.currentTransform()"))
    np.testing.assert_allclose(T_page[:3, 3] - T0[:3, 3], expected_mm, atol=0.05)
    np.testing.assert_allclose(T_page[:3, :3], T0[:3, :3], atol=1e-5)
    # Save from inside the session: the A button
    p.js(button, ["a-button", 1.0])
    _xr_frames(p)
    p.js(button, ["a-button", 0.0])
    p.page.wait_for_function("document.getElementById('status').textContent.startsWith('alignment saved')",
                             timeout=60_000)
    reg = _registration(cases)
    assert len(reg["history"]) == n0 + 1 and reg["history"][-1]["source"] == "viewer"
    np.testing.assert_allclose(np.array(reg["T_mri_to_camera"])[:3, 3] - T0[:3, 3], expected_mm, atol=0.05)
    # both grips scale the whole scene
    left_pos = "([x, y, z]) => window.ralpmrViewer.xr.device.controllers.left.position.set(x, y, z)"
    left_button = "([id, v]) => window.ralpmrViewer.xr.device.controllers.left.updateButtonValue(id, v)"
    p.js(left_pos, [-0.1, 1.2, -0.3])
    p.js(set_pos, [0.1, 1.2, -0.3])
    _xr_frames(p)
    p.js(left_button, ["squeeze", 1.0])
    p.js(button, ["squeeze", 1.0])
    _xr_frames(p)
    p.js(left_pos, [-0.2, 1.2, -0.3])
    p.js(set_pos, [0.2, 1.2, -0.3])
    _xr_frames(p)
    assert p.js("window.ralpmrViewer.world.scale.x") == pytest.approx(2 * k, rel=0.02)
    p.js(left_button, ["squeeze", 0.0])
    p.js(button, ["squeeze", 0.0])
    _xr_frames(p)
    np.testing.assert_allclose(p.js("window.ralpmrViewer.currentTransform()"), reg["T_mri_to_camera"], atol=1e-3)
    assert p.errors() == [], p.messages
    p.close()


def test_in_vr_the_mr_plane_is_grabbed_through_the_volume_the_trigger_measures_and_b_locks(browser, server, cases):
    p = Page(browser, server + "/cases/demo?xr=emulate")
    p.page.wait_for_function("!document.getElementById('btn-vr').disabled", timeout=30_000)
    p.page.locator("#btn-vr").click()
    p.page.wait_for_function("window.ralpmrViewer.xr.session !== null", timeout=30_000)
    _xr_frames(p)
    # point the right controller straight down at the axial plane, above the prostate
    centre = p.js("""(() => { const V = window.ralpmrViewer;
        return V.preop.localToWorld(V.prostateCentreLps.clone()).toArray(); })()""")
    ctrl = "window.ralpmrViewer.xr.device.controllers.right"
    down = "quaternion.set(-Math.SQRT1_2, 0, 0, Math.SQRT1_2)"  # -90 degrees about x: the ray points down
    p.js(f"([x, y, z]) => {{ {ctrl}.position.set(x, y, z); {ctrl}.{down}; }}",
         [centre[0], centre[1] + 0.15, centre[2]])
    _xr_frames(p)
    index0 = p.js("window.ralpmrViewer.mri.planes.axial.index")
    p.js(f"{ctrl}.updateButtonValue('squeeze', 1)")
    _xr_frames(p)
    assert p.js("window.ralpmrViewer.xrState.planeDrag !== null")
    k = p.js("window.ralpmrViewer.world.scale.x")
    spacing = json.loads((cases / "demo" / "preop" / "preop.json").read_text())["mri_volume"]["spacing_mm"]
    p.js(f"([x, y, z]) => {ctrl}.position.set(x, y, z)", [centre[0], centre[1] + 0.15 + 0.05, centre[2]])
    _xr_frames(p)
    p.js(f"{ctrl}.updateButtonValue('squeeze', 0)")
    _xr_frames(p)
    moved = p.js("window.ralpmrViewer.mri.planes.axial.index") - index0
    # up in the room is superior (+S) in the planning scene: 5 cm / scale -> mm / spacing slices
    assert moved == pytest.approx(0.05 / k * 1000 / spacing, abs=1.0)
    # point-to-point measurement with the trigger: ray up, above everything, so each point is the controller tip
    up = "quaternion.set(Math.SQRT1_2, 0, 0, Math.SQRT1_2)"
    offset = np.array([0.04, 0.0, 0.03])  # 5 cm in the room
    for pos in (np.array(centre) + [0, 0.3, 0], np.array(centre) + [0, 0.3, 0] + offset):
        p.js(f"([x, y, z]) => {{ {ctrl}.position.set(x, y, z); {ctrl}.{up}; }}", pos.tolist())
        _xr_frames(p)
        p.js(f"{ctrl}.updateButtonValue('trigger', 1)")
        _xr_frames(p)
        p.js(f"{ctrl}.updateButtonValue('trigger', 0)")
        _xr_frames(p)
    assert p.js("window.ralpmrViewer.ruler.distance") == pytest.approx(0.05 / k * 1000, rel=1e-3)
    shown = f"{0.05 / k * 1000:.1f} mm"
    assert p.js("window.ralpmrViewer.ruler.group.userData.label !== undefined")  # drawn in the view, labelled
    assert p.js("document.getElementById('measure-out').textContent") == shown
    # B locks and unlocks the models from inside the session
    for expected in (True, False):
        p.js(f"{ctrl}.updateButtonValue('b-button', 1)")
        _xr_frames(p)
        p.js(f"{ctrl}.updateButtonValue('b-button', 0)")
        _xr_frames(p)
        assert p.js("window.ralpmrViewer.locked") is expected
    assert p.errors() == [], p.messages
    p.close()
