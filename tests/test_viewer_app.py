"""The viewer's app: read-only API, allowed files only, bad names, the token gate, TLS, alignment saves."""

from __future__ import annotations

import json
import os
import shutil
import signal
import ssl
import subprocess
import sys
import threading
import urllib.error
import urllib.request
import warnings

import numpy as np
import pytest

from ralpmr.scene.glb import read_glb
from ralpmr.transforms import make_transform, rotation_from_euler_deg
from ralpmr.viewer.app import create_app, static_dir, vendor_dir
from ralpmr.viewer.security import ensure_self_signed_certificate, is_loopback

pytestmark = pytest.mark.skipif(not (vendor_dir() / "three" / "build" / "three.module.js").is_file(),
                                reason="viewer web libraries not installed (scripts/install.sh)")

#: the page's own ES modules (viewer.js and the pieces it imports, served as they are, no bundler)
PAGE_MODULES = [f"/static/{p.name}" for p in sorted(static_dir().glob("*.js"))]
PAGE_ASSETS = ["/", *PAGE_MODULES, "/static/viewer.css", "/vendor/three/build/three.module.js",
               "/vendor/three/build/three.core.js", "/vendor/three/examples/jsm/loaders/GLTFLoader.js",
               "/vendor/three/examples/jsm/utils/BufferGeometryUtils.js",
               "/vendor/three/examples/jsm/utils/SkeletonUtils.js",
               "/vendor/three/examples/jsm/controls/OrbitControls.js",
               "/vendor/three/examples/jsm/controls/TransformControls.js"]


