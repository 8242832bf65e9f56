"""The `powderbot` command line: one sub-command module per feature, imported and registered here.

Exit codes: the table in `exit_codes.py` (printed at the end of `powderbot --help`).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from typing import NoReturn

from powderbot.controller.cli import (
    audio,
    camera,
    daemon,
    docs,
    doctor,
    emulate,
    experiments,
    fill,
    policy,
    replay,
    scoopmodel,
    sila,
    sim,
    soak,
    statechart,
    weigh,
)
from powderbot.controller.cli.common import HelpFormatter, finish
from powderbot.controller.cli.exit_codes import EXIT_DEVICE, EXIT_INTERRUPTED, EXIT_OK, EXIT_USAGE, table_text
from powderbot.drivers.errors import DeviceError, PowderbotError

# Each module defines `register(subparsers)`, adding parsers whose `func(args) -> int` runs them.
COMMANDS = [
    sim, weigh, doctor, emulate, fill, camera, policy, statechart, daemon, replay, experiments, sila, audio, scoopmodel,
    soak, docs,
]




class _Parser(argparse.ArgumentParser):
    """Bad usage is one line naming what is wrong (exit 2), not the usage block before it."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="powderbot",
        formatter_class=HelpFormatter,
        description=(
            "Weigh out milligrams of powder with a robot arm: adaptive scooping under visual "
            "feedback, then a learned (FLIP) dispensing policy. Without hardware every command runs "
            "against the simulated lab."
        ),
        epilog=table_text(),
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module in COMMANDS:
        module.register(subparsers)
    finish(parser)  # every command: a description, its defaults shown
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # bad usage (2, one line already printed) or --help (0): a status, as below
        return exc.code if isinstance(exc.code, int) else EXIT_USAGE
    func: Callable[[argparse.Namespace], int] | None = getattr(args, "func", None)
    if func is None:
        parser.print_help()
        return EXIT_USAGE
    from powderbot.controller.lab.logs import configure_logging  # structlog: not needed for --help

    configure_logging(json=False, level="WARNING")  # commands that want more reconfigure it
    try:
        return func(args)
    except PowderbotError as exc:
        print(f"powderbot: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except DeviceError as exc:
        print(f"powderbot: device error: {exc}", file=sys.stderr)
        return EXIT_DEVICE
    except KeyboardInterrupt:
        print("powderbot: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:  # `powderbot jobs | head -1`: the reader left; nothing more to say
        _silence_stdout()
        return EXIT_OK


def _silence_stdout() -> None:
    """After a broken pipe, point stdout at /dev/null so the interpreter's final flush cannot fail."""
    import os

    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError):  # no real stdout (in-process callers): nothing to redirect
        pass


if __name__ == "__main__":
    sys.exit(main())
