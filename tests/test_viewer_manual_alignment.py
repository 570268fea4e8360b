"""Manual alignment of a failed capture in the viewer (Debian's Chromium via Playwright, headless, against a live
``ralpmr view``; the launch and the page helper are ``tests/test_viewer_browser.py``'s).

The capture is a real failed surgical view: the seed-3 surgical phantom's pair registered to the demo case's
pre-op models ("gland deformed under an instrument"), so its scene has no structures and its pose was rejected.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

pytest.importorskip("playwright.sync_api")
from test_viewer_browser import Page, browser, drag_gizmo_x, pytestmark, server  # noqa: E402, F401  (fixtures)

from ralpmr.pipeline.nudge import SCENE_PRIOR, scene_prior_pose  # noqa: E402
from ralpmr.scene.glb import read_glb  # noqa: E402

SURGICAL = "/cases/demo/captures/surgical"


@pytest.fixture(scope="module")
def cases(viewer_cases, surgical_dir, tmp_path_factory):
    """The demo case with a capture of the surgical phantom's pair that the pipeline fails."""
    from ralpmr.pipeline.capture import run_capture

    out = tmp_path_factory.mktemp("viewer-manual") / "cases"
    shutil.copytree(viewer_cases, out, symlinks=True)
    surgical = surgical_dir / "case"
    res = run_capture(
        out / "demo",
        surgical / "intraop" / "left.png",
        surgical / "intraop" / "right.png",
        calibration_path=surgical / "calibration.json",
        capture_id="surgical",
    )
    assert res.status == "failed", res.registration.reason
    return out


def _registration(cases):
    return json.loads((cases / "demo" / "captures" / "surgical" / "registration.json").read_text())


def _structures(path) -> list[str]:
    gltf, _ = read_glb(path.read_bytes())
    preop = next(n for n in gltf["nodes"] if n.get("name") == "preop")
    return [gltf["nodes"][i]["name"] for i in preop.get("children", [])]


def test_a_failed_capture_is_aligned_by_hand_from_the_scene_prior_and_saved_as_a_correction(browser, server, cases):  # noqa: F811
    folder = cases / "demo" / "captures" / "surgical"
    before = _registration(cases)
    T_prior = scene_prior_pose(cases / "demo", "surgical")
    p = Page(browser, server + SURGICAL)
    banner = p.page.locator("#banner")
    assert "Registration failed" in banner.inner_text() and p.js("window.ralpmrViewer.preop.visible") is False
    assert p.page.locator("#btn-move").is_disabled()
    # the explicit action: the pre-op models come in at the scene prior's pose, and the page says what that is
    p.page.locator("#btn-align-manual").click()
    p.page.wait_for_function("!!window.ralpmrViewer.manual", timeout=60_000)
    assert "Manual alignment, not verified" in banner.inner_text() and "scene prior" in banner.inner_text()
    assert "manual, not verified" in p.page.locator("#info").inner_text()
    assert p.js("window.ralpmrViewer.preop.visible") is True
    rows = p.js("[...document.querySelectorAll('#structures tr')].map(tr => tr.dataset.node)")
    assert rows[0] == "prostate" and "stereo_surface" in rows and not any(r.startswith("mri_") for r in rows)
    np.testing.assert_allclose(p.js("window.ralpmrViewer.currentTransform()"), T_prior, atol=1e-4)
    # Move works as on an ok capture: drag the gizmo's x handle
    p.page.locator("#btn-move").click()
    drag_gizmo_x(p)
    T_page = np.array(p.js("window.ralpmrViewer.currentTransform()"))
    assert abs(T_page[0, 3] - T_prior[0, 3]) > 1.0
    assert "not verified" in banner.inner_text()  # moved is not saved
    p.page.locator("#btn-save").click()
    p.page.wait_for_function(
        "document.getElementById('status').textContent.startsWith('alignment saved')", timeout=60_000
    )
    reg = _registration(cases)
    entry = reg["history"][-1]
    assert [h["action"] for h in reg["history"]] == ["automatic", "nudge"]
    assert entry["source"] == "viewer" and entry["user"] and entry["time_utc"] and entry["started_from"] == SCENE_PRIOR
    np.testing.assert_allclose(reg["T_mri_to_camera"], T_page, atol=1e-3)
    np.testing.assert_allclose(np.array(entry["T_correction"]) @ T_prior, T_page, atol=1e-3)
    assert (reg["status"], reg["status_auto"], reg["reason_auto"]) == ("ok", "failed", before["reason"])
    assert (folder / "scene.glb").resolve().parent.name == "0001" and "prostate" in _structures(folder / "scene.glb")
    assert _structures(folder / "scene_auto.glb") == []  # the automatic result stays as it was
    # saved: the page says whose pose it is, and offers no undo to the rejected automatic entry
    assert "Manually aligned" in banner.inner_text() and "not verified" not in banner.inner_text()
    first = p.page.locator("#history li").nth(0)
    assert first.locator("button").count() == 0 and "not restorable" in first.inner_text()
    assert p.errors() == [], p.messages
    p.close()
    # reopened, the capture says the same
    p = Page(browser, server + SURGICAL)
    assert "Manually aligned" in p.page.locator("#banner").inner_text()
    assert p.js("window.ralpmrViewer.aligned") is True and p.js("window.ralpmrViewer.preop.visible") is True
    p.close()
