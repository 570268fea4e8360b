"""The compact pre-op bundle and the in-memory pre-op cache (ralpmr.preop_cache)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading

import numpy as np
import pytest
from conftest import FITTING_MODULES

from ralpmr.errors import InputDataError
from ralpmr.io.atomic import to_json
from ralpmr.io.digest import file_sha256
from ralpmr.pipeline.records import load_preop
from ralpmr.preop_cache import BUNDLE_NAME, PreopCache, load_preop_fast, preop_signature, read_bundle


@pytest.fixture(scope="module")
def preop_case(phantom_dir, tmp_path_factory):
    from ralpmr.pipeline.preop import run_preop

    root = tmp_path_factory.mktemp("preop-cache") / "case"
    shutil.copytree(phantom_dir / "case", root, ignore=shutil.ignore_patterns("calib", "intraop"))
    run_preop(root, organs=["prostate", "urethra"], write_scene=False)
    return root


@pytest.fixture
def preop_dir(preop_case, tmp_path):
    d = tmp_path / "preop"
    shutil.copytree(preop_case / "preop", d)
    (d / BUNDLE_NAME).unlink(missing_ok=True)
    return d


def _same(a: dict, b: dict) -> None:
    assert a.meta == b.meta
    assert set(a.meshes) == set(b.meshes) and set(a.points) == set(b.points)
    for k in a.meshes:
        for x, y in zip(a.meshes[k], b.meshes[k]):
            np.testing.assert_array_equal(x, y)
    for k in a.points:
        np.testing.assert_array_equal(a.points[k], b.points[k])
        np.testing.assert_array_equal(a.normals[k], b.normals[k])


def test_bundle_written_once_and_identical_to_the_ply_files(preop_dir):
    slow = load_preop(preop_dir)
    first = load_preop_fast(preop_dir)
    assert (preop_dir / BUNDLE_NAME).is_file()
    _same(first, slow)
    mtime = (preop_dir / BUNDLE_NAME).stat().st_mtime_ns
    second = load_preop_fast(preop_dir)
    _same(second, slow)
    assert (preop_dir / BUNDLE_NAME).stat().st_mtime_ns == mtime  # read, not rewritten


def test_a_refitted_model_is_never_shadowed_by_a_stale_bundle(preop_dir):
    load_preop_fast(preop_dir)
    ply = preop_dir / "models" / "prostate.ply"
    shutil.copyfile(preop_dir / "models" / "urethra.ply", ply)  # a "refit" with other geometry
    os.utime(ply, ns=(ply.stat().st_atime_ns, ply.stat().st_mtime_ns + 10_000_000))
    meta_path = preop_dir / "preop.json"  # a refit records its files' checksums, as pre-op does
    meta = json.loads(meta_path.read_text())
    meta["files_sha256"]["models/prostate.ply"] = file_sha256(ply)
    stat = meta_path.stat()
    meta_path.write_text(to_json(meta))  # the same size: only the model's size and mtime changed
    os.utime(meta_path, ns=(stat.st_atime_ns, stat.st_mtime_ns))  # the model's change alone must invalidate
    assert read_bundle(preop_dir / BUNDLE_NAME, preop_signature(preop_dir)) is None
    got = load_preop_fast(preop_dir)
    np.testing.assert_array_equal(got.meshes["prostate"][0], got.meshes["urethra"][0])  # the new geometry


def test_a_corrupt_bundle_falls_back_to_the_ply_files(preop_dir):
    (preop_dir / BUNDLE_NAME).write_bytes(b"not a zip")
    _same(load_preop_fast(preop_dir), load_preop(preop_dir))


def test_read_only_case_loads_without_a_bundle(preop_dir):
    os.chmod(preop_dir, 0o555)
    try:
        if os.access(preop_dir, os.W_OK):
            pytest.skip("running as a user who can write anywhere")
        _same(load_preop_fast(preop_dir), load_preop(preop_dir))
        assert not (preop_dir / BUNDLE_NAME).exists()
    finally:
        os.chmod(preop_dir, 0o755)


def test_cache_hits_until_preop_changes(preop_dir):
    cache = PreopCache()
    a = cache.get(preop_dir)
    b = cache.get(preop_dir)
    assert a is b and (cache.hits, cache.misses) == (1, 1)
    pj = preop_dir / "preop.json"
    pj.write_text(pj.read_text() + " ")  # any change of preop/ invalidates
    c = cache.get(preop_dir)
    assert c is not a and cache.misses == 2


def test_cache_loads_a_case_once_under_concurrent_requests(preop_dir):
    cache = PreopCache()
    got = []
    threads = [threading.Thread(target=lambda: got.append(cache.get(preop_dir))) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert cache.misses == 1 and all(g is got[0] for g in got)


def test_cache_of_a_removed_preop_is_an_error_naming_the_folder(preop_dir):
    cache = PreopCache()
    cache.get(preop_dir)
    (preop_dir / "preop.json").unlink()
    with pytest.raises(InputDataError, match="run `ralpmr preop CASE` first") as e:
        cache.get(preop_dir)
    assert str(preop_dir.resolve()) in str(e.value)


_LOAD_TWICE = """
import json, sys
from ralpmr.preop_cache import BUNDLE_NAME, load_preop_fast
from pathlib import Path
first = load_preop_fast(sys.argv[1])  # no bundle yet: read from the PLY files, then the bundle is written
bundled = Path(sys.argv[1], BUNDLE_NAME).is_file()
second = load_preop_fast(sys.argv[1])  # from the bundle
print(json.dumps({"bundled": bundled, "display": second.display is not None,
                  "loaded": [m for m in json.loads(sys.argv[2]) if m in sys.modules]}))
"""


def test_loading_a_preop_imports_none_of_the_fitting_code(preop_dir):
    proc = subprocess.run(
        [sys.executable, "-c", _LOAD_TWICE, str(preop_dir), json.dumps(FITTING_MODULES)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out == {"bundled": True, "display": True, "loaded": []}
