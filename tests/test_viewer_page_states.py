"""The viewer page in the states a newcomer meets besides a good capture: the index alone, a failed
registration, an unknown capture, a narrow window, the keyboard (Debian's Chromium via Playwright,
against a live ``ralpmr view``; the launch and the page helper are ``tests/test_viewer_browser.py``'s)."""

from __future__ import annotations

import json
import shutil

import pytest

pytest.importorskip("playwright.sync_api")
from test_viewer_browser import CAPTURE, Page, browser, pytestmark, server  # noqa: E402, F401  (fixtures)

FAILED = "/cases/demo/captures/failed"
REASON = "gland deformed under an instrument: rigid pose unreliable (predicted rotation error 8.3° > 5°)"


@pytest.fixture(scope="module")
def cases(viewer_cases, tmp_path_factory):
    """The demo case, with a copy of its capture whose registration says it failed.

    The copy keeps the structures in its scene (a real failed capture has none): the page itself
    must not draw anything that depends on the pose.
    """
    out = tmp_path_factory.mktemp("viewer-states") / "cases"
    shutil.copytree(viewer_cases, out, symlinks=True)
    captures = out / "demo" / "captures"
    shutil.copytree(captures / "first", captures / "failed", symlinks=True)
    path = (captures / "failed" / "registration.json").resolve()
    reg = json.loads(path.read_text())
    reg.update(status="failed", reason=REASON)
    path.write_text(json.dumps(reg))
    _with_masked_points(out / "demo", "first", "masked")
    shutil.copytree(captures / "first", captures / "moved", symlinks=True)
    shutil.rmtree(captures / "moved" / "revisions")  # its `current` link now points at nothing
    return out


def _with_masked_points(case, source: str, capture: str) -> None:
    """A copy of capture *source* whose scene has the ``masked_points`` a surgical view's has (a clean
    phantom masks nothing): the capture scene rebuilt by the pipeline with a patch of points at 80 mm."""
    import numpy as np

    from ralpmr.io.calibration import load_calibration
    from ralpmr.pipeline.records import load_preop
    from ralpmr.pipeline.render import scene_glb

    shutil.copytree(case / "captures" / source, case / "captures" / capture, symlinks=True)
    T = np.array(json.loads((case / "captures" / capture / "registration.json").read_text())["T_mri_to_camera"])
    xs, ys = np.meshgrid(np.linspace(-10, 10, 20), np.linspace(-10, 10, 20))
    points = np.column_stack([xs.ravel(), ys.ravel(), np.full(xs.size, 80.0)])
    glb = scene_glb(load_preop(case / "preop"), T, load_calibration(case / "calibration.json"), None, {}, points)
    (case / "captures" / capture / "scene.glb").resolve().write_bytes(glb)


def test_the_index_shows_the_case_list_and_not_an_empty_viewer(browser, server):  # noqa: F811
    p = Page(browser, server + "/")
    assert p.page.locator("#index").is_visible()
    assert not p.page.locator("#app").is_visible()  # #app is a flex box: `hidden` must still win
    # each capture with its registration status: a failed one is seen before it is opened
    items = p.js("[...document.querySelectorAll('#case-list ul li')].map((li) => li.innerText.trim())")
    assert "failed failed" in items and "first ok" in items
    p.close()


def test_a_failed_registration_draws_nothing_that_depends_on_its_pose(browser, server, cases):  # noqa: F811
    p = Page(browser, server + FAILED)
    p.frames(3)
    banner = p.page.locator("#banner")
    assert banner.is_visible() and "Registration failed" in banner.inner_text() and REASON in banner.inner_text()
    assert p.js("window.ralpmrViewer.aligned") is False
    assert p.js("window.ralpmrViewer.preop.visible") is False
    assert p.js("window.ralpmrViewer.measurements.length") > 0
    assert p.js("window.ralpmrViewer.measurements.every((m) => !m.group.visible)")
    assert p.page.locator("#labels .mlabel:not([hidden])").count() == 0  # no distance on the endoscope image
    assert p.page.locator("#mri-show").is_disabled()
    for button in ("#btn-move", "#btn-rotate", "#btn-save", "#lock"):
        assert p.page.locator(button).is_disabled(), button
    assert p.page.locator("#align-note").is_visible()
    # neither a key nor a save (the headset's A button calls it) can move or "correct" it
    p.page.keyboard.press("w")
    assert p.js("window.ralpmrViewer.tool") is None
    before = (cases / "demo" / "captures" / "failed" / "registration.json").read_text()
    assert p.js("window.ralpmrViewer.saveAlignment()") is None
    assert (cases / "demo" / "captures" / "failed" / "registration.json").read_text() == before
    assert p.errors() == [], p.messages
    p.close()


