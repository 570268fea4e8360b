"""Shared helpers of the fault catalogue (``tests/faults/``).

Every fault asserts three things (see ``docs/reliability.md``):

1. the exit code (:func:`assert_fault` ``rc=``),
2. one line of message on stderr naming the file and the problem, no traceback
   (:func:`assert_one_line`),
3. every earlier output byte-identical afterwards (:func:`snapshot` before the fault,
   :func:`assert_unchanged` after it).

Import them in a fault module with ``from .conftest import cli, assert_fault, snapshot``.

Helpers
-------
``cli(*args)``               run ``ralpmr`` in this process, return a :class:`CliResult`
``cli_subprocess(*args)``    run ``python -m ralpmr`` in a child (real exit code, real tracebacks)
``cli_killed_at(call, nth, *args)``  the same child, SIGKILLed at the *nth* call of e.g. ``os.replace``
``snapshot(root)``           {relative path: sha256} of every file and symlink target under *root*
``assert_unchanged(before, root)``  *root* still has exactly those files with those bytes
``small_disk`` fixture       a mounted 128 MiB tmpfs (skips where mounting is not allowed);
                             ``fill_disk(folder, leave_bytes)`` fills it
``fault_case`` fixture       a writable copy of a pre-op'd phantom case with one capture ``auto``
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import os
import re
import shutil
import signal
import subprocess
import sys
import textwrap
import uuid
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
#: organs the fault cases fit (the ones the overlay draws): enough for every output, quick to fit
FAULT_ORGANS = ["prostate", "tumor_1", "urethra", "nvb_left", "nvb_right"]


@dataclass
class CliResult:
    rc: int
    out: str
    err: str


def cli(*args) -> CliResult:
    """``ralpmr ARGS`` in this process (fast); an unexpected exception fails the test as a traceback would."""
    from ralpmr.cli.main import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main([str(a) for a in args])
        except SystemExit as exc:  # argparse usage errors
            rc = exc.code if isinstance(exc.code, int) else 1
    return CliResult(int(rc), out.getvalue(), err.getvalue())


def _child_env(extra: dict | None = None) -> dict:
    env = dict(os.environ)
    env.setdefault("RALPMR_SHARED_DATA", str(REPO.parent / "shared" / "data"))
    env["PYTHONPATH"] = os.pathsep.join([str(REPO / "src"), str(REPO), env.get("PYTHONPATH", "")])
    env.update(extra or {})
    return env


def cli_subprocess(*args, env: dict | None = None, timeout: float = 300) -> CliResult:
    """``python -m ralpmr ARGS`` in a child process: the real exit code and any real traceback."""
    p = subprocess.run([sys.executable, "-m", "ralpmr", *map(str, args)], capture_output=True, text=True,
                       env=_child_env(env), timeout=timeout, stdin=subprocess.DEVNULL)
    return CliResult(p.returncode, p.stdout, p.stderr)


_KILLER = textwrap.dedent("""
    import os, signal, sys
    target, nth, match = sys.argv[1], int(sys.argv[2]), sys.argv[3]
    module_name, attr = target.rsplit(".", 1)
    module = __import__(module_name, fromlist=[attr])
    original = getattr(module, attr)
    calls = [0]
    def killed_here(*a, **k):
        if match and not (a and str(a[0]).endswith(match)):
            return original(*a, **k)
        calls[0] += 1
        if calls[0] == nth:
            os.kill(os.getpid(), signal.SIGKILL)  # no cleanup, no finally: a power cut at this point
        return original(*a, **k)
    setattr(module, attr, killed_here)
    from ralpmr.cli.main import main
    sys.exit(main(sys.argv[4:]))
