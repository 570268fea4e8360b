"""The warm capture service's runner threads (the service end to end: ``test_flows_integration.py``)."""

import threading
import time

from ralpmr_flows.capture_service import RunnerThreads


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
