import json
import os
from pathlib import Path

import numpy as np
import pytest

from ralpmr.io.atomic import atomic_directory, atomic_write_json, is_partial


def test_json_numpy_and_no_temp_left(tmp_path):
    p = atomic_write_json(tmp_path / "a.json", {"x": np.arange(3), "y": np.float32(1.5)})
    assert json.loads(p.read_text()) == {"x": [0, 1, 2], "y": 1.5}
    assert os.listdir(tmp_path) == ["a.json"]


def test_nan_refused(tmp_path):
    with pytest.raises(ValueError):
        atomic_write_json(tmp_path / "a.json", {"x": float("nan")})
    assert not (tmp_path / "a.json").exists()


def test_directory_appears_complete_or_not_at_all(tmp_path):
    final = tmp_path / "cap"
    with pytest.raises(RuntimeError):
        with atomic_directory(final) as tmp:
            (tmp / "half.txt").write_text("x")
            raise RuntimeError("killed")
    assert not final.exists() and os.listdir(tmp_path) == []
    with atomic_directory(final) as tmp:
        assert is_partial(tmp)
        (tmp / "done.txt").write_text("x")
    assert (final / "done.txt").is_file()


def test_directory_never_overwritten(tmp_path):
    final = tmp_path / "cap"
    with atomic_directory(final) as tmp:
        (tmp / "a").write_text("1")
    with pytest.raises(FileExistsError):
        with atomic_directory(final) as tmp:
            (tmp / "a").write_text("2")
    assert (final / "a").read_text() == "1"


def test_concurrent_writer_loses_cleanly(tmp_path):
    final = tmp_path / "cap"
    with pytest.raises(FileExistsError):
        with atomic_directory(final) as tmp:
            (tmp / "mine").write_text("1")
            final.mkdir()
            (final / "theirs").write_text("2")  # another process finished first
    assert sorted(os.listdir(final)) == ["theirs"]
    assert [p for p in os.listdir(tmp_path) if p != "cap"] == []


def test_replace_swaps(tmp_path):
    final = tmp_path / "preop"
    for v in ("1", "2"):
        with atomic_directory(final, replace=True) as tmp:
            (tmp / "v").write_text(v)
    assert (final / "v").read_text() == "2"
    assert os.listdir(tmp_path) == ["preop"]


def test_outputs_follow_the_umask(tmp_path):
    old = os.umask(0o022)
    try:
        p = atomic_write_json(tmp_path / "a.json", {})
        with atomic_directory(tmp_path / "d") as tmp:
            (tmp / "x").write_text("1")
    finally:
        os.umask(old)
    assert p.stat().st_mode & 0o777 == 0o644
    assert (tmp_path / "d").stat().st_mode & 0o777 == 0o755


def test_a_file_in_the_way_of_the_folder_is_named(tmp_path):
    from ralpmr.io.atomic import atomic_write_bytes

    (tmp_path / "f").write_text("x")
    with pytest.raises(NotADirectoryError) as info:
        atomic_write_bytes(tmp_path / "f" / "sub" / "a.bin", b"1")
    assert info.value.filename == str(tmp_path / "f")
    # not FileExistsError, which a new capture reads as its id being taken
    with pytest.raises(NotADirectoryError, match="is a file, not a folder"), atomic_directory(tmp_path / "f" / "out"):
        pass


def test_remove_abandoned_partials_keeps_a_live_writers_folder(tmp_path):
    # a killed writer's hidden folder is removed; one being written now (its writer holds a flock
    # on it) is kept: before, `ralpmr serve` removed every partial at its start, a running
    # `ralpmr capture`'s too
    import subprocess
    import sys

    from ralpmr.io.atomic import remove_abandoned_partials

    dead = tmp_path / ".dead.partial-abc"
    dead.mkdir()
    (dead / "scene.glb").write_bytes(b"x")
    script = (
        "import sys, time\nfrom ralpmr.io.atomic import atomic_directory\n"
        "with atomic_directory(sys.argv[1]) as tmp:\n    print(tmp, flush=True)\n    time.sleep(30)\n"
    )
    live = subprocess.Popen([sys.executable, "-c", script, str(tmp_path / "live")], stdout=subprocess.PIPE, text=True)
    try:
        live_tmp = live.stdout.readline().strip()
        assert remove_abandoned_partials(tmp_path) == [dead]
        assert not dead.exists() and os.path.isdir(live_tmp)
    finally:
        live.kill()
        live.wait()
    assert remove_abandoned_partials(tmp_path) == [Path(live_tmp)]  # its writer died: now it goes
