"""`powderbot replay DIR`: re-run the controller against a recorded session and show what it did.

Exit 0 when every command matched the session and the result is the recorded one; 1 on a
divergence (the diff names the step); 2 when the session cannot be read.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from powderbot.controller.cli.common import json_parent, use
from powderbot.controller.cli.exit_codes import EXIT_FAILED, EXIT_OK
from powderbot.drivers.errors import ConfigError
from powderbot.statecharts.diagram import FORMATS, Format, render

if TYPE_CHECKING:  # the CLI's start-up imports only argparse; each command imports what it runs
    from powderbot.controller.sessions.replay import ReplayReport


_SUFFIX_FORMAT: dict[str, Format] = {
    ".svg": "svg",
    ".png": "png",
    ".dot": "dot",
    ".gv": "dot",
    ".mmd": "mermaid",
    ".md": "mermaid",
}


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = subparsers.add_parser(
        "replay",
        help="re-run the controller against a recorded session (checks every command)",
        description="Replay a session folder (from `powderbot weigh --record DIR`) on simulated time: the "
        "controller must issue the recorded commands; prints the timeline, the state trace and the result.",
    )
    p.add_argument("session", type=Path, metavar="DIR", help="session folder")
    use(p, json_parent(help='print one JSON object instead of text'))
    p.add_argument(
        "--diagram",
        type=Path,
        default=None,
        metavar="OUT",
        help=f"draw the statechart with the session's path (format by suffix: {', '.join(sorted(_SUFFIX_FORMAT))})",
    )
    p.add_argument(
        "--lab",
        type=Path,
        default=None,
        help="replay with this lab file instead of the recorded config (to test a change)",
    )
    p.add_argument("--policy", default=None, help="replay with this policy spec instead of the recorded one")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from powderbot.controller.lab.config import load_lab
    from powderbot.controller.lab.logs import configure_logging
    from powderbot.controller.policies import load_policy
    from powderbot.controller.sessions.replay import ResultMismatch, replay
    from powderbot.drivers.replay.replay import ReplayDivergence
    from powderbot.drivers.replay.session import Session

    configure_logging(json=False, level="ERROR")
    try:
        session = Session.load(args.session)
        lab = load_lab(args.lab) if args.lab is not None else None
        policy = load_policy(args.policy) if args.policy is not None else None
        report = replay(session, lab=lab, policy=policy)
    except (ReplayDivergence, ResultMismatch) as exc:
        if args.json:
            detail = exc.to_dict() if isinstance(exc, ReplayDivergence) else {"result": exc.difference.describe()}
            print(json.dumps({"session": str(args.session), "identical": False, "divergence": detail}))
        else:
            print(str(exc), file=sys.stderr)
        return EXIT_FAILED
    if args.diagram is not None:
        _draw(args.diagram, report)
    if args.json:
        print(json.dumps({"identical": True, **report.to_dict()}))
    else:
        _print(report)
    return EXIT_OK


def _draw(out: Path, report: ReplayReport) -> None:
    fmt = _SUFFIX_FORMAT.get(out.suffix.lower())
    if fmt is None or fmt not in FORMATS:
        raise ConfigError(f"--diagram {out}: unknown suffix; use one of {', '.join(sorted(_SUFFIX_FORMAT))}")
    path = ["off", "idle", *report.result.state_trace]
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_bytes(render(fmt, path=path, active=path[-1]))
    except OSError as exc:
        raise ConfigError(f"--diagram {out}: cannot write it: {exc.strerror or exc}") from None


def _print(report: ReplayReport) -> None:
    m = report.session.manifest
    job = m["request"]
    print(
        f"session {report.session.path}: {job['material']} {job['target_mg']:g} mg, mode {job['mode']}, "
        f"recorded {m.get('created_utc', '?')} with powderbot {m.get('powderbot')}"
    )
    print("timeline (robot time):")
    for entry in report.timeline:
        indent = "    " if entry.kind == "call" else "  "
        print(f"{entry.t_s:9.3f} s{indent}{entry.text}")
    print("state trace: " + " → ".join(report.result.state_trace))
    r = report.result
    final = "—" if r.final_mg is None else f"{r.final_mg:.1f} mg"
    print(
        f"result: {r.outcome.value}, final {final}, {len(r.scoop_attempts)} scoop attempt(s), "
        f"{len(r.dispense_steps)} dispense step(s){', reason: ' + r.reason if r.reason else ''}"
    )
    print(f"replayed {report.calls_replayed} calls: identical to the session ({report.wall_s * 1000:.0f} ms)")
