"""`powderbot statechart`: draw the weighing statechart from the declaration the controller runs."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from powderbot.drivers.errors import ConfigError
from powderbot.statecharts.diagram import FORMATS, Format, render

_TEXT_FORMATS = {"mermaid", "dot", "svg"}


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "statechart",
        help="draw the weighing statechart (mermaid, dot, svg, png)",
        description="Render the statechart the controller runs; text formats go to stdout without --out.",
    )
    parser.add_argument("--format", choices=FORMATS, default="mermaid", help="output format (default mermaid)")
    parser.add_argument("--out", type=Path, default=None, help="write to FILE instead of stdout")
    parser.add_argument("--active", default=None, metavar="STATE", help="highlight STATE (full nested name)")
    parser.add_argument(
        "--path",
        default="",
        metavar="S1,S2,...",
        help="highlight the visited states (and, in graphviz formats, edges) of a replay, comma-separated",
    )
    parser.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    fmt: Format = args.format
    path = [s for s in args.path.split(",") if s]
    if args.out is None and fmt not in _TEXT_FORMATS:
        raise ConfigError(f"--format {fmt} is binary: give --out FILE")
    try:
        data = render(fmt, active=args.active, path=path)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    if args.out is None:
        sys.stdout.write(data.decode())
    else:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_bytes(data)
    return 0
