"""``ralpmr.progress``: a bar only in a terminal, and only on work long enough to need one."""

from __future__ import annotations

import time

import pytest

from ralpmr import progress


@pytest.fixture
def terminal():
    progress.set_enabled(True)  # as when stderr is a terminal
    yield
    progress.set_enabled(None)


def test_short_work_shows_no_bar(terminal, capsys):
    # a capture (about a second) flashed a bar that was gone before it could be read
    with progress.Steps(["load", "register", "write"], desc="capture") as steps:
        for name in ("load", "register", "write"):
            steps.next(name)
    assert list(progress.progress(range(3), desc="detecting board")) == [0, 1, 2]
    assert capsys.readouterr().err == ""


def test_longer_work_shows_its_bar(terminal, capsys, monkeypatch):
    monkeypatch.setattr(progress, "SHOW_AFTER_S", 0.05)
    with progress.Steps(["fit", "mesh"], desc="preop") as steps:
        time.sleep(0.1)
        steps.next("fit")
        steps.next("mesh")
    err = capsys.readouterr().err
    assert "preop:" in err and "/2 [" in err


def test_no_bar_outside_a_terminal(capsys, monkeypatch):
    monkeypatch.setattr(progress, "SHOW_AFTER_S", 0.0)
    progress.set_enabled(None)  # pytest's stderr is no terminal (as a pipe or a CI log)
    with progress.Steps(["a"], desc="x") as steps:
        steps.next("a")
    assert capsys.readouterr().err == ""
