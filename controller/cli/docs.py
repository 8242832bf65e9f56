"""`powderbot docs stamp|regenerate`: the simulated lab's figures and tables under docs/, kept current.

Each generated section of a doc carries the stamp of its target's physics inputs as they were when it was
made (controller/research/stamps.py); `regenerate` reruns the commands behind the sections
(controller/research/regenerate.py) and stamps them.
See docs/regenerate.md.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from powderbot.controller.cli.common import json_parent, use
from powderbot.controller.cli.exit_codes import EXIT_FAILED, EXIT_OK

if TYPE_CHECKING:  # the CLI's start-up imports only argparse; each command imports what it runs
    from powderbot.controller.research.regenerate import Target


def _target_names() -> list[str]:
    from powderbot.controller.research.regenerate import TARGETS

    return [t.name for t in TARGETS]


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    docs = subparsers.add_parser("docs", help="the simulated lab's figures and tables in docs/, and their stamps")
    sub = docs.add_subparsers(dest="docs_command", metavar="WHAT", required=True)

    stamp = sub.add_parser(
        "stamp", help="print each doc target's physics stamp of this code, and the inputs it is made of"
    )
    use(stamp, json_parent(help="print each target's stamp and inputs, and each input's SHA-256, as one JSON object"))
    stamp.set_defaults(func=_run_stamp)

    regen = sub.add_parser(
        "regenerate",
        help="rerun the commands behind every simulated-lab figure and table under docs/ and stamp them",
        description="Rerun, in the source checkout, the experiment and benchmark commands behind each "
        "simulated-lab section of docs/, write what they print into the section's generated block, and "
        "write the stamp of its target's physics inputs into it. Hours for all of them on two cores: --list shows each "
        "target's estimate. Stops at the first failing command; what it printed is in --log-dir.",
    )
    regen.add_argument(
        "--only",
        nargs="+",
        action="extend",
        choices=_target_names(),
        default=None,
        metavar="NAME",
        help="regenerate these targets only, in the order of --list (default: all)",
    )
    regen.add_argument(
        "--list", action="store_true", help="list the targets, their docs, estimates and stamps; run nothing"
    )
    regen.add_argument(
        "--checkout",
        type=Path,
        default=None,
        metavar="DIR",
        help="source checkout whose docs/ to regenerate (default: the one powderbot runs from)",
    )
    regen.add_argument(
        "--log-dir", type=Path, default=Path("out/docs/logs"), metavar="DIR",
        help="each command's output, relative to the checkout",
    )
    regen.set_defaults(func=_run_regenerate)


def _run_stamp(args: argparse.Namespace) -> int:
    from powderbot.controller.research.regenerate import TARGETS
    from powderbot.controller.research.stamps import physics_inputs

    inputs = physics_inputs()
    chosen = {target.name: inputs.select(target.inputs) for target in TARGETS}
    stamps = {target.name: inputs.stamp(target.inputs) for target in TARGETS}
    if args.json:
        targets = {name: {"stamp": stamps[name], "inputs": sorted(chosen[name])} for name in stamps}
        print(json.dumps({"targets": targets, "inputs": dict(sorted(inputs.digests.items()))}, indent=2))
        return EXIT_OK
    width = max(len(name) for name in stamps)
    for target in TARGETS:
        print(f"{target.name:<{width}}  {stamps[target.name]}  {', '.join(target.inputs)}")
    print("\ninputs (SHA-256), and the targets that read them:")
    for label in sorted(inputs.digests):
        readers = [name for name in stamps if label in chosen[name]]
        print(f"  {label}  {inputs.digests[label][:12]}  {len(readers)} target(s)")
    return EXIT_OK


def _run_regenerate(args: argparse.Namespace) -> int:
    from powderbot.controller.research import regenerate as rg
    from powderbot.drivers.errors import ConfigError

    root = args.checkout.resolve() if args.checkout is not None else rg.checkout_root()
    if not (root / "docs").is_dir():
        raise ConfigError(f"{root}: no docs/ folder: give the source checkout with --checkout")
    wanted = set(args.only or _target_names())
    targets = [t for t in rg.TARGETS if t.name in wanted]
    if args.list:
        _print_list(targets, root)
        return EXIT_OK
    log_dir = args.log_dir if args.log_dir.is_absolute() else root / args.log_dir
    try:
        rg.regenerate(targets, root, log_dir=log_dir)
    except rg.RegenerationFailed as exc:
        print(f"powderbot docs regenerate: {exc}", file=sys.stderr)
        return EXIT_FAILED
    if wanted & rg.STALE_TARGETS:
        done = ", ".join(sorted(wanted & rg.STALE_TARGETS))
        print(f"now take {done} out of STALE_TARGETS in controller/research/regenerate.py")
    return EXIT_OK


def _print_list(targets: Sequence[Target], root: Path) -> None:
    from powderbot.controller.research.regenerate import STALE_TARGETS, stamps_in, target_stamp
    from powderbot.controller.research.stamps import physics_inputs

    inputs = physics_inputs()
    for target in targets:
        minutes = target.estimate_s / 60
        current = target_stamp(target, inputs)
        print(f"\n{target.name}: {target.what}")
        print(f"  about {minutes:.0f} min" if minutes >= 2 else f"  about {target.estimate_s:.0f} s", end="")
        print(f" ({target.estimate_note})")
        print(f"  stamp of this code: {current} (inputs: {', '.join(target.inputs)})")
        for doc in dict.fromkeys(place.doc for place in target.places):
            path = root / doc
            found = [s for _, s, name in stamps_in(path.read_text()) if name == target.name] if path.exists() else []
            states = [_state(s, current, target.name in STALE_TARGETS) for s in found]
            print(f"  {doc}: {', '.join(states) or 'no stamp'}")
        for step in target.steps:
            print(f"  $ {step.text}")
    print(f"\nin all about {sum(t.estimate_s for t in targets) / 3600:.1f} h on two busy cores")


def _state(stamp: str, current: str, listed_stale: bool) -> str:
    from powderbot.controller.research.stamps import STALE_MARKER

    if stamp == current:
        return "current"
    if stamp == STALE_MARKER:
        return "stale (listed in STALE_TARGETS)" if listed_stale else "stale, but not listed in STALE_TARGETS"
    return f"made on other inputs ({stamp})"
