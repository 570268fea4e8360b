"""ralpmr.io.digest: the checksums a job keeps of its outputs, and the check of them."""

from __future__ import annotations

from ralpmr.io.digest import damaged_files, file_sha256, folder_digests


def test_folder_digests_and_damaged_files(tmp_path):
    (tmp_path / "models").mkdir()
    (tmp_path / "models" / "a.ply").write_bytes(b"abc")
    (tmp_path / "b.json").write_text("{}")
    digests = folder_digests(tmp_path)
    assert sorted(digests) == ["b.json", "models/a.ply"]
    assert digests["models/a.ply"] == file_sha256(tmp_path / "models" / "a.ply")
    assert damaged_files(tmp_path, digests) == []
    (tmp_path / "models" / "a.ply").write_bytes(b"abd")  # same size, one byte changed
    (tmp_path / "b.json").unlink()
    assert damaged_files(tmp_path, digests) == ["b.json", "models/a.ply"]
    assert damaged_files(tmp_path, digests, ["models/a.ply", "not/listed.ply"]) == ["models/a.ply"]
