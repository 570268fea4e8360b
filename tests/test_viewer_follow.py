"""Following a case's new captures: the ``latest`` API (answers, waits, ends its wait as the server
stops), ``/cases/<case>/live``, and the page that opens each new capture as it is written — but not
over an unsaved alignment (Debian's Chromium via Playwright against a live ``ralpmr view``)."""

from __future__ import annotations

import json
import os
import shutil
import threading
import time

import pytest
from test_viewer_app import client, pytestmark  # noqa: F401  (the web libraries' skip)

from ralpmr.viewer.app import create_app


def _add_capture(case, source: str, capture_id: str, second: int, **registration) -> None:
    """A copy of capture *source* renamed into ``captures/`` whole, as the pipeline writes one, its
    automatic registration dated 2099-…:*second*, so it is the newest (and updated with *registration*)."""
    captures = case / "captures"
    tmp = captures / f".tmp-{capture_id}"
    shutil.copytree(captures / source, tmp, symlinks=True)
    reg = json.loads((tmp / "registration.json").read_text())
    reg["history"][0]["time_utc"] = f"2099-12-31T00:00:{second:02d}+00:00"
    reg.update(registration)
    (tmp / "registration.json").unlink()  # a link into the revision: write a file of its own
    (tmp / "registration.json").write_text(json.dumps(reg))
    os.rename(tmp, captures / capture_id)


@pytest.fixture
def cases(viewer_cases, tmp_path):
    out = tmp_path / "cases"
    shutil.copytree(viewer_cases, out, symlinks=True)
    return out


def test_latest_names_the_newest_capture_and_waits_for_the_next(cases):
    app = create_app(cases)
    http = client(app)
    assert http.get("/api/cases/demo/latest").json()["id"] == "first"
    _add_capture(cases / "demo", "first", "second", 1)
    newest = http.get("/api/cases/demo/latest?after=first&wait=5").json()
    assert newest == {"id": "second", "status": "ok", "time_utc": "2099-12-31T00:00:01+00:00"}  # at once: newer
    later = threading.Timer(0.4, _add_capture, (cases / "demo", "first", "third", 2))
    later.start()
    t = time.monotonic()
    assert http.get("/api/cases/demo/latest?after=second&wait=10").json()["id"] == "third"
    assert time.monotonic() - t < 8  # it came when the capture did, not at the end of the wait
    # nothing new: the wait ends with the capture the page has
    assert http.get("/api/cases/demo/latest?after=third&wait=0.3").json()["id"] == "third"
    # a capture still being written (a hidden folder) is not one
    shutil.copytree(cases / "demo" / "captures" / "first", cases / "demo" / "captures" / ".tmp-fourth", symlinks=True)
    assert http.get("/api/cases/demo/latest?after=third&wait=0.3").json()["id"] == "third"


def test_a_rerun_of_an_older_capture_is_not_a_newer_view_but_a_rerun_of_the_newest_is(cases):
    # `ralpmr reprocess` writes <id>.re-<timestamp> for every capture, each registered now: ranked by
    # its own time, the live page jumped to each old view in turn and stayed on the last one re-run
    case = cases / "demo"
    http = client(create_app(cases))
    _add_capture(case, "first", "second", 1)
    _add_capture(case, "first", "first.re-20991231T000005.000Z", 5)
    assert http.get("/api/cases/demo/latest").json()["id"] == "second"
    threading.Timer(0.3, _add_capture, (case, "first", "first.re-20991231T000006.000Z", 6)).start()
    t = time.monotonic()
    assert http.get("/api/cases/demo/latest?after=second&wait=1.5").json()["id"] == "second"
    assert time.monotonic() - t > 1.2  # the old view's re-run did not end the wait
    threading.Timer(0.3, _add_capture, (case, "first", "second.re-20991231T000007.000Z", 7)).start()
    assert http.get("/api/cases/demo/latest?after=second&wait=10").json()["id"] == "second.re-20991231T000007.000Z"
    # a re-run whose source capture is gone: when its pair was taken is unknown, so not above a known one
    shutil.rmtree(case / "captures" / "first")
    assert http.get("/api/cases/demo/latest").json()["id"] == "second.re-20991231T000007.000Z"


def test_latest_refuses_an_unknown_case_and_a_bad_wait(cases):
    http = client(create_app(cases))
    assert http.get("/api/cases/nope/latest").status_code == 404
    r = http.get("/api/cases/demo/latest?wait=soon")
    assert r.status_code == 400 and "wait" in r.json()["error"]


def test_a_stopping_server_ends_the_waits_at_once(cases):
    app = create_app(cases)
    http = client(app)
    threading.Timer(0.3, app.state.stopping.set).start()
    t = time.monotonic()
    assert http.get("/api/cases/demo/latest?after=first&wait=20").json()["id"] == "first"
    assert time.monotonic() - t < 10


def test_live_opens_the_newest_capture_following_or_the_case_while_it_has_none(cases):
    http = client(create_app(cases), follow_redirects=False)
    r = http.get("/cases/demo/live")
    assert r.status_code == 307 and r.headers["location"] == "/cases/demo/captures/first?follow=1"
    r = http.get("/cases/demo/live?xr=emulate&view=overview")  # the page's other settings go with it
    assert r.headers["location"] == "/cases/demo/captures/first?xr=emulate&view=overview&follow=1"
    shutil.rmtree(cases / "demo" / "captures")
    assert http.get("/cases/demo/live").headers["location"] == "/cases/demo?follow=1"


