"""``ralpmr phantom``: help text and one-line errors (no phantom is generated here)."""

from __future__ import annotations

import os

import pytest

from ralpmr.cli.main import main


def test_help_explains_the_output(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["phantom", "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for word in ("OUT_DIR", "truth.json", "depth_left.npy", "rtstruct.dcm", "--seed", "--force"):
        assert word in out


def test_missing_parent_is_one_line_error(tmp_path, capsys):
    rc = main(["phantom", str(tmp_path / "no" / "such" / "dir")])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and len(err.splitlines()) == 1
    assert "parent folder does not exist" in err and str(tmp_path / "no" / "such") in err


def test_refuses_to_overwrite_a_case(tmp_path, capsys):
    (tmp_path / "case").mkdir()
    (tmp_path / "case" / "calibration.json").write_text("{}")
    rc = main(["phantom", str(tmp_path)])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and "--force" in err and len(err.splitlines()) == 1
    assert (tmp_path / "case" / "calibration.json").read_text() == "{}"


@pytest.mark.skipif(os.geteuid() == 0, reason="root can write anywhere")
def test_unwritable_out_dir_is_one_line_error(tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        rc = main(["phantom", str(ro / "p")])
    finally:
        ro.chmod(0o700)
    err = capsys.readouterr().err.strip()
    assert rc == 1 and len(err.splitlines()) == 1 and "cannot write" in err


def test_out_dir_that_is_a_file(tmp_path, capsys):
    f = tmp_path / "file.txt"
    f.write_text("x")
    rc = main(["phantom", str(f)])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and "not a folder" in err and len(err.splitlines()) == 1


def test_bad_pairs_value(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:  # a usage error since the option's type checks its range
        main(["phantom", str(tmp_path / "p"), "--pairs", "-1"])
    assert exc.value.code == 2 and "argument --pairs" in capsys.readouterr().err


def test_a_failed_write_is_one_line_without_pydicom_traceback_and_leaves_nothing(tmp_path):
    # before (ulimit -f): "cannot write the phantom (With tag (3006,0039) got exception: [Errno 27]
    # File too large Traceback (most recent call last): File …)", and an empty OUT folder was left
    import resource
    import subprocess
    import sys
    from pathlib import Path

    def limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (300_000, 300_000))

    repo = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(repo / "src"), os.environ.get("PYTHONPATH", "")])}
    out = tmp_path / "p"
    p = subprocess.run([sys.executable, "-m", "ralpmr", "phantom", str(out), "--seed", "2"], capture_output=True,
                       text=True, env=env, timeout=300, preexec_fn=limit)
    assert p.returncode == 1
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in p.stderr, p.stderr
    assert f"{out}: cannot write the phantom (File too large); nothing was saved" in lines[0]
    assert not out.exists()
