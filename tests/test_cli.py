"""The CLI's conventions: --help everywhere, one-line errors for bad case folders, exit codes."""

from __future__ import annotations

import subprocess
import sys

import pytest

from ralpmr.cli.main import COMMANDS, build_parser, main


def test_every_listed_command_is_built():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    assert [name for name, _ in COMMANDS] == [n for n in sub.choices]


@pytest.mark.parametrize("name", [n for n, _ in COMMANDS])
def test_help_explains(name, capsys):
    with pytest.raises(SystemExit) as e:
        main([name, "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "usage: ralpmr" in out and len(out) > 200


CASE_COMMANDS = {
    "preop": [],
    "register": ["--points", "x.ply"],
    "capture": ["--left", "l.png", "--right", "r.png"],
    "nudge": ["someid"],
    "reprocess": [],
}


@pytest.mark.parametrize("name", sorted(CASE_COMMANDS))
@pytest.mark.parametrize("kind", ["missing", "empty", "not-a-case"])
def test_bad_case_folder_is_one_line(name, kind, tmp_path, capsys):
    folder = tmp_path / "case"
    if kind != "missing":
        folder.mkdir()
    if kind == "not-a-case":
        (folder / "holiday.jpg").write_bytes(b"x")
    rc = main([name, str(folder), *CASE_COMMANDS[name]])
    err = capsys.readouterr().err.strip()
    assert rc == 1
    assert len(err.splitlines()) == 1 and str(folder) in err and "Traceback" not in err


def test_subprocess_exit_code_and_no_traceback(tmp_path):
    p = subprocess.run(
        [sys.executable, "-m", "ralpmr", "preop", str(tmp_path / "nope")], capture_output=True, text=True
    )
    assert p.returncode == 1
    assert p.stderr.strip().startswith("ralpmr preop: error:") and "Traceback" not in p.stderr


def test_no_command_prints_help(capsys):
    assert main([]) == 2
    assert "<command>" in capsys.readouterr().out


def test_console_figures_are_rounded_and_say_when_there_is_none():
    from ralpmr.cli import console_number

    assert console_number(0.5540443810297092) == "0.55"  # `capture -v` printed all 16 digits
    assert console_number(None) == "n/a"  # a failed registration without a pose has no residual
    assert console_number(1, digits=3) == "1.000"


def _arguments_without_help(parser, path):
    """``"command --option"`` for every argument of *parser* and its subcommands that `--help` leaves unexplained."""
    import argparse

    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _arguments_without_help(sub, f"{path} {name}")
        elif action.help is None:
            yield f"{path} {'/'.join(action.option_strings) or action.metavar or action.dest}"


def _parsers(parser, path):
    """``(path, parser)`` for *parser* and every command and mode under it."""
    import argparse

    yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _parsers(sub, f"{path} {name}")


def test_every_command_and_mode_help_ends_with_an_example():
    # `register`, `capture`, `nudge`, `serve`, `reprocess`, `demo`, `calibrate-robot` and `tooltips` had none
    lacking = [
        path
        for path, p in _parsers(build_parser(), "ralpmr")
        if path != "ralpmr" and "example: ralpmr" not in " ".join(p.format_help().split())  # wrapped anywhere
    ]
    assert lacking == []


def test_every_argument_of_every_command_has_a_help_line():
    # `ralpmr nudge --help` listed CASE, --rotate-deg and --translate-mm without a word about them
    assert list(_arguments_without_help(build_parser(), "ralpmr")) == []


def test_an_error_quoting_multi_line_text_is_still_one_line(tmp_path, monkeypatch, capsys):
    import ralpmr.cli.preop as preop_cli
    from ralpmr.errors import InputDataError

    def fails(args):  # stands in for a library whose message spans lines, e.g. a YAML parser's
        raise InputDataError("not readable (while parsing\n  in line 2\n    ^)", path=tmp_path / "x.yaml")

    monkeypatch.setattr(preop_cli, "run", fails)
    assert main(["preop", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert err == f"ralpmr preop: error: {tmp_path / 'x.yaml'}: not readable (while parsing in line 2 ^)\n"


@pytest.mark.parametrize("name", ["serve", "view"])
def test_a_missing_cases_folder_is_refused_before_any_server_starts(name, tmp_path, capsys):
    missing = tmp_path / "cases-typo"
    assert main([name, "--cases", str(missing), "--port", "0" if name == "view" else "1"]) == 1
    assert capsys.readouterr().err == f"ralpmr {name}: error: {missing}: no such cases folder\n"


@pytest.mark.parametrize("flag", ["--rotate-deg", "--translate-mm"])
def test_a_nudge_by_nan_or_inf_is_a_usage_error_naming_the_flag(flag, tmp_path, capsys):
    # it was exit 1, "translate_mm must be finite numbers, got [np.float64(0.0), …]"
    with pytest.raises(SystemExit) as e:
        main(["nudge", str(tmp_path), "someid", flag, "0", "0", "nan"])
    assert e.value.code == 2
    assert f"argument {flag}: expected a finite number, got 'nan'" in capsys.readouterr().err


@pytest.mark.parametrize("name", ["serve", "view"])
def test_a_cases_path_that_is_a_file_says_so(name, tmp_path, capsys):
    a_file = tmp_path / "left.png"
    a_file.write_bytes(b"x")
    assert main([name, "--cases", str(a_file), "--port", "0" if name == "view" else "1"]) == 1
    assert capsys.readouterr().err == f"ralpmr {name}: error: {a_file}: not a folder (--cases is the folder of case folders)\n"


RECONSTRUCT = ["reconstruct", "--left", "l.png", "--right", "r.png", "--calibration", "c.json", "-o", "o"]
OUT_OF_RANGE = [
    (RECONSTRUCT, "--max-points", "-1"),
    (RECONSTRUCT, "--step", "0"),
    (RECONSTRUCT, "--scale", "3"),
    (RECONSTRUCT, "--block-size", "4"),
    (RECONSTRUCT, "--max-depth-mm", "-5"),
    (["phantom", "out"], "--image-scale", "5"),
    (["phantom", "out"], "--pairs", "-3"),
    (["preop", "case"], "--max-params", "0"),
    (["calibrate", "imgs", "--board", "9x6", "--square-mm", "5"], "--outlier-sigma", "-1"),
    (["register", "case", "--points", "p.ply"], "--central-fraction", "2"),
    (["capture", "case", "--left", "l.png", "--right", "r.png", "--via-server"], "--timeout", "-1"),
    (["nudge", "case", "id"], "--revert", "-1"),
    (["calibrate-robot", "video", "t.csv"], "--max-reprojection", "-1"),
    (["view"], "--port", "99999"),
    (["serve"], "--port", "0"),
    (["serve"], "--settle-s", "nan"),
]


@pytest.mark.parametrize(("argv", "flag", "value"), OUT_OF_RANGE, ids=[f"{a[0]}{f}={v}" for a, f, v in OUT_OF_RANGE])
def test_an_option_out_of_its_range_is_a_usage_error_naming_it(argv, flag, value, capsys):
    # these were exit 1 after loading the inputs (or exit 0: --outlier-sigma -1, --max-depth-mm -5; or a traceback:
    # --max-points -1); a value the option cannot take is a usage error, refused before any work
    with pytest.raises(SystemExit) as e:
        main([*argv, flag, value])
    assert e.value.code == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert f"argument {flag}" in last and repr(value) in last and "expected" in last


def test_number_type_says_what_it_expects():
    import argparse

    from ralpmr.cli import number_type

    fraction = number_type(float, above=0, at_most=1)
    assert fraction("0.4") == 0.4 and fraction("1") == 1.0
    with pytest.raises(argparse.ArgumentTypeError, match=r"expected a number above 0 and at most 1, got '0'"):
        fraction("0")
    block = number_type(int, at_least=1, odd=True)
    assert block("5") == 5
    with pytest.raises(argparse.ArgumentTypeError, match="an odd whole number"):
        block("4")
    with pytest.raises(argparse.ArgumentTypeError, match="a whole number"):
        number_type(int)("2.5")


@pytest.mark.parametrize(
    "argv", [["demo"], ["view"], ["serve"], ["tooltips", "evaluate", "--model", "m", "--data", "d"]]
)
def test_an_unknown_option_is_refused_with_the_commands_own_usage(argv, capsys):
    # `ralpmr demo --no-such-flag` printed `ralpmr`'s usage and "ralpmr: error:", as if no command had been typed
    with pytest.raises(SystemExit) as e:
        main([*argv, "--no-such-flag"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith(f"usage: ralpmr {' '.join(argv[:2] if argv[0] == 'tooltips' else argv[:1])} ")
    assert err.strip().splitlines()[-1].endswith("error: unrecognized arguments: --no-such-flag")


def test_a_command_without_its_mode_is_a_usage_error_on_stderr(capsys):
    # `ralpmr tooltips` printed its help on stdout (exit 2), where `ralpmr calibrate-robot` says what is missing
    for command in ("tooltips", "calibrate-robot"):
        with pytest.raises(SystemExit) as e:
            main([command])
        assert e.value.code == 2
        out, err = capsys.readouterr()
        assert out == "" and err.strip().splitlines()[-1].startswith(f"ralpmr {command}: error: the following")


def test_a_disparity_range_the_wrong_way_round_is_a_usage_error(capsys):
    # it was exit 1 (bad input); no file was wrong, the two options disagree
    rc = main([*RECONSTRUCT, "--min-disparity", "10", "--max-disparity", "5"])
    assert rc == 2
    assert capsys.readouterr().err == (
        "ralpmr reconstruct: error: --max-disparity (5) must be above --min-disparity (10)\n"
    )


def test_a_board_image_without_what_it_needs_is_a_usage_error_naming_all_of_it(tmp_path, capsys):
    # it was exit 1, one missing option at a time, after reading the CSV
    probes = tmp_path / "PROBES.csv"
    probes.write_text("robot_x,robot_y,robot_z,board_col,board_row\n0,0,0,0,0\n")
    rc = main(["calibrate-robot", "probe", str(probes), "--square-mm", "5", "--board-image", "left_00.png"])
    assert rc == 2
    assert capsys.readouterr().err == (
        "ralpmr calibrate-robot probe: error: --board-image needs --calibration C, --board COLSxROWS\n"
    )


OUTPUT_FILE_COMMANDS = [
    ["register", "case", "--points", "p.ply"],
    ["calibrate", "imgs", "--board", "9x6", "--square-mm", "5"],
    ["calibrate-robot", "video", "t.csv"],
    ["tooltips", "train", "--data", "d"],
    ["tooltips", "evaluate", "--model", "m.npz", "--data", "d"],
]


@pytest.mark.parametrize("argv", OUTPUT_FILE_COMMANDS, ids=lambda a: " ".join(a[:2]))
def test_an_output_file_that_is_a_folder_is_refused_before_any_work(argv, tmp_path, capsys):
    # `-o FOLDER` was found only when the result was written ("Is a directory", after the registration,
    # the calibration or minutes of training); now it is the first check, before any input is read
    rc = main([*argv, "-o", str(tmp_path)])
    assert rc == 1
    err = capsys.readouterr().err.strip()
    assert err.endswith(f"error: {tmp_path}: is a folder; -o names the file to write") and len(err.splitlines()) == 1


@pytest.mark.parametrize(
    "argv, out, existing, then",
    [
        (["register", "case", "--points", "p.ply"], "registration.json", "registration.json", "no such case folder"),
        (["register", "case", "--points", "p.ply", "--nonrigid"], "registration.json",
         "registration_prostate_nonrigid.ply", "no such case folder"),
        (["calibrate", "imgs", "--board", "9x6", "--square-mm", "5"], "calibration.json", "calibration.json",
         "calibration image folder not found"),
        (["calibrate", "imgs", "--board", "9x6", "--square-mm", "5"], "calibration.json", "right.yaml",
         "calibration image folder not found"),
        (["calibrate", "imgs", "--board", "9x6", "--square-mm", "5", "--report", "REPORT"], "calibration.json",
         "report.json", "calibration image folder not found"),
    ],
    ids=["register", "register-nonrigid", "calibrate", "calibrate-yaml", "calibrate-report"],
)
def test_an_existing_output_file_is_refused_before_any_work_unless_force(argv, out, existing, then, tmp_path, capsys,
                                                                         monkeypatch):
    # before: `register -o` and `calibrate -o` replaced an earlier result (a colleague's registration, the
    # calibration earlier captures were made with) in silence, as `reconstruct -o` and `phantom` refuse to
    monkeypatch.chdir(tmp_path)  # "case", "imgs" and "p.ply" are not there: past the check, the inputs fail
    (tmp_path / existing).write_text("mine")
    argv = [str(tmp_path / existing) if a == "REPORT" else a for a in argv]
    assert main([*argv, "-o", str(tmp_path / out)]) == 1
    err = capsys.readouterr().err.strip()
    assert err.endswith(f"error: {tmp_path / existing}: already exists; nothing was written (--force replaces it)")
    assert len(err.splitlines()) == 1 and (tmp_path / existing).read_text() == "mine"
    assert main([*argv, "-o", str(tmp_path / out), "--force"]) == 1
    assert then in capsys.readouterr().err and (tmp_path / existing).read_text() == "mine"