def test_a_good_capture_shows_its_predicted_error_and_confidence(browser, server, cases):  # noqa: F811
    reg = json.loads((cases / "demo" / "captures" / "first" / "registration.json").read_text())
    p = Page(browser, server + CAPTURE)
    info = p.page.locator("#info").inner_text()
    assert f"tumour {reg['predicted_tre_mm']:.1f} mm" in info
    assert f"rotation {reg['predicted_rotation_deg']:.1f}°" in info
    assert f"{100 * reg['confidence']:.0f} %" in info
    assert not p.page.locator("#banner").is_visible()
    # the automatic entry is not a correction: a capture never corrected has none
    assert f"corrections{len(reg['history']) - 1}" in info.replace("\n", "").replace("\t", "").replace(" ", "")
    p.close()


def _error_page(browser, url: str):
    """A page expected to fail to open (no scene): returned once it shows its error box."""
    p = Page.__new__(Page)
    p.page = browser.new_page()
    p.page.goto(url, wait_until="domcontentloaded")
    p.page.wait_for_function("window.ralpmrViewer && window.ralpmrViewer.error", timeout=60_000)
    return p, p.page.locator("#page-error")


def test_an_unknown_capture_says_so_in_place_of_the_page(browser, server):  # noqa: F811
    p, box = _error_page(browser, server + "/cases/demo/captures/nope")
    assert box.is_visible() and "capture nope of case demo" in box.inner_text()
    assert "unknown capture" in box.inner_text()
    assert p.page.locator("#page-error-back").get_attribute("href") == "/cases/demo"
    assert not p.page.locator("#app").is_visible()
    p.page.close()


def test_a_damaged_capture_is_listed_marked_and_its_page_says_what_is_wrong(browser, server):  # noqa: F811
    # before: a capture whose `current` revision link was broken was left out of the index, silently
    p = Page(browser, server + "/")
    items = p.js("[...document.querySelectorAll('#case-list ul li')].map((li) => li.innerText.trim())")
    assert "moved damaged" in items
    assert "revisions/0000 is missing" in p.page.locator("#case-list .status-damaged").get_attribute("title")
    p.close()
    p, box = _error_page(browser, server + "/cases/demo/captures/moved")
    assert box.is_visible() and "capture moved of case demo" in box.inner_text()
    assert "its current revision revisions/0000 is missing (revisions on disk: none)" in box.inner_text()
    p.page.close()


def test_f_frames_everything_again_after_orbiting(browser, server):  # noqa: F811
    p = Page(browser, server + CAPTURE + "?view=overview")
    pose = "window.ralpmrViewer.camera.position.toArray()"
    start = p.js(pose)
    box = p.page.locator("#view").bounding_box()
    cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    p.page.mouse.move(cx, cy)
    p.page.mouse.down()
    p.page.mouse.move(cx + 120, cy + 40, steps=6)
    p.page.mouse.up()
    orbited = p.js(pose)
    assert max(abs(a - b) for a, b in zip(orbited, start)) > 0.01
    p.page.keyboard.press("f")
    assert p.js(pose) == pytest.approx(start, abs=1e-6)
    p.close()


def test_a_narrow_window_keeps_the_view_usable(browser, server):  # noqa: F811
    p = Page.__new__(Page)
    p.page = browser.new_page(viewport={"width": 420, "height": 800})
    p.page.goto(server + CAPTURE, wait_until="domcontentloaded")
    p.page.wait_for_function("window.ralpmrViewer && window.ralpmrViewer.ready", timeout=90_000)
    w, h, scroll = p.page.evaluate("""[document.getElementById('stage').clientWidth,
        document.getElementById('stage').clientHeight, document.documentElement.scrollWidth]""")
    assert w >= 400 and h >= 240 and scroll <= 420
    p.page.close()


