"""Entry point of the ``ralpmr`` command.

Each sub-command lives in its own module ``ralpmr.cli.<name>`` exposing
``add_parser(subparsers)``; that module keeps heavy imports inside its ``run``
so ``ralpmr --help`` stays fast.

Exit codes: 0 success; 1 bad input or a failed step (one line on stderr);
2 usage error; 3 the command ran but the registration reported ``failed``;
130 interrupted.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from .. import __version__

#: (command, module) in the order ``--help`` lists them.
COMMANDS = [
    ("demo", "ralpmr.cli.demo"),
    ("phantom", "ralpmr.cli.phantom"),
    ("preop", "ralpmr.cli.preop"),
    ("calibrate", "ralpmr.cli.calibrate"),
    ("reconstruct", "ralpmr.cli.reconstruct"),
    ("register", "ralpmr.cli.register"),
    ("capture", "ralpmr.cli.capture"),
    ("nudge", "ralpmr.cli.nudge"),
    ("calibrate-robot", "ralpmr.cli.calibrate_robot"),
    ("tooltips", "ralpmr.cli.tooltips"),
    ("view", "ralpmr.cli.view"),
    ("serve", "ralpmr.cli.serve"),
    ("reprocess", "ralpmr.cli.reprocess"),
]

EXIT_OK, EXIT_ERROR, EXIT_USAGE, EXIT_REGISTRATION_FAILED, EXIT_INTERRUPTED = 0, 1, 2, 3, 130


def common_parent() -> argparse.ArgumentParser:
    """Options every sub-command accepts (``-v``, ``-q``)."""
    p = argparse.ArgumentParser(add_help=False)
    g = p.add_argument_group("output")
    g.add_argument("-v", "--verbose", action="count", default=0, help="more messages (-v info, -vv debug)")
    g.add_argument("-q", "--quiet", action="store_true", help="no progress bars, errors only")
    return p


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ralpmr",
        description=(
            "Mixed-reality planning for robot-assisted laparoscopic radical prostatectomy: "
            "pre-op MRI shape models, stereo endoscope calibration and reconstruction, "
            "MRI-to-camera registration, glTF scenes, tool-tip AR. Units are mm; "
            "frames are DICOM patient LPS (MRI) and the OpenCV left camera (endoscope)."
        ),
        epilog="Run `ralpmr <command> --help` for a command's options. Exit codes: 0 ok, 1 error, "
        "2 usage, 3 registration failed.",
    )
    parser.add_argument("--version", action="version", version=f"ralpmr {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="<command>")
    parent = common_parent()
    for _name, module in COMMANDS:
        importlib.import_module(module).add_parser(sub, parent)
    return parser


def command_parser(parser: argparse.ArgumentParser, args: argparse.Namespace) -> argparse.ArgumentParser:
    """The parser of the command (and mode) *args* were parsed for, so its usage line and name go with an error."""
    while True:
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        chosen = getattr(args, subs[0].dest, None) if subs else None
        if chosen is None or chosen not in subs[0].choices:
            return parser
        parser = subs[0].choices[chosen]


def main(argv: list[str] | None = None) -> int:
    from .. import log, progress
    from ..errors import RalpmrError, os_error_line
    from . import command_name

    parser = build_parser()
    args, unknown = parser.parse_known_args(argv)
    if unknown:  # argparse names the top-level parser for these; the user typed them to a command
        command_parser(parser, args).error(f"unrecognized arguments: {' '.join(unknown)}")
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_USAGE
    log.configure(getattr(args, "verbose", 0))
    if getattr(args, "quiet", False):
        progress.set_enabled(False)
    prog = command_name(args)
    try:
        rc = args.func(args)
    except RalpmrError as exc:
        # One line even when the message quotes a library's multi-line text (YAML, pydicom, nibabel).
        message = " ".join(line.strip() for line in str(exc).splitlines() if line.strip())
        print(f"{prog}: error: {message}", file=sys.stderr)
        if getattr(args, "verbose", 0) >= 2:
            raise
        return exc.exit_code
    except OSError as exc:  # disk full, permission denied, ...: still one line naming the file
        print(f"{prog}: error: {os_error_line(exc)}", file=sys.stderr)
        if getattr(args, "verbose", 0) >= 2:
            raise
        return EXIT_ERROR
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    return EXIT_OK if rc is None else int(rc)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
