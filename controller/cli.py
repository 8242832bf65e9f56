"""The `powderbot` command line: one sub-command module per feature, registered here.

Exit codes: 0 success; 1 the job ran but missed its tolerance (or a check failed);
2 bad usage or configuration; 3 a device fault; 4 aborted or depleted; 130 interrupted.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Callable, Sequence

from powderbot.controller.errors import PowderbotError
from powderbot.controller.logs import configure_logging
from powderbot.drivers.errors import DeviceError

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_USAGE = 2
EXIT_DEVICE = 3
EXIT_ABORTED = 4
EXIT_INTERRUPTED = 130

# Each module defines `register(subparsers)`, adding parsers whose `func(args) -> int` runs them.
COMMAND_MODULES = [
    "powderbot.controller.cli_sim",
    "powderbot.controller.cli_weigh",
    "powderbot.controller.cli_doctor",
    "powderbot.controller.cli_emulate",
    "powderbot.controller.cli_fill",
    "powderbot.controller.cli_camera",
    "powderbot.controller.cli_policy",
    "powderbot.controller.cli_statechart",
    "powderbot.controller.cli_daemon",
    "powderbot.controller.cli_replay",
    "powderbot.controller.cli_experiments",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="powderbot",
        description=(
            "Weigh out milligrams of powder with a robot arm: adaptive scooping under visual "
            "feedback, then a learned (FLIP) dispensing policy. Without hardware every command runs "
            "against the simulated lab."
        ),
        epilog="Exit codes: 0 ok, 1 out of tolerance/failed check, 2 usage or config error, "
        "3 device fault, 4 aborted or depleted, 130 interrupted.",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module_name in COMMAND_MODULES:
        importlib.import_module(module_name).register(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    func: Callable[[argparse.Namespace], int] | None = getattr(args, "func", None)
    if func is None:
        parser.print_help()
        return EXIT_USAGE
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


if __name__ == "__main__":
    sys.exit(main())