def test_the_points_kept_out_of_the_fit_are_a_structure_row_of_their_own(browser, server):  # noqa: F811
    p = Page(browser, server + "/cases/demo/captures/masked")
    rows = p.js("[...document.querySelectorAll('#structures tr')].map(tr => [tr.dataset.node, tr.innerText.trim()])")
    assert rows[-1] == ["masked_points", "Masked points (not fitted)"]  # after the pre-op structures
    p.page.locator("#structures tr[data-node='masked_points'] input[type=checkbox]").uncheck()
    assert p.js("window.ralpmrViewer.structures.find((o) => o.name === 'masked_points').visible") is False
    assert p.errors() == [], p.messages
    p.close()



def test_a_save_to_a_capture_deleted_under_the_page_says_so(browser, server, cases):  # noqa: F811
    captures = cases / "demo" / "captures"
    shutil.copytree(captures / "first", captures / "doomed", symlinks=True)
    p = Page(browser, server + "/cases/demo/captures/doomed")
    shutil.rmtree(captures / "doomed")
    p.js("(() => { const V = window.ralpmrViewer; V.pivot.position.x += 1; V.markDirty(); })()")
    p.page.locator("#btn-save").click()
    p.page.wait_for_function("document.getElementById('status').textContent.startsWith('save failed')", timeout=60_000)
    assert p.js("document.getElementById('status').textContent") == "save failed: unknown capture"
    assert [m for m in p.messages if m[0] == "pageerror"] == []  # the click's promise is handled, not left to fail
    p.close()


def test_a_save_from_a_page_someone_else_saved_under_is_refused(browser, server, cases):  # noqa: F811
    from ralpmr.pipeline.nudge import nudge_capture

    captures = cases / "demo" / "captures"
    shutil.copytree(captures / "first", captures / "shared", symlinks=True)
    p = Page(browser, server + "/cases/demo/captures/shared")
    nudge_capture(cases / "demo", "shared", translate_mm=(1.0, 0, 0), user="dr a")  # another client, meanwhile
    before = (captures / "shared" / "registration.json").read_text()
    p.js("(() => { const V = window.ralpmrViewer; V.pivot.position.x += 1; V.markDirty(); })()")
    p.page.locator("#btn-save").click()
    p.page.wait_for_function("document.getElementById('status').textContent.startsWith('save failed')", timeout=60_000)
    status = p.js("document.getElementById('status').textContent")
    assert "changed since" in status and "dr a" in status and "reload" in status
    assert (captures / "shared" / "registration.json").read_text() == before  # not added to dr a's correction
    p.close()


def test_each_distance_label_on_the_view_says_what_it_measures(browser, server, cases):  # noqa: F811
    # both bundles' labels are blue: "3.0 mm" and "14.5 mm" did not say which side was which
    measurements = json.loads((cases / "demo" / "preop" / "preop.json").read_text())["measurements"]
    side = {"nvb_left": "NVB L", "nvb_right": "NVB R"}
    expected = sorted(f"{'capsule' if m['kind'] == 'capsule' else side[m['to']]} {m['distance_mm']:.1f} mm"
                      for m in measurements)
    p = Page(browser, server + CAPTURE)
    p.frames(3)
    assert sorted(p.js("[...document.querySelectorAll('#labels .mlabel')].map((e) => e.textContent)")) == expected
    p.close()


def test_a_wheel_in_the_endoscope_view_says_where_to_zoom(browser, server):  # noqa: F811
    p = Page(browser, server + CAPTURE)  # opens through the endoscope, which does not orbit or zoom
    camera = "window.ralpmrViewer.endoCam.matrixWorld.toArray()"
    before = p.js(camera)
    box = p.page.locator("#view").bounding_box()
    p.page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    p.page.mouse.wheel(0, -300)
    p.page.wait_for_function("document.getElementById('status').textContent.includes('Overview')", timeout=10_000)
    assert p.js(camera) == before
    p.close()
