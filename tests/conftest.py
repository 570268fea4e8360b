"""Shared fixtures.  Real data lives in ``../shared/data`` (read in place, never copied)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("RALPMR_SHARED_DATA", REPO.parent / "shared" / "data"))


def shared(name: str) -> Path:
    """Path of a shared data folder; skips the test when the data isn't available."""
    p = SHARED_DATA / name
    if not p.exists():
        pytest.skip(f"shared data {p} not available")
    return p


@pytest.fixture(scope="session")
def phantom_dir(tmp_path_factory) -> Path:
    """A phantom (seed 3) generated once per test session: ``<dir>/case`` and ``<dir>/truth``."""
    from ralpmr.phantom import make_phantom

    out = tmp_path_factory.mktemp("phantom")
    make_phantom(out, seed=3)
    return out
