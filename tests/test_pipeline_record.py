"""The capture record: layout, revisions swapped in one step, tidying, legacy upgrade, write errors."""

from __future__ import annotations

import errno
import json
import os
import threading
import time

import pytest

from ralpmr.errors import OutputError
from ralpmr.pipeline.record import (
    AUTO_ALIASES,
    CaptureRecord,
    REVISION_FILES,
    user_path,
    write_files,
    write_new_capture,
    writing,
)


def _revision(tag: str) -> dict[str, bytes]:
    reg = {"T_mri_to_camera": None, "history": [{"action": "automatic", "tag": tag}]}
    return {"registration.json": json.dumps(reg).encode(), "scene.glb": f"scene {tag}".encode(),
            "overlay.png": f"overlay {tag}".encode(), "report.md": f"report {tag}".encode()}


@pytest.fixture
def record(tmp_path):
    folder = tmp_path / "captures" / "c1"
    folder.mkdir(parents=True)
    write_files(folder, {"points.ply": b"ply", "left.png": b"png"})
    write_new_capture(folder, _revision("auto"))
    return CaptureRecord(folder)


def test_a_new_capture_reads_through_links_into_revision_0(record):
    f = record.folder
    assert (f / "scene.glb").read_bytes() == b"scene auto"
    assert os.readlink(f / "current") == "revisions/0000"
    assert (f / "scene_auto.glb").read_bytes() == b"scene auto"
    assert record.current_revision() == 0 and record.revision_numbers() == [0]
    assert record.history() == [{"action": "automatic", "tag": "auto"}]
    assert not (f / "error_histogram.png").exists()  # only the files revision 0 has are linked
    assert (f / ".lock").is_file()


def test_a_revision_moves_current_and_keeps_the_automatic_result(record):
    f = record.folder
    with record.lock():
        assert record.add_revision(_revision("n1")) == 1
    assert (f / "scene.glb").read_bytes() == b"scene n1" and (f / "report.md").read_bytes() == b"report n1"
    assert (f / "scene_auto.glb").read_bytes() == b"scene auto" and (f / "overlay_auto.png").read_bytes() == b"overlay auto"
    with pytest.raises(ValueError, match="scene.glb"):
        record.add_revision({"registration.json": b"{}"})


def test_what_a_killed_change_left_is_removed_by_the_next(record):
    f = record.folder
    (f / "revisions" / "0001").mkdir()  # built but never made current
    (f / "revisions" / ".0002.partial-x").mkdir()
    os.symlink("revisions/0001", f / ".current.link-dead")
    with record.lock():
        assert record.add_revision(_revision("n1")) == 1
    assert sorted(p.name for p in (f / "revisions").iterdir()) == ["0000", "0001"]
    assert not list(f.glob(".*.link-*"))
    assert (f / "scene.glb").read_bytes() == b"scene n1"


def test_a_capture_from_before_revisions_is_upgraded_in_place(tmp_path):
    f = tmp_path / "old"
    f.mkdir()
    for name, data in _revision("legacy").items():
        (f / name).write_bytes(data)
    record = CaptureRecord(f)
    assert record.current_revision() is None
    with record.lock():
        record.upgrade_layout()
        record.upgrade_layout()  # idempotent
        assert (f / "scene.glb").is_symlink() and (f / "scene.glb").read_bytes() == b"scene legacy"
        assert set(AUTO_ALIASES) <= {p.name for p in f.iterdir()}
        record.add_revision(_revision("n1"))
    assert (f / "scene_auto.glb").read_bytes() == b"scene legacy" and (f / "scene.glb").read_bytes() == b"scene n1"


def test_a_full_disk_is_one_line_naming_the_file_the_user_knows(tmp_path):
    tmp_file = tmp_path / "captures" / ".c1.partial-abc" / "revisions" / ".0001.partial-x" / ".scene.glb.k2j3.tmp"
    assert user_path(tmp_file) == tmp_path / "captures" / "c1" / "revisions" / "0001" / "scene.glb"
    with pytest.raises(OutputError) as exc, writing(tmp_path, unchanged="the capture is unchanged"):
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp_file))
    msg = str(exc.value)
    assert msg.startswith(str(tmp_path / "captures" / "c1")) and "no space left" in msg and "\n" not in msg
    with pytest.raises(FileExistsError), writing(tmp_path):
        raise FileExistsError("kept as it is: callers pick another id")


def test_changes_of_one_capture_wait_for_each_other(record):
    order = []

    def change(tag):
        with record.lock():
            order.append(f"start {tag}")
            time.sleep(0.2)
            record.add_revision(_revision(tag))
            order.append(f"end {tag}")

    threads = [threading.Thread(target=change, args=(t,)) for t in ("a", "b")]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert [o.split()[0] for o in order] == ["start", "end", "start", "end"]
    assert record.revision_numbers() == [0, 1, 2]


def test_revision_files_name_every_linked_output():
    assert {"registration.json", "scene.glb", "overlay.png", "report.md", "error_histogram.png"} == set(REVISION_FILES)
