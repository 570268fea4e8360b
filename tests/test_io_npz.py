"""ralpmr.io.npz: a damaged ``.npz`` is one InputDataError naming the file."""

from __future__ import annotations

import numpy as np
import pytest

from ralpmr.errors import InputDataError
from ralpmr.io.npz import read_npz


def _archive(tmp_path):
    p = tmp_path / "a.npz"
    np.savez(p, x=np.arange(4000.0), y=np.eye(3))
    return p


def test_read_npz_reads_every_array(tmp_path):
    z = read_npz(_archive(tmp_path))
    assert sorted(z) == ["x", "y"] and np.array_equal(z["y"], np.eye(3))


@pytest.mark.parametrize("how", ["empty", "cut", "garbled", "missing"])
def test_read_npz_names_a_damaged_file(how, tmp_path):
    p = _archive(tmp_path)
    data = bytearray(p.read_bytes())
    if how == "empty":
        p.write_bytes(b"")
    elif how == "cut":
        p.write_bytes(bytes(data[: len(data) // 2]))
    elif how == "garbled":  # inside the first array: only its CRC tells
        data[1000:1064] = bytes(b ^ 0x5A for b in data[1000:1064])
        p.write_bytes(bytes(data))
    else:
        p.unlink()
    with pytest.raises(InputDataError, match=r"a\.npz: "):
        read_npz(p)