""")


def cli_killed_at(call: str, nth: int, *args, match: str = "", env: dict | None = None,
                  timeout: float = 300) -> CliResult:
    """Run ``ralpmr ARGS`` in a child that SIGKILLs itself at the *nth* call of *call*.

    With *match*, only calls whose first argument ends with *match* count (e.g. the
    ``os.replace`` that moves a given folder).

    *call* is a dotted module attribute, e.g. ``"os.replace"``, ``"os.rename"``, ``"os.symlink"``
    (every atomic write ends in one of them, so counting them picks the kill point).
    ``rc`` is ``-9`` when the kill point was reached, else the command's own exit code.
    """
    p = subprocess.run([sys.executable, "-c", _KILLER, call, str(nth), match, *map(str, args)], capture_output=True,
                       text=True, env=_child_env(env), timeout=timeout, stdin=subprocess.DEVNULL)
    return CliResult(p.returncode, p.stdout, p.stderr)


def snapshot(root) -> dict[str, str]:
    """{path relative to *root*: sha256 of its bytes, or ``-> target`` for a symlink} of every entry."""
    root = Path(root)
    out: dict[str, str] = {}
    if not root.exists():
        return out
    for p in sorted(root.rglob("*")):
        rel = str(p.relative_to(root))
        if p.is_symlink():
            out[rel] = "-> " + os.readlink(p)
        elif p.is_file():
            out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
        elif p.is_dir():
            out[rel] = "dir"
    return out


def assert_unchanged(before: dict[str, str], root, *, allow_new: tuple[str, ...] = ()) -> None:
    """Every file of *before* is byte-identical under *root*; nothing appeared (but names matching *allow_new*)."""
    after = snapshot(root)
    changed = sorted(k for k in before if after.get(k) != before[k])
    assert not changed, f"earlier outputs changed: {changed[:10]}"
    new = sorted(k for k in after if k not in before and not any(re.search(a, k) for a in allow_new))
    assert not new, f"files appeared: {new[:10]}"


def assert_one_line(err: str, *, names=None, says: str | None = None) -> str:
    """stderr is one line, no traceback, naming *names* (a path or text) and matching the regex *says*."""
    lines = [line for line in err.strip().splitlines() if line.strip()]
    assert "Traceback" not in err, err
    assert len(lines) == 1, f"expected one line of message, got {len(lines)}:\n{err}"
    line = lines[0]
    if names is not None:
        for n in ([names] if isinstance(names, (str, os.PathLike)) else names):
            assert str(n) in line, f"message does not name {n}: {line}"
    if says is not None:
        assert re.search(says, line, re.I), f"message does not say /{says}/: {line}"
    return line


def assert_fault(result: CliResult, *, rc: int = 1, names=None, says: str | None = None,
                 before: dict | None = None, root=None, allow_new: tuple[str, ...] = ()) -> str:
    """The catalogue's three checks in one call; returns the message line."""
    assert result.rc == rc, f"exit {result.rc}, expected {rc}; stderr: {result.err}"
    line = assert_one_line(result.err, names=names, says=says)
    if before is not None:
        assert_unchanged(before, root, allow_new=allow_new)
    return line


@pytest.fixture
def small_disk(tmp_path):
    """A 128 MiB tmpfs mounted on a fresh folder (fill it with :func:`fill_disk`). Skips where mounting fails."""
    mnt = tmp_path / f"disk-{uuid.uuid4().hex[:6]}"
    mnt.mkdir()
    p = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=128m", "tmpfs", str(mnt)], capture_output=True, text=True)
    if p.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({p.stderr.strip() or p.returncode})")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def fill_disk(folder, leave_bytes: int = 0) -> Path:
    """Fill the file system of *folder* up to *leave_bytes* free; returns the filler file (delete it to free space)."""
    filler = Path(folder) / ".filler"
    st = os.statvfs(folder)
    free = st.f_bavail * st.f_frsize - leave_bytes
    with open(filler, "wb") as fh:
        chunk = b"\0" * (1 << 16)
        with contextlib.suppress(OSError):
            while free > 0:
                fh.write(chunk[: min(len(chunk), free)])
                free -= len(chunk)
            fh.flush()
            os.fsync(fh.fileno())
    return filler


@pytest.fixture(scope="session")
def fault_base(phantom_dir, tmp_path_factory) -> Path:
    """A pre-op'd phantom case with one automatic capture ``auto`` (built once per worker; never modified)."""
    from ralpmr.pipeline.capture import run_capture
    from ralpmr.pipeline.preop import run_preop

    root = tmp_path_factory.mktemp("fault-base") / "case"
    shutil.copytree(phantom_dir / "case", root, ignore=shutil.ignore_patterns("calib"))
    (root / "truth").mkdir()
    shutil.copy(phantom_dir / "truth" / "truth.json", root / "truth")  # the truth errors need only this
    run_preop(root, organs=FAULT_ORGANS, write_scene=False)
    run_capture(root, root / "intraop" / "left.png", root / "intraop" / "right.png", capture_id="auto")
    return root


@pytest.fixture
def fault_case(fault_base, tmp_path) -> Path:
    """A private writable copy of :func:`fault_base` without ``mri/`` (symlinks in captures kept as symlinks)."""
    dst = tmp_path / "case"
    shutil.copytree(fault_base, dst, symlinks=True, ignore=shutil.ignore_patterns("mri"))  # captures need no MRI
    return dst
