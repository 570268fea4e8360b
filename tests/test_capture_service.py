"""The warm capture service: its runner threads, and what it tells about a run a dead ``ralpmr serve`` left
behind (the service end to end: ``test_flows_integration.py``, ``faults/test_server_path.py``)."""

import json
import threading
import time

from ralpmr_flows.capture_service import CRASH_AFTER_WRITE_MESSAGE, RunnerThreads, served_capture

RUN = "768d1633-fd25-4911-985d-70e3a552a828"


def test_runner_threads_are_reused_daemons_started_once_each():
    started, ran = [], []
    runners = RunnerThreads(2, initializer=lambda: started.append(threading.current_thread()))
    done = threading.Event()
    for i in range(6):  # one after another: one idle thread takes each
        done.clear()
        runners.submit(lambda i=i: (ran.append((i, threading.current_thread())), done.set()))
        assert done.wait(10)
        time.sleep(0.1)  # the thread marks itself idle just after the call
    assert [i for i, _ in ran] == list(range(6))
    assert len(started) == 1 and {t for _, t in ran} == set(started)
    assert started[0].daemon and started[0].name.startswith("ralpmr-run")


def test_runner_threads_run_calls_side_by_side_up_to_their_size():
    started = []
    runners = RunnerThreads(2, initializer=lambda: started.append(threading.current_thread()))
    gate, inside, finished = threading.Event(), threading.Semaphore(0), []

    def blocked(i):
        inside.release()
        gate.wait(10)
        finished.append(i)

    for i in range(3):
        runners.submit(blocked, i)
    assert inside.acquire(timeout=10) and inside.acquire(timeout=10)  # two run at once
    assert not inside.acquire(timeout=0.2)  # the third waits for a free thread
    gate.set()
    assert inside.acquire(timeout=10)
    deadline = time.monotonic() + 10
    while len(finished) < 3 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert sorted(finished) == [0, 1, 2] and len(started) == 2


def _capture(captures, name, flow_run_id=None, text=None):
    folder = captures / name
    folder.mkdir(parents=True)
    doc = {"status": "ok", "served": {"flow_run_id": flow_run_id}} if flow_run_id else {"status": "ok"}
    (folder / "registration.json").write_text(text if text is not None else json.dumps(doc))
    return folder


def test_the_capture_a_killed_run_had_written_is_found_by_its_run(tmp_path):
    # serve SIGKILLed while the run published its artifacts: the restart said "no capture folder was
    # written" beside the complete capture folder, and a retry made a second one
    captures = tmp_path / "captures"
    _capture(captures, "in-process")  # not served
    _capture(captures, "other-run", "11111111-fd25-4911-985d-70e3a552a828")
    _capture(captures, "broken", text="{")
    _capture(captures, f".killed-mid.partial-{RUN}", RUN)  # a partial folder is never a capture
    assert served_capture(captures, RUN) is None
    written = _capture(captures, "killed-mid", RUN)
    assert served_capture(captures, RUN) == written
    assert str(written) in CRASH_AFTER_WRITE_MESSAGE.format(folder=written)


def test_no_captures_folder_is_no_capture(tmp_path):
    assert served_capture(tmp_path / "missing" / "captures", RUN) is None