playwright = pytest.importorskip("playwright.sync_api")
from test_viewer_browser import Page, browser, running_view  # noqa: E402, F401  (fixtures)


@pytest.fixture
def server(cases):
    with running_view(cases) as url:
        yield url


def test_the_live_page_opens_each_new_capture_in_place_but_not_over_an_unsaved_alignment(browser, server, cases):  # noqa: F811
    p = Page(browser, server + "/cases/demo/live")
    assert p.page.url.endswith("/cases/demo/captures/first?follow=1")
    assert "live" in p.page.locator("#follow").inner_text()
    p.js("window.sameDocument = true; window.ralpmrViewer.firstScene = window.ralpmrViewer.gltf.scene")
    _add_capture(cases / "demo", "first", "second", 1)
    p.page.wait_for_function("(window.ralpmrViewer.followed || {}).id === 'second'", timeout=90_000)
    # in place: the same document (a VR session would go on), the new capture's scene, URL and panel
    assert p.js("window.sameDocument") is True
    assert p.page.url.endswith("/cases/demo/captures/second?follow=1")
    assert p.js("window.ralpmrViewer.gltf.scene !== window.ralpmrViewer.firstScene")
    assert p.js("window.ralpmrViewer.firstScene.parent") is None
    assert "second" in p.page.locator("#crumbs").inner_text()
    assert p.page.locator("#overlay-img").get_attribute("src").endswith("/captures/second/overlay.png")
    # the case's distances moved to the new scene's models, each once
    assert p.js("window.ralpmrViewer.measurements.every((m) => m.group.parent === window.ralpmrViewer.preop)")
    assert p.js("window.ralpmrViewer.structures.length") == p.js(
        "document.querySelectorAll('#structures tbody tr').length")
    # a failed registration after it: its banner, nothing drawn at its pose; then a good one again
    _add_capture(cases / "demo", "first", "failed", 2, status="failed", reason="prostate not visible")
    p.page.wait_for_function("(window.ralpmrViewer.followed || {}).id === 'failed'", timeout=90_000)
    assert p.page.locator("#banner").is_visible() and "prostate not visible" in p.page.locator("#banner").inner_text()
    assert p.js("window.ralpmrViewer.preop.visible") is False and p.page.locator("#btn-move").is_disabled()
    assert p.page.locator("#btn-align-manual").is_visible()  # as on its own page: the surgeon may align it by eye
    _add_capture(cases / "demo", "first", "good", 3)
    p.page.wait_for_function("(window.ralpmrViewer.followed || {}).id === 'good'", timeout=90_000)
    assert not p.page.locator("#banner").is_visible() and p.page.locator("#btn-move").is_enabled()
    assert not p.page.locator("#btn-align-manual").is_visible()
    assert p.js("window.ralpmrViewer.preop.visible && window.ralpmrViewer.measurements.every((m) => m.group.visible)")
    # an alignment in progress is not dropped for a new capture: the page says one is there
    p.js("window.ralpmrViewer.markDirty()")
    _add_capture(cases / "demo", "first", "third", 4)
    p.page.wait_for_function("document.querySelector('#follow').innerText.includes('third')", timeout=90_000)
    assert "saved or discarded" in p.page.locator("#follow").inner_text()
    time.sleep(1.0)
    assert p.js("window.ralpmrViewer.followed.id") == "good"
    p.page.locator("#btn-discard").click()  # done with it: the new capture opens
    p.page.wait_for_function("(window.ralpmrViewer.followed || {}).id === 'third'", timeout=90_000)
    assert p.js("window.sameDocument") is True and p.page.url.endswith("/captures/third?follow=1")
    assert p.errors() == [], p.messages
    p.close()


def test_a_vr_session_goes_on_as_the_live_page_opens_a_new_capture_but_waits_while_the_models_are_held(
    browser, server, cases  # noqa: F811
):
    p = Page(browser, server + "/cases/demo/live?xr=emulate&view=overview")
    p.page.wait_for_function("!document.getElementById('btn-vr').disabled", timeout=30_000)
    p.page.locator("#btn-vr").click()
    p.page.wait_for_function("window.ralpmrViewer.xr.session !== null", timeout=30_000)
    squeeze = "(v) => window.ralpmrViewer.xr.device.controllers.right.updateButtonValue('squeeze', v)"
    p.js("window.ralpmrViewer.xr.device.controllers.right.position.set(0.1, 1.2, -0.3)")
    p.frames(4)
    p.js(squeeze, 1.0)
    p.frames(4)
    assert p.js("window.ralpmrViewer.xrState.grabbedBy") >= 0
    _add_capture(cases / "demo", "first", "second", 1)
    p.page.wait_for_function("document.querySelector('#follow').innerText.includes('second')", timeout=90_000)
    assert "let go" in p.page.locator("#follow").inner_text() and p.js("window.ralpmrViewer.followed") is None
    p.js(squeeze, 0.0)  # let go: the squeeze left an unsaved move, so it waits for a save or discard
    p.frames(4)
    p.js("window.ralpmrViewer.xr.device.controllers.right.updateButtonValue('a-button', 1.0)")  # A: save
    p.page.wait_for_function("(window.ralpmrViewer.followed || {}).id === 'second'", timeout=90_000)
    assert p.js("window.ralpmrViewer.xr.session !== null")  # still in VR, the new capture's scene
    assert p.js("window.ralpmrViewer.pivot.parent === window.ralpmrViewer.preopParent")
    assert p.errors() == [], p.messages
    p.close()
