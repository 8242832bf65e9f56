"""`powderbot statechart`: draw the weighing statechart from the declaration the controller runs."""

from __future__ import annotations

import argparse
import sys

from powderbot.controller.cli.common import output_file
from powderbot.drivers.errors import ConfigError
from powderbot.statecharts.diagram import FORMATS, Format, render

_TEXT_FORMATS = {"mermaid", "dot", "svg"}


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "statechart",
        help="draw the weighing statechart (mermaid, dot, svg, png)",
        description="Render the statechart the controller runs; text formats go to stdout without --out.",
    )
    parser.add_argument("--format", choices=FORMATS, default="mermaid", help="output format (default mermaid)")
    parser.add_argument("--out", type=output_file, default=None, metavar="FILE", help="write to FILE instead of stdout")
    parser.add_argument(
        "--active",
        default=None,
        metavar="STATE",
        help="highlight STATE: a full nested name (execute_scoopLoop_measure) or a leaf's own (measure)",
    )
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
    active = None if args.active is None else resolve_state(args.active)
    try:
        data = render(fmt, active=active, path=[resolve_state(s) for s in path])
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    if args.out is None:
        sys.stdout.write(data.decode())
    else:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_bytes(data)
        marked = f", {active} highlighted" if active else ""
        print(f"wrote the weighing statechart as {fmt} to {args.out} ({len(data):,} bytes{marked})")
    return 0


def resolve_state(name: str) -> str:
    """A full nested state name, from itself or from a leaf's own name when only one state has it."""
    from powderbot.statecharts.weighing import WEIGHING

    known = WEIGHING.state_names()
    if name in known:
        return name
    matches = [s for s in known if s.rsplit("_", 1)[-1] == name]
    if len(matches) == 1:
        return matches[0]
    if matches:
        raise ConfigError(f"--active {name!r} names several states: {', '.join(matches)}; give the full name")
    raise ConfigError(f"no state {name!r} in the weighing statechart; states: {', '.join(sorted(known))}")
