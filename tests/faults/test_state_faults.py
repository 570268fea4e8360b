"""Fault catalogue — state a later step reads, cut short, emptied or garbled on disk.

Each file a later command reads back (a capture's ``surface.npz`` and ``left.png``, pre-op's
``display_meshes.npz``, ``preop_bundle.npz`` and models) is damaged the three ways a crash, a
bad copy or a failing disk damages a file; the command that reads it then gives one line
naming the file (exit 1) and changes nothing, or — for a cache it can rebuild — ignores the
damaged copy and works.
"""

from __future__ import annotations

import json
import logging
import shutil

import pytest

from .conftest import FAULT_ORGANS, assert_fault, assert_one_line, cli, snapshot

NUDGE = ("--translate-mm", "1", "0", "0")
DAMAGE = ("cut", "empty", "garbled")


def damage(path, how: str) -> None:
    """Damage the file behind *path* (through links): cut to half, emptied, or 64 bytes flipped a third in."""
    target = path.resolve()
    data = bytearray(target.read_bytes())
    if how == "cut":
        data = data[: len(data) // 2]
    elif how == "empty":
        data = bytearray()
    else:
        start = len(data) // 3
        data[start : start + 64] = bytes(b ^ 0x5A for b in data[start : start + 64])
    target.write_bytes(bytes(data))


def _capture(case, capture_id="new"):
    return cli("capture", case, "--left", case / "intraop" / "left.png", "--right", case / "intraop" / "right.png",
               "--id", capture_id)


@pytest.mark.parametrize("how", DAMAGE)
def test_nudge_of_a_capture_with_a_damaged_surface(how, fault_case):
    # before: a traceback (zipfile.BadZipFile, EOFError)
    surface = fault_case / "captures" / "auto" / "surface.npz"
    damage(surface, how)
    before = snapshot(fault_case)
    assert_fault(cli("nudge", fault_case, "auto", *NUDGE), names=surface, says="not a readable .npz", before=before,
                 root=fault_case)


def test_nudge_of_a_capture_with_an_emptied_left_image(fault_case):
    # before: a traceback from the scene builder ("texture bytes are neither PNG nor JPEG")
    left = fault_case / "captures" / "auto" / "left.png"
    damage(left, "empty")
    before = snapshot(fault_case)
    assert_fault(cli("nudge", fault_case, "auto", *NUDGE), names=left, says="unreadable image", before=before,
                 root=fault_case)


@pytest.mark.parametrize("how", DAMAGE)
@pytest.mark.parametrize("name", ["display_meshes.npz", "preop_bundle.npz"])
def test_capture_ignores_a_damaged_preop_cache(name, how, fault_case):
    # both are caches of the PLY models: a damaged one is read around, never trusted (before: a
    # traceback for an emptied bundle and for a cut-short display_meshes.npz)
    damage(fault_case / "preop" / name, how)
    r = _capture(fault_case)
    assert r.rc == 0 and "Traceback" not in r.err, r.err
    assert (fault_case / "captures" / "new" / "registration.json").is_file()


def test_capture_names_a_garbled_preop_model(fault_case):
    # before: an IndexError traceback from the scene (the garbled faces index vertices that do not exist);
    # a pre-op of an earlier version (no files_sha256 to check against) relies on the PLY reader's check
    meta_path = fault_case / "preop" / "preop.json"
    meta = json.loads(meta_path.read_text())
    meta.pop("files_sha256", None)
    meta_path.write_text(json.dumps(meta))
    model = fault_case / "preop" / "models" / "prostate.ply"
    damage(model, "garbled")
    before = snapshot(fault_case)
    assert_fault(_capture(fault_case), names=model, says="faces index vertices the file does not have",
                 before=before, root=fault_case)


def test_capture_refuses_a_garbled_preop_points_file(fault_case):
    # a garbled points file parses as the wrong shape: before, the capture registered to it (exit 0,
    # a wrong overlay); preop.json's files_sha256 now tells it from the file pre-op wrote
    points = fault_case / "preop" / "points" / "prostate.ply"
    damage(points, "garbled")
    before = snapshot(fault_case)
    assert_fault(_capture(fault_case), names=points, says="not the file pre-op wrote.*ralpmr preop", before=before,
                 root=fault_case)


@pytest.mark.parametrize("name", ["points/prostate.ply", "models/urethra.ply", "display_meshes.npz",
                                  "mri/volume.u8"])
def test_preop_reuse_refits_a_damaged_output(name, fault_base, tmp_path):
    # before: `preop --reuse` (and the served pre-op) trusted any file that was there
    case = tmp_path / "case"
    shutil.copytree(fault_base, case, ignore=shutil.ignore_patterns("captures"))
    reuse = ("preop", case, "--organs", ",".join(FAULT_ORGANS), "--no-scene", "--reuse")
    good = snapshot(case / "preop")
    assert cli(*reuse).rc == 0 and snapshot(case / "preop") == good  # intact: reused as it is
    damage(case / "preop" / name, "garbled")
    # the CLI's log handler writes to the stderr of the process's first `ralpmr` call (in a test
    # session, some earlier test's captured stream): let this call make its own, on this stderr
    logger = logging.getLogger("ralpmr")
    for stale in [h for h in logger.handlers if getattr(h, "_ralpmr", False)]:
        logger.removeHandler(stale)
    r = cli(*reuse)
    assert r.rc == 0, r.err
    assert_one_line(r.err, names=case / "preop" / name, says="WARNING: .*not the file pre-op wrote.*fitting the models again")
    assert snapshot(case / "preop")[name] == good[name]  # refitted: the file is pre-op's again


def test_nudge_of_a_capture_whose_current_revision_is_gone(fault_case):
    # before: "capture 'auto' has no registration.json (incomplete capture)": true, but not why
    folder = fault_case / "captures" / "auto"
    (folder / "current").unlink()
    (folder / "current").symlink_to("revisions/0007")
    before = snapshot(fault_case)
    assert_fault(cli("nudge", fault_case, "auto", *NUDGE), names=folder,
                 says=r"current revision revisions/0007 is missing \(revisions on disk: 0000\)", before=before,
                 root=fault_case)


def test_nudge_refuses_a_garbled_points_file(fault_case):
    # a garbled points.ply still parses, as other points: before, the nudge re-scored on them (exit 0)
    # and wrote their residuals and inlier fraction into the new revision
    points = fault_case / "captures" / "auto" / "points.ply"
    damage(points, "garbled")
    before = snapshot(fault_case)
    assert_fault(cli("nudge", fault_case, "auto", *NUDGE), names=points, says="not the points the capture reconstructed",
                 before=before, root=fault_case)
