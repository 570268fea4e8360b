"""Shared fixtures.  Real data lives in ``../shared/data`` (read in place, never copied)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# Tests that use Prefect start a real server on 127.0.0.1 and name it; one that forgot would otherwise get
# Prefect's temporary in-process server silently (and ask an empty database).  Set before Prefect is imported.
os.environ.setdefault("PREFECT_SERVER_ALLOW_EPHEMERAL_MODE", "false")

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("RALPMR_SHARED_DATA", REPO.parent / "shared" / "data"))

#: the pre-op fitting code: 0.15-0.35 s of imports that loading a pre-op (and so a capture) must not pay
FITTING_MODULES = (
    "ralpmr.pipeline.preop",
    "ralpmr.shape.preop",
    "ralpmr.shape.hybrid",
    "ralpmr.shape.esq",
    "scipy.optimize",
    "scipy.interpolate",
)


def shared(name: str) -> Path:
    """Path of a shared data folder; skips the test when the data isn't available."""
    p = SHARED_DATA / name
    if not p.exists():
        pytest.skip(f"shared data {p} not available")
    return p


@pytest.fixture(scope="session")
def phantom_dir(tmp_path_factory) -> Path:
    """A phantom (seed 3): ``<dir>/case`` and ``<dir>/truth``, generated once per test run.

    Under pytest-xdist the workers share one copy (the first builds it under a file lock);
    tests must not modify it — copy what they change.
    """
    import fcntl

    from ralpmr.phantom import make_phantom

    base = tmp_path_factory.getbasetemp()
    shared_root = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
    out = shared_root / "phantom-seed3"
    with open(shared_root / "phantom-seed3.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not (out / "truth" / "truth.json").is_file():
            out.mkdir(exist_ok=True)
            make_phantom(out, seed=3, force=True)
    return out


@pytest.fixture(scope="session")
def surgical_dir(tmp_path_factory) -> Path:
    """A small surgical-scene phantom (seed 3, half resolution, no calibration views), made once per run.

    Same anatomy as :func:`phantom_dir` (same seed), so pre-op models of one fit the other.
    Tests must not modify it — copy what they change.
    """
    import fcntl

    from ralpmr.phantom import make_phantom

    base = tmp_path_factory.getbasetemp()
    shared_root = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
    out = shared_root / "surgical-seed3"
    with open(shared_root / "surgical-seed3.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not (out / "truth" / "truth.json").is_file():
            out.mkdir(exist_ok=True)
            make_phantom(out, seed=3, force=True, scene="surgical", image_scale=0.5, calibration_pairs=0)
    return out


@pytest.fixture(scope="session")
def viewer_cases(phantom_dir, tmp_path_factory) -> Path:
    """A cases folder with the demo case: pre-op (the overlay's structures, MR volume) + one capture ``first``.

    Shared across xdist workers like :func:`phantom_dir`.  Tests that change a capture make their own
    (see ``tests/test_viewer_browser.py``); the one made here is left as it is.
    """
    import fcntl
    import shutil

    base = tmp_path_factory.getbasetemp()
    shared_root = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
    out = shared_root / "viewer-cases"
    with open(shared_root / "viewer-cases.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        case = out / "demo"
        if not (case / "captures" / "first" / "scene.glb").is_file():
            from ralpmr.pipeline.capture import run_capture
            from ralpmr.pipeline.preop import run_preop

            shutil.rmtree(out, ignore_errors=True)
            shutil.copytree(phantom_dir / "case", case, ignore=shutil.ignore_patterns("calib"))
            shutil.copytree(phantom_dir / "truth", case / "truth")
            # the structures the overlay draws (a full pre-op costs a minute on a busy machine)
            run_preop(case, organs=["prostate", "tumor_1", "urethra", "nvb_left", "nvb_right"])
            run_capture(case, case / "intraop" / "left.png", case / "intraop" / "right.png", capture_id="first")
    return out


def make_failed_capture(case: Path, capture_id: str):
    """A capture of *case*'s intra-op pair that the pipeline itself fails (acceptance limits no fit meets: a mean
    residual under 0.01 mm): a failed capture as any other, its scene without structures, its rejected pose kept."""
    from ralpmr.pipeline.capture import run_capture
    from ralpmr.register.options import AcceptanceOptions, RegistrationOptions

    strict = RegistrationOptions(acceptance=AcceptanceOptions(max_mean_residual_mm=0.01))
    left, right = case / "intraop" / "left.png", case / "intraop" / "right.png"
    result = run_capture(case, left, right, capture_id=capture_id, registration_options=strict)
    assert result.status == "failed", result.registration.reason
    return result
