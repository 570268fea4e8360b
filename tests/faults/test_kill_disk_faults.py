"""Fault catalogue — concurrency, kills at chosen points, a full disk.

A kill is a real SIGKILL of a real ``ralpmr`` process at the *n*-th call of a chosen
system call (every atomic write ends in ``os.replace`` / ``os.rename``); a full disk is a
real tmpfs filled up.  Afterwards the capture or pre-op is its old self or its new self,
never a mix, and a retry works.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading

import pytest

from ralpmr.pipeline.capture import run_capture
from ralpmr.errors import CaseError

from .conftest import CliResult, _child_env, assert_fault, assert_unchanged, cli, cli_killed_at, fill_disk, snapshot

NUDGE = ("--translate-mm", "1", "0", "0")


def _visible(folder):
    """Bytes of what a reader of the capture sees (through the links)."""
    names = ("registration.json", "scene.glb", "overlay.png", "report.md", "error_histogram.png",
             "scene_auto.glb", "overlay_auto.png")
    return {n: (folder / n).read_bytes() for n in names if (folder / n).exists()}


def _history(folder):
    return json.loads((folder / "registration.json").read_text())["history"]


def _assert_consistent(folder, before_visible):
    """The capture is its old self or its old self plus exactly one nudge; the automatic result is kept."""
    current = folder / "current"
    rev = folder / os.readlink(current)
    assert {"registration.json", "scene.glb", "overlay.png"} <= {p.name for p in rev.iterdir()}
    now = _visible(folder)
    assert now["scene_auto.glb"] == before_visible["scene_auto.glb"]
    assert now["overlay_auto.png"] == before_visible["overlay_auto.png"]
    hist = _history(folder)
    if len(hist) == 1:
        assert now == before_visible
        return "old"
    assert [h["action"] for h in hist] == ["automatic", "nudge"]
    assert now["scene.glb"] != before_visible["scene.glb"] and now["overlay.png"] != before_visible["overlay.png"]
    return "new"


# a kill at the first file of the new revision, while its files are made durable, at the revision
# folder's rename, at the swap of the `current` link and just after it (the fsync of the capture
# folder that follows the swap)
NUDGE_KILL_POINTS = [("ralpmr.pipeline.record._write_file", 1), ("ralpmr.pipeline.record._fsync_file", 2),
                     ("os.rename", 1), ("ralpmr.pipeline.record._relink", 1), ("os.replace", 1),
                     ("ralpmr.pipeline.record._fsync_dir", 2)]


@pytest.mark.parametrize("call,nth", NUDGE_KILL_POINTS, ids=[f"{c}-{n}" for c, n in NUDGE_KILL_POINTS])
def test_kill_nudge_at_a_chosen_point(call, nth, fault_case):  # issue #16 row 3
    folder = fault_case / "captures" / "auto"
    before = _visible(folder)
    r = cli_killed_at(call, nth, "nudge", fault_case, "auto", *NUDGE)
    assert r.rc == -9, f"the kill point was not reached (rc {r.rc}): {r.err}"
    assert "Traceback" not in r.err
    state = _assert_consistent(folder, before)
    assert state == ("new" if call.endswith("_fsync_dir") else "old")
    # the retry works and leaves no half-built revision behind
    again = cli("nudge", fault_case, "auto", *NUDGE)
    assert again.rc == 0, again.err
    assert [h["action"] for h in _history(folder)] == ["automatic"] + ["nudge"] * (2 if state == "new" else 1)
    revisions = sorted(p.name for p in (folder / "revisions").iterdir())
    assert revisions == [f"{k:04d}" for k in range(len(revisions))] and os.readlink(folder / "current").endswith(revisions[-1])
    assert not [p for p in folder.iterdir() if ".link-" in p.name]


# a kill at the first file (scene.glb), after the surgeon's files while the rest is written, while
# the files are made durable, and at the capture folder's rename
CAPTURE_KILL_POINTS = [("ralpmr.pipeline.record._write_file", 1), ("ralpmr.pipeline.record._write_file", 4),
                       ("ralpmr.pipeline.record._fsync_file", 5), ("os.rename", 1)]


@pytest.mark.parametrize("call,nth", CAPTURE_KILL_POINTS, ids=[f"{c}-{n}" for c, n in CAPTURE_KILL_POINTS])
def test_kill_capture_at_a_chosen_point(call, nth, fault_case):
    before = snapshot(fault_case)
    r = cli_killed_at(call, nth, "capture", fault_case, "--left", fault_case / "intraop" / "left.png",
                      "--right", fault_case / "intraop" / "right.png", "--id", "killed")
    assert r.rc == -9 and "Traceback" not in r.err
    assert not (fault_case / "captures" / "killed").exists()
    # the only trace is the hidden folder it was building; nothing earlier changed
    assert_unchanged(before, fault_case, allow_new=(r"^captures/\.killed\.partial-",))


def _preop_case(fault_base, tmp_path):
    case = tmp_path / "case"
    case.mkdir()
    for name in ("mri", "preop"):
        shutil.copytree(fault_base / name, case / name)
    meta = json.loads((fault_base / "case.json").read_text())
    (case / "case.json").write_text(json.dumps({**meta, "display_name": "changed"}))  # new inputs: it re-runs
    return case


# before the swap; at the move of the old preop/ out of the way (a two-step swap's gap: the
# folder is then missing; a one-step exchange never makes that call); after the swap
PREOP_KILL_POINTS = [("ralpmr.io.atomic._fsync_dir", 1, ""), ("os.replace", 1, "/case/preop"), ("shutil.rmtree", 1, "")]


@pytest.mark.parametrize("call,nth,match", PREOP_KILL_POINTS, ids=[c for c, _, _ in PREOP_KILL_POINTS])
def test_kill_preop_at_a_chosen_point(call, nth, match, fault_base, tmp_path):
    case = _preop_case(fault_base, tmp_path)
    before = snapshot(case)
    r = cli_killed_at(call, nth, "preop", case, "--organs", "prostate", match=match)
    assert r.rc in (-9, 0) and "Traceback" not in r.err, r.err
    if r.rc == -9 and call != "shutil.rmtree":
        assert_unchanged(before, case, allow_new=(r"^\.preop\.",))  # old preop intact
    else:  # the new preop is complete
        meta = json.loads((case / "preop" / "preop.json").read_text())
        assert "prostate" in meta["organs"]
        assert snapshot(case)["preop/preop.json"] != before["preop/preop.json"]  # the re-run's, complete


# ---------------------------------------------------------------------------------------- full disk
@pytest.fixture
def case_on_small_disk(small_disk, fault_case):
    dst = small_disk / "case"
    shutil.copytree(fault_case, dst, symlinks=True)
    return dst


def test_disk_full_during_nudge_then_retry(case_on_small_disk):  # issue #16 row 2
    case = case_on_small_disk
    folder = case / "captures" / "auto"
    before = snapshot(case)
    before_visible = _visible(folder)
    filler = fill_disk(case, leave_bytes=1 << 20)  # room for some files of the revision, not all
    before[".filler"] = snapshot(case)[".filler"]
    assert_fault(cli("nudge", case, "auto", *NUDGE), names=folder, says="no space left.*capture is unchanged",
                 before=before, root=case)
    filler.unlink()  # space comes back
    again = cli("nudge", case, "auto", *NUDGE)
    assert again.rc == 0, again.err
    assert _visible(folder)["scene_auto.glb"] == before_visible["scene_auto.glb"]
    assert _visible(folder)["overlay_auto.png"] == before_visible["overlay_auto.png"]
    assert [h["action"] for h in _history(folder)] == ["automatic", "nudge"]


def test_disk_full_during_capture_names_the_output(case_on_small_disk, fault_case):  # issue #16 row 11
    case = case_on_small_disk
    left, right = fault_case / "intraop" / "left.png", fault_case / "intraop" / "right.png"  # inputs elsewhere
    before = snapshot(case)
    fill_disk(case, leave_bytes=2 << 20)
    before[".filler"] = snapshot(case)[".filler"]
    line = assert_fault(cli("capture", case, "--left", left, "--right", right, "--id", "full"),
                        names=case / "captures" / "full", says="no space left.*nothing was saved", before=before,
                        root=case)
    assert str(left) not in line and str(right) not in line


def test_disk_full_during_preop(small_disk, fault_base):
    case = small_disk / "case"
    case.mkdir()
    for name in ("mri", "preop"):
        shutil.copytree(fault_base / name, case / name)
    (case / "case.json").write_text(json.dumps({"display_name": "changed"}))
    before = snapshot(case)
    fill_disk(case, leave_bytes=64 << 10)
    before[".filler"] = snapshot(case)[".filler"]
    assert_fault(cli("preop", case, "--organs", "prostate"), names=case, says="no space left|No space left",
                 before=before, root=case)


def test_disk_full_during_reconstruct_leaves_no_partial_folder(small_disk, fault_case):
    # before, OUT kept points.ply without reconstruction.json (surface.glb, 3.3 MB, did not fit)
    out = small_disk / "rec"
    fill_disk(small_disk, leave_bytes=2 << 20)
    before = snapshot(small_disk)
    pair = ("--left", fault_case / "intraop" / "left.png", "--right", fault_case / "intraop" / "right.png")
    assert_fault(cli("reconstruct", *pair, "--calibration", fault_case / "calibration.json", "-o", out),
                 names=out, says="no space left.*nothing was saved", before=before, root=small_disk)


# -------------------------------------------------------------------------------------- concurrency
def test_concurrent_nudges_from_two_processes_both_land(fault_case):
    cmd = [sys.executable, "-m", "ralpmr", "nudge", str(fault_case), "auto"]
    procs = [subprocess.Popen(cmd + ["--translate-mm", str(dx), "0", "0", "--user", f"u{dx}"], env=_child_env(),
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for dx in (1, 2)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    hist = _history(fault_case / "captures" / "auto")
    assert [h["action"] for h in hist] == ["automatic", "nudge", "nudge"]
    assert sorted(h["user"] for h in hist[1:]) == ["u1", "u2"]


def test_concurrent_captures_with_one_id(fault_case):
    results, errors = [], []

    def go():
        try:
            results.append(run_capture(fault_case, fault_case / "intraop" / "left.png",
                                       fault_case / "intraop" / "right.png", capture_id="same"))
        except CaseError as exc:
            errors.append(str(exc))

    threads = [threading.Thread(target=go) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(results) == 1 and len(errors) == 1
    assert "never overwritten" in errors[0] and "\n" not in errors[0]
    folder = fault_case / "captures" / "same"
    assert json.loads((folder / "registration.json").read_text())["capture_id"] == "same"
    assert not [p for p in (fault_case / "captures").iterdir() if ".partial-" in p.name]


# ------------------------------------------------------------------ a file size limit (ulimit -f)
def _cli_with_file_size_limit(limit_bytes: int, *args) -> CliResult:
    """``python -m ralpmr ARGS`` under RLIMIT_FSIZE: a write past it fails with EFBIG (Python ignores SIGXFSZ)."""
    import resource

    def limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))

    p = subprocess.run([sys.executable, "-m", "ralpmr", *map(str, args)], capture_output=True, text=True,
                       env=_child_env(), timeout=300, stdin=subprocess.DEVNULL, preexec_fn=limit)
    return CliResult(p.returncode, p.stdout, p.stderr)


def test_file_size_limit_during_preop_names_the_file_as_the_user_finds_it(fault_base, tmp_path):
    # before: `…/.preop.partial-fwx8_plp/display_meshes.npz: File too large` (the hidden folder's name)
    case = _preop_case(fault_base, tmp_path)
    before = snapshot(case)
    p = _cli_with_file_size_limit(1 << 20, "preop", case, "--organs", "prostate")
    line = assert_fault(p, names=case / "preop", says=r"cannot write \(File too large\); the earlier pre-op is unchanged",
                        before=before, root=case)
    assert ".partial-" not in line


# ------------------------------------------------------------------ a read-only case (as root too)
@pytest.fixture
def read_only_case(small_disk, fault_case):
    """The fault case on a tmpfs remounted read-only: permissions would not stop root, this does."""
    dst = small_disk / "case"
    shutil.copytree(fault_case, dst, symlinks=True)
    p = subprocess.run(["mount", "-o", "remount,ro", str(small_disk)], capture_output=True, text=True)
    if p.returncode != 0:
        pytest.skip(f"cannot remount read-only ({p.stderr.strip()})")
    yield dst
    subprocess.run(["mount", "-o", "remount,rw", str(small_disk)], capture_output=True)


def test_read_only_case_capture_names_the_capture_not_its_hidden_folder(read_only_case, fault_case):
    # before: `captures/.ro.partial-uxct3zsx: Read-only file system` (a name the user never sees)
    case = read_only_case
    before = snapshot(case)
    line = assert_fault(cli("capture", case, "--left", fault_case / "intraop" / "left.png", "--right",
                            fault_case / "intraop" / "right.png", "--id", "ro"),
                        names=case / "captures" / "ro", says=r"cannot write \(Read-only file system\); nothing was saved",
                        before=before, root=case)
    assert ".partial-" not in line


def test_read_only_output_of_register_names_the_file(read_only_case):
    # before: `.r.json.dh3nlj2y.tmp: Read-only file system` (the temporary that was never made)
    case = read_only_case
    before = snapshot(case)
    line = assert_fault(cli("register", case, "--points", case / "captures" / "auto" / "points.ply", "-o",
                            case / "r.json"), names=case / "r.json", says="Read-only file system", before=before,
                        root=case)
    assert ".tmp" not in line


def test_the_next_capture_removes_what_a_killed_capture_left(fault_case):
    # before: the killed capture's hidden captures/.killed.partial-* (MBs) stayed until `ralpmr serve` started
    pair = ("--left", fault_case / "intraop" / "left.png", "--right", fault_case / "intraop" / "right.png")
    r = cli_killed_at("os.rename", 1, "capture", fault_case, *pair, "--id", "killed")
    assert r.rc == -9
    assert [p.name for p in (fault_case / "captures").iterdir() if ".partial-" in p.name]
    again = cli("capture", fault_case, *pair, "--id", "next")
    assert again.rc == 0, again.err
    assert sorted(p.name for p in (fault_case / "captures").iterdir()) == ["auto", "next"]
