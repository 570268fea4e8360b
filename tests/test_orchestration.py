import time

from ralpmr.orchestration import MriWatcher, api_healthy, free_port, mri_signature


def test_signature_changes_with_files(tmp_path):
    mri = tmp_path / "mri"
    mri.mkdir()
    s0 = mri_signature(mri)
    (mri / "a.dcm").write_bytes(b"x")
    s1 = mri_signature(mri)
    (mri / "a.dcm").write_bytes(b"xy")
    assert len({s0, s1, mri_signature(mri)}) == 3


def test_watcher_debounces_and_fires_once_per_change(tmp_path):
    cases = tmp_path / "cases"
    (cases / "old" / "mri").mkdir(parents=True)
    (cases / "old" / "mri" / "s.dcm").write_bytes(b"1")
    (cases / "old" / "preop").mkdir()
    (cases / "old" / "preop" / "preop.json").write_text("{}")
    fired = []
    w = MriWatcher(cases, fired.append, settle_s=2.0)
    w.prime()
    t = 0.0
    assert w.poll_once(t) == []  # an existing, modelled case does not fire
    new = cases / "new" / "mri"
    new.mkdir(parents=True)
    for i in range(3):  # files still being copied: no trigger while it keeps changing
        (new / f"{i}.dcm").write_bytes(b"x" * (i + 1))
        t += 1.0
        assert w.poll_once(t) == []
    t += 1.0
    assert w.poll_once(t) == []
    t += 2.5
    assert w.poll_once(t) == [cases / "new"]
    t += 5
    assert w.poll_once(t) == []  # once per change
    (cases / "old" / "mri" / "s.dcm").write_bytes(b"changed")
    w.poll_once(t + 1)
    assert w.poll_once(t + 4) == [cases / "old"]
    assert fired == [cases / "new", cases / "old"]


def test_unreachable_server_answers_fast():
    t0 = time.monotonic()
    assert not api_healthy(f"http://127.0.0.1:{free_port()}/api", timeout_s=2)
    assert time.monotonic() - t0 < 3