def client(app, host="127.0.0.1", **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # starlette's note about httpx vs httpx2
        from starlette.testclient import TestClient

        return TestClient(app, client=(host, 50000), **kw)


@pytest.fixture(scope="module")
def cases(viewer_cases, tmp_path_factory):
    """A writable copy: the save tests add history entries."""
    out = tmp_path_factory.mktemp("viewer-app") / "cases"
    shutil.copytree(viewer_cases, out, symlinks=True)  # a capture's current revision is a link
    return out


@pytest.fixture(scope="module")
def local(cases):
    return client(create_app(cases))


def test_lists_cases_captures_and_their_json(local, cases):
    listed = local.get("/api/cases").json()
    assert [c["id"] for c in listed] == ["demo"] and listed[0]["captures"] == ["first"] and listed[0]["has_preop"]
    assert listed[0]["capture_status"] == {"first": "ok"}
    case = local.get("/api/cases/demo").json()
    assert case["preop"] == json.loads((cases / "demo" / "preop" / "preop.json").read_text())
    assert {m["name"] for m in case["preop"]["measurements"]} == {
        "tumor_1 → capsule", "tumor_1 → nvb_left", "tumor_1 → nvb_right"}
    assert case["captures"][0]["id"] == "first" and case["captures"][0]["status"] == "ok"
    cap = local.get("/api/cases/demo/captures/first").json()
    assert cap["registration"] == json.loads((cases / "demo" / "captures" / "first" / "registration.json").read_text())
    assert {"scene.glb", "overlay.png"} <= set(cap["files"])


def test_a_capture_whose_current_link_is_broken_is_listed_as_damaged(local, cases):
    # before: left out of /api/cases and the case's list, and its page said "unknown capture"
    captures = cases / "demo" / "captures"
    shutil.copytree(captures / "first", captures / "moved", symlinks=True)
    os.rename(captures / "moved" / "revisions" / "0000", captures / "moved" / "revisions" / "0007")
    try:
        listed = local.get("/api/cases").json()[0]
        assert listed["captures"] == ["moved", "first"] and listed["capture_status"]["moved"] == "damaged"
        why = "capture 'moved': its current revision revisions/0000 is missing (revisions on disk: 0007)"
        assert listed["damaged"]["moved"].startswith(why)
        entry = local.get("/api/cases/demo").json()["captures"][0]
        assert entry["id"] == "moved" and entry["status"] == "damaged" and entry["reason"].startswith(why)
        r = local.get("/api/cases/demo/captures/moved")
        assert r.status_code == 409 and r.json()["error"].startswith(why) and str(cases) not in r.json()["error"]
        assert local.get("/api/cases/demo/latest").json()["id"] == "first"  # the live page never opens it
    finally:
        shutil.rmtree(captures / "moved")  # the module's other tests list the captures


def test_serves_scenes_and_the_mr_volume_as_on_disk(local, cases):
    r = local.get("/api/cases/demo/captures/first/scene.glb")
    assert r.status_code == 200 and r.headers["content-type"] == "model/gltf-binary"
    assert r.content == (cases / "demo" / "captures" / "first" / "scene.glb").read_bytes()
    assert local.get("/api/cases/demo/preop/scene.glb").content == (cases / "demo" / "preop" / "scene.glb").read_bytes()
    geo = local.get("/api/cases/demo").json()["preop"]["mri_volume"]
    vol = local.get(f"/api/cases/demo/preop/{geo['file']}").content
    assert len(vol) == int(np.prod(geo["size_xyz"]))


def test_every_case_and_capture_has_its_page(local):
    for path in ("/", "/cases/demo", "/cases/demo/captures/first"):
        r = local.get(path)
        assert r.status_code == 200 and '<script type="importmap">' in r.text and "/static/viewer.js" in r.text


def test_page_and_its_assets_fit_in_3_mb_and_come_from_this_server(local):
    sizes = {}
    for path in PAGE_ASSETS:
        r = local.get(path, headers={"Accept-Encoding": "identity"})
        assert r.status_code == 200, path
        sizes[path] = len(r.content)
    assert sum(sizes.values()) <= 3_000_000, sizes
    html = local.get("/").text
    assert "http://" not in html and "https://" not in html  # nothing from the internet


def test_the_page_preloads_every_module_of_its_own_and_each_stays_under_500_lines(local):
    html = local.get("/").text
    assert len(PAGE_MODULES) >= 8
    for path in PAGE_MODULES:
        assert f'<link rel="modulepreload" href="{path}">' in html, path  # fetched at once, not one import at a time
        assert len((static_dir() / path.rsplit("/", 1)[-1]).read_text().splitlines()) <= 500, path


def test_libraries_are_gzipped_but_overlays_and_scenes_go_as_they_are(local):
    # A PNG does not shrink and a scene little: compressing them would only delay the overlay after a save.
    r = local.get("/vendor/three/build/three.core.js", headers={"Accept-Encoding": "gzip"})
    assert r.status_code == 200 and r.headers.get("content-encoding") == "gzip"
    for path in ("/api/cases/demo/captures/first/overlay.png", "/api/cases/demo/captures/first/scene.glb"):
        r = local.get(path, headers={"Accept-Encoding": "gzip"})
        assert r.status_code == 200 and "content-encoding" not in r.headers, path


@pytest.mark.parametrize("path", [
    "/api/cases/..", "/api/cases/%2e%2e", "/api/cases/demo%2F..", "/api/cases/nope", "/api/cases/.hidden",
    "/api/cases/demo/captures/nope", "/api/cases/demo/captures/..%2Ffirst", "/api/cases/demo/captures/first/left.png",
    "/api/cases/demo/captures/first/registration.json%2F..", "/api/cases/demo/preop/models/prostate.ply",
    "/api/cases/demo/preop/../mri/rtstruct.dcm", "/api/cases/demo/preop/preop.json", "/api/nothing",
    "/api/cases/demo/captures/first/..%2F..%2Fmri%2Frtstruct.dcm",
])
def test_bad_or_unknown_names_are_404(local, path):
    r = local.get(path)
    assert r.status_code == 404, (path, r.status_code, r.text[:80])


def test_no_patient_identifiers_in_what_the_page_loads(local, cases):
    import pydicom

    ds = pydicom.dcmread(cases / "demo" / "mri" / "rtstruct.dcm", stop_before_pixels=True)
    marks = [str(ds.PatientName).encode(), str(ds.PatientID).encode()]
    geo = local.get("/api/cases/demo").json()["preop"]["mri_volume"]
    for path in ("/api/cases", "/api/cases/demo", "/api/cases/demo/captures/first", "/api/cases/demo/preop/scene.glb",
                 "/api/cases/demo/captures/first/scene.glb", f"/api/cases/demo/preop/{geo['file']}"):
        body = local.get(path).content
        assert not any(m in body for m in marks), path


def test_off_loopback_needs_the_token(cases):
    app = create_app(cases, token="s3cret", secure_cookie=False)
    remote = client(app, host="10.0.0.7")
    for path in ("/", "/api/cases", "/api/cases/demo/captures/first/scene.glb", "/static/viewer.js"):
        r = remote.get(path)
        assert r.status_code == 401 and b"demo" not in r.content, path
    assert remote.get("/api/cases", headers={"Authorization": "Bearer wrong"}).status_code == 401
    assert remote.get("/api/cases?token=wrong").status_code == 401
    first = remote.get("/?token=s3cret")
    assert first.status_code == 200 and "HttpOnly" in first.headers["set-cookie"]
    assert remote.get("/api/cases").status_code == 200  # the cookie from the first visit
    assert client(app, host="10.0.0.7").get("/api/cases", headers={"Authorization": "Bearer s3cret"}).status_code == 200
    # without a token configured, nobody but loopback gets in
    assert client(create_app(cases), host="192.168.1.20").get("/api/cases?token=").status_code == 401
    assert client(create_app(cases), host="::1").get("/api/cases").status_code == 200


def test_loopback_detection():
    assert is_loopback("127.0.0.1") and is_loopback("127.8.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("10.0.0.1") and not is_loopback("0.0.0.0") and not is_loopback(None)
    assert not is_loopback("testclient")


def test_self_signed_certificate_is_made_once_and_reused(tmp_path):
    cert, key = ensure_self_signed_certificate(tmp_path / "tls", "10.1.2.3")
    first = cert.read_bytes()
    assert b"BEGIN CERTIFICATE" in first and (key.stat().st_mode & 0o077) == 0
    assert ensure_self_signed_certificate(tmp_path / "tls", "10.1.2.3")[0].read_bytes() == first
    assert ensure_self_signed_certificate(tmp_path / "tls", "10.9.9.9")[0].read_bytes() != first  # new host, new cert


# ------------------------------------------------------------------------------------------ alignment


def _reg(cases):
    return json.loads((cases / "demo" / "captures" / "first" / "registration.json").read_text())


@pytest.mark.parametrize("body", [
    b"not json", b"[1, 2]", b"{}", b'{"T_correction": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}',
    json.dumps({"T_correction": np.diag([2.0, 2, 2, 1]).tolist()}).encode(),  # scale
    json.dumps({"T_correction": np.diag([-1.0, 1, 1, 1]).tolist()}).encode(),  # mirror
    json.dumps({"T_correction": make_transform(np.eye(3), np.array([500.0, 0, 0])).tolist()}).encode(),
    b'{"T_correction": [[1, 0, 0, NaN], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}',
    b'{"T_correction": [[true, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}',
    json.dumps({"T_correction": np.eye(4).tolist(), "extra": 1}).encode(),
    json.dumps({"T_correction": np.eye(4).tolist(), "user": "../../etc"}).encode(),
    json.dumps({"T_correction": np.eye(4).tolist(), "base_entry": -1}).encode(),
    json.dumps({"T_correction": np.eye(4).tolist(), "base_entry": "0"}).encode(),
    json.dumps({"T_correction": np.eye(4).tolist(), "base_entry": True}).encode(),
    json.dumps({"T_correction": np.eye(4).tolist(), "from_prior": "yes"}).encode(),
    json.dumps({"T_correction": np.eye(4).tolist(), "from_prior": 1}).encode(),
])
def test_malformed_alignment_is_400_and_writes_nothing(local, cases, body):
    folder = cases / "demo" / "captures" / "first"
    before = {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()}
    r = local.post("/api/cases/demo/captures/first/alignment", content=body)
    assert r.status_code == 400 and r.json()["error"]
    assert {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()} == before


def test_prior_is_the_scene_prior_pose_of_the_pipeline_and_409_without_tissue(local, cases):
    from ralpmr.io.digest import file_sha256
    from ralpmr.io.ply import write_ply
    from ralpmr.pipeline.nudge import scene_prior_pose
    from ralpmr.transforms import R_LPS_TO_CAMERA_PRIOR

    r = local.get("/api/cases/demo/captures/first/prior")
    assert r.status_code == 200, r.text
    assert r.json()["started_from"] == "scene prior"
    np.testing.assert_allclose(r.json()["T_mri_to_camera"], scene_prior_pose(cases / "demo", "first"))
    np.testing.assert_allclose(np.array(r.json()["T_mri_to_camera"])[:3, :3], R_LPS_TO_CAMERA_PRIOR)
    assert local.get("/api/cases/demo/captures/nothing/prior").status_code == 404
    shutil.copytree(cases / "demo" / "captures" / "first", cases / "demo" / "captures" / "bare", symlinks=True)
    points = cases / "demo" / "captures" / "bare" / "points.ply"
    points.unlink()
    write_ply(points, np.array([[0.0, 0.0, 50.0]]))
    reg = (cases / "demo" / "captures" / "bare" / "registration.json").resolve()  # as a capture records its points
    reg.write_text(json.dumps({**json.loads(reg.read_text()), "points_sha256": file_sha256(points)}))
    r = local.get("/api/cases/demo/captures/bare/prior")
    assert r.status_code == 409 and "nothing to place the scene prior on" in r.json()["error"]
    assert str(cases) not in r.json()["error"] and r.json()["error"].startswith("demo/captures/bare/")
    shutil.rmtree(cases / "demo" / "captures" / "bare")  # the module's other tests list the captures


def test_save_records_a_history_entry_and_re_renders(local, cases):
    before = _reg(cases)
    T0 = np.array(before["T_mri_to_camera"])
    T_corr = make_transform(rotation_from_euler_deg(0, 0, 2.0), np.array([1.5, -0.5, 0.25]))
    r = local.post("/api/cases/demo/captures/first/alignment", json={"T_correction": T_corr.tolist(), "user": "dr a"})
    assert r.status_code == 200, r.text
    reg = _reg(cases)
    assert len(reg["history"]) == len(before.get("history") or []) + 1
    np.testing.assert_allclose(reg["T_mri_to_camera"], T_corr @ T0, atol=1e-6)
    np.testing.assert_allclose(reg["history"][-1]["T_mri_to_camera"], T_corr @ T0, atol=1e-6)
    assert reg["history"][-1]["user"] == "dr a"
    gltf, _ = read_glb((cases / "demo" / "captures" / "first" / "scene.glb").read_bytes())
    preop = next(n for n in gltf["nodes"] if n.get("name") == "preop")
    np.testing.assert_allclose(np.array(preop["matrix"]).reshape(4, 4).T, T_corr @ T0, atol=1e-5)
    assert any(n.get("name") == "endoscope" for n in gltf["nodes"])
    assert (cases / "demo" / "captures" / "first" / "scene_auto.glb").is_file()  # nothing overwritten


def test_two_saves_at_once_both_land_in_order(local, cases):
    n0 = len(_reg(cases)["history"])
    T_a = make_transform(np.eye(3), np.array([1.0, 0, 0]))
    T_b = make_transform(rotation_from_euler_deg(1.0, 0, 0), np.zeros(3))
    codes = []

    def post(T):
        r = local.post("/api/cases/demo/captures/first/alignment", json={"T_correction": T.tolist()})
        codes.append(r.status_code)

    threads = [threading.Thread(target=post, args=(T,)) for T in (T_a, T_b)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert codes == [200, 200]
    h = _reg(cases)["history"]
    assert len(h) == n0 + 2
    # each entry is its correction applied to the one before: neither save was lost
    prev, last, start = (np.array(h[i]["T_mri_to_camera"]) for i in (-2, -1, -3))
    assert any(np.allclose(prev, Ta @ start, atol=1e-6) and np.allclose(last, Tb @ prev, atol=1e-6)
               for Ta, Tb in ((T_a, T_b), (T_b, T_a)))


def test_undo_to_an_earlier_entry_is_a_new_entry(local, cases):
    h = _reg(cases)["history"]
    r = local.post("/api/cases/demo/captures/first/revert", json={"to_entry": 0})
    assert r.status_code == 200, r.text
    reg = _reg(cases)
    assert len(reg["history"]) == len(h) + 1
    np.testing.assert_allclose(reg["T_mri_to_camera"], h[0]["T_mri_to_camera"], atol=1e-6)
    assert local.post("/api/cases/demo/captures/first/revert", json={"to_entry": 999}).status_code == 400
    assert local.post("/api/cases/demo/captures/first/revert", json={"to_entry": -1}).status_code == 400
    assert local.post("/api/cases/demo/captures/nope/revert", json={"to_entry": 0}).status_code == 404


# ------------------------------------------------------------------------------------------ the command


def _start(args, env=None):
    proc = subprocess.Popen([sys.executable, "-m", "ralpmr", "view", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True, env=env)
    return proc


def _stop(proc):
    import contextlib

    with contextlib.suppress(ProcessLookupError):  # already gone
        os.killpg(proc.pid, signal.SIGTERM)
    proc.wait(timeout=20)


def test_view_off_loopback_needs_tls(cases):
    r = subprocess.run([sys.executable, "-m", "ralpmr", "view", "--cases", str(cases), "--host", "0.0.0.0"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--tls" in r.stderr and "Traceback" not in r.stderr
    r = subprocess.run([sys.executable, "-m", "ralpmr", "view", "--cases", str(cases / "missing")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and r.stderr.count("\n") == 1 and "missing" in r.stderr


def _own_address() -> str | None:
    """This machine's non-loopback IPv4 address (no packet is sent), or None."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.connect(("10.255.255.255", 1))
            ip = s.getsockname()[0]
        except OSError:
            return None
    return None if is_loopback(ip) else ip


def test_view_on_the_network_needs_tls_and_the_printed_token(cases, tmp_path):
    host = _own_address()
    if host is None:
        pytest.skip("no non-loopback address on this machine")
    env = {**os.environ, "XDG_CONFIG_HOME": str(tmp_path / "config")}
    proc = _start(["--cases", str(cases), "--host", host, "--port", "0", "--tls"], env=env)
    try:
        line = proc.stdout.readline().strip()
        assert line.startswith(f"ralpmr view: https://{host}:") and "/?token=" in line, line
        url = line.split(" ", 2)[-1]
        base, token = url.split("?token=")
        ctx = ssl.create_default_context(cafile=str(tmp_path / "config" / "ralpmr" / "viewer-tls" / "cert.pem"))
        with pytest.raises(urllib.error.HTTPError) as denied:  # from this address, not loopback: token needed
            urllib.request.urlopen(base + "api/cases", context=ctx, timeout=30)
        assert denied.value.code == 401
        denied.value.close()
        with urllib.request.urlopen(url, context=ctx, timeout=30) as r:
            cookie = r.headers["set-cookie"]
            assert r.status == 200 and "HttpOnly" in cookie and "Secure" in cookie
        req = urllib.request.Request(base + "api/cases", headers={"Cookie": cookie.split(";")[0]})
        with urllib.request.urlopen(req, context=ctx, timeout=30) as r:
            assert json.loads(r.read())[0]["id"] == "demo"
    finally:
        _stop(proc)
    assert token and (tmp_path / "config" / "ralpmr" / "viewer-tls" / "key.pem").is_file()


def test_artifact_links_open_the_case_and_capture_pages(local, cases, monkeypatch):
    from urllib.parse import urlparse

    from ralpmr_flows._artifacts import live_url, viewer_url

    monkeypatch.setenv("RALPMR_VIEWER_URL", "http://127.0.0.1:4280/")
    assert viewer_url(cases / "demo") == "http://127.0.0.1:4280/cases/demo"
    assert viewer_url(str(cases / "demo"), "first") == "http://127.0.0.1:4280/cases/demo/captures/first"
    assert live_url(cases / "demo") == "http://127.0.0.1:4280/cases/demo/live"
    for url in (viewer_url(cases / "demo"), viewer_url(cases / "demo", "first"), live_url(cases / "demo")):
        assert local.get(urlparse(url).path).status_code == 200  # the live page: after its redirect


def test_artifact_scene_links_download_the_scenes_over_http(local, cases, monkeypatch):
    # the artifacts linked scene.glb as file:///…: the Prefect UI renders that as an empty href
    from urllib.parse import urlparse

    from ralpmr_flows._artifacts import scene_url

    monkeypatch.setenv("RALPMR_VIEWER_URL", "http://127.0.0.1:4280/")
    assert scene_url(cases / "demo") == "http://127.0.0.1:4280/api/cases/demo/preop/scene.glb"
    capture = scene_url(str(cases / "demo"), "first")
    assert capture == "http://127.0.0.1:4280/api/cases/demo/captures/first/scene.glb"
    for url, on_disk in ((scene_url(cases / "demo"), cases / "demo" / "preop" / "scene.glb"),
                         (capture, cases / "demo" / "captures" / "first" / "scene.glb")):
        r = local.get(urlparse(url).path)
        assert r.status_code == 200 and r.content == on_disk.read_bytes()


def test_viewer_runs_beside_another_server(cases, monkeypatch):
    from ralpmr.viewer.app import start_viewer_thread

    monkeypatch.delenv("RALPMR_VIEWER_URL", raising=False)
    url, stop = start_viewer_thread(cases, port=0)
    try:
        assert os.environ["RALPMR_VIEWER_URL"] == url
        with urllib.request.urlopen(url + "/api/cases", timeout=30) as r:
            assert json.loads(r.read())[0]["id"] == "demo"
    finally:
        stop()


def test_a_save_that_fails_says_why_without_the_servers_paths(local, cases):
    # a 409 quoted the server's absolute path of the capture (e.g. /srv/or/cases/demo/captures/…)
    captures = cases / "demo" / "captures"
    shutil.copytree(captures / "first", captures / "broken", symlinks=True)
    (captures / "broken" / "registration.json").resolve().write_text("{")
    r = local.post("/api/cases/demo/captures/broken/alignment", json={"T_correction": np.eye(4).tolist()})
    assert r.status_code == 409
    error = r.json()["error"]
    assert error.startswith("demo/captures/broken/") and "not readable JSON" in error
    assert str(cases) not in error and str(cases.resolve()) not in error
    shutil.rmtree(captures / "broken")


def test_a_change_from_a_stale_page_is_409_and_writes_nothing(local, cases):
    # Two pages open on one capture: the second one's correction was made from the entry before the
    # first one's save and used to be applied on top of it, the two silently added up.
    url = "/api/cases/demo/captures/first"
    n = len(_reg(cases)["history"])
    T_corr = make_transform(np.eye(3), np.array([1.0, 0, 0])).tolist()
    assert local.post(url + "/alignment", json={"T_correction": T_corr, "base_entry": n - 1}).status_code == 200
    before = _reg(cases)
    for path, body in (("/alignment", {"T_correction": T_corr}), ("/revert", {"to_entry": 0})):
        r = local.post(url + path, json={**body, "base_entry": n - 1, "user": "dr b"})
        assert r.status_code == 409, r.text
        error = r.json()["error"]
        assert error.startswith("demo/captures/first/") and "changed since" in error
        assert f"entry {n} (nudge" in error and f"made from entry {n - 1}" in error and "reload" in error
        assert _reg(cases) == before
    assert local.post(url + "/revert", json={"to_entry": 0, "base_entry": n}).status_code == 200



def test_view_help_names_the_pages_the_url_switches_and_the_keys(capsys):
    from ralpmr.cli.main import main

    with pytest.raises(SystemExit):
        main(["view", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "/cases/CASE/captures/CAPTURE" in out and "?xr=emulate" in out and "?view=overview" in out
    assert "F or Home" in out and "W move" in out
    # ... and the page reads those switches
    page = {p.name: p.read_text() for p in static_dir().glob("*.js")}
    assert "params.get('xr') === 'emulate'" in page["xr.js"]
    assert "params.get('view') !== 'overview'" in page["viewer.js"]
