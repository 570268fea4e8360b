"""The CI script ends what the tests started, and nothing the user started (issue #16 row 15)."""

from __future__ import annotations

import os
import subprocess
import time
import uuid
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    stat = Path(f"/proc/{pid}/stat")
    return not (stat.is_file() and stat.read_text().split()[2] == "Z")


def test_ci_cleanup_ends_only_the_processes_the_run_marked():
    mark = f"test-{uuid.uuid4().hex}"
    env_user = {k: v for k, v in os.environ.items() if k != "RALPMR_CI_MARK"}
    # the user's own server and one the tests started: same name, their own sessions
    user = subprocess.Popen(["bash", "-c", 'exec -a "ralpmr serve --port 4456" sleep 60'], env=env_user,
                            start_new_session=True)
    started = subprocess.Popen(["bash", "-c", 'exec -a "ralpmr serve --port 4457" sleep 60'],
                               env={**env_user, "RALPMR_CI_MARK": mark}, start_new_session=True)
    try:
        time.sleep(0.2)
        subprocess.run([str(REPO / ".ci" / "end-started"), mark], check=True, timeout=30)
        started.wait(timeout=10)
        assert not _alive(started.pid)
        assert _alive(user.pid) and user.poll() is None
    finally:
        for p in (user, started):
            if p.poll() is None:
                os.killpg(p.pid, 9)
                p.wait()


def test_ci_run_has_no_kill_by_name():
    text = (REPO / ".ci" / "run").read_text() + (REPO / ".ci" / "end-started").read_text()
    code = "\n".join(line for line in text.splitlines() if not line.lstrip().startswith("#"))
    assert "pkill" not in code and "killall" not in code
