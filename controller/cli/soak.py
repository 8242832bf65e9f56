"""`powderbot soak`: many jobs through the real daemon and its HTTP API, with injected faults, audited."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import TYPE_CHECKING

from powderbot.controller.cli.arg_types import positive_int
from powderbot.controller.cli.common import (
    from_schema,
    integer,
    json_parent,
    lab_parent,
    materials_parent,
    number,
    seed_parent,
    use,
)
from powderbot.controller.cli.exit_codes import EXIT_FAILED, EXIT_OK
from powderbot.drivers.errors import ConfigError

if TYPE_CHECKING:  # the CLI's start-up imports only argparse; each command imports what it runs
    pass


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = subparsers.add_parser(
        "soak",
        help="run many jobs through the daemon with injected faults and audit the store",
        description="Runs the daemon in process on the simulated lab (simulated time) behind its HTTP API, "
        "submits --jobs jobs over HTTP, refills and resumes whenever the cell is held, then audits the store: "
        "recorded outcomes and lost records, one terminal status per job, finite numbers, ok only within "
        "tolerance, motions outside the safe zone and while held, events missing or renumbered across "
        "restarts, and faults by cause. Exit 0 only when the audit is clean and every fault was injected.",
    )
    p.add_argument("--jobs", type=positive_int, default=100, help="jobs to run (default 100)")
    p.add_argument(
        "--faults", default="random", help="none, random, or kind=rate,… (kinds: drivers/faults.py; default random)"
    )
    use(p, seed_parent(0, help='seed of the jobs, the lab and the faults'))
    p.add_argument("--speedup", type=from_schema("SimConfig", "speedup"), default=300.0,
    help="simulated seconds per wall second (default 300)",
    )
    p.add_argument("--time-limit-s", type=number(0, 1e7, lo_open=True), default=None,
    help="stop submitting after this many wall seconds",
    )
    p.add_argument(
        "--restarts",
        type=integer(0, 1000),
        default=0,
        help="shut the daemon down and start it again on the same store this many times (default 0)",
    )
    use(p, lab_parent(help='lab file (must be fully simulated)'))
    use(p, materials_parent(help='TOML file with extra [[material]] tables'))
    p.add_argument("--db", type=Path, default=None, help="keep the job store here (default: a temporary file)")
    use(p, json_parent(help='print the report as one JSON object'))
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import asyncio
    import logging

    from powderbot.controller.lab.config import load_lab
    from powderbot.controller.lab.logs import configure_logging
    from powderbot.controller.research.soak import run_soak, table
    from powderbot.drivers.faults import parse_faults
    from powderbot.drivers.lab.materials import library_with

    configure_logging(json=False, level="ERROR")
    logging.getLogger("transitions").setLevel(logging.ERROR)
    lab = load_lab(args.lab)
    if not lab.is_simulated:
        raise ConfigError(f"{lab.source}: a soak runs on the simulated lab only; every [devices] driver must be sim")
    if not 0 < args.speedup <= 100_000:
        raise ConfigError(f"--speedup must be in (0, 100000], got {args.speedup}")
    if not 0 <= args.restarts < args.jobs:
        raise ConfigError(f"--restarts must be in [0, --jobs), got {args.restarts}")
    faults = parse_faults(args.faults, seed=args.seed)
    report = asyncio.run(
        run_soak(
            lab,
            library_with(args.materials),
            args.jobs,
            faults,
            speedup=args.speedup,
            seed=args.seed,
            db=args.db,
            time_limit_s=args.time_limit_s,
            restarts=args.restarts,
        )
    )
    if args.json:
        print(json.dumps(report.to_dict(), allow_nan=False))
    else:
        print(table(report))
        for line in report.lost[:20]:
            print(f"  lost: {line}")
        for line in report.problems[:20]:
            print(f"  audit: {line}")
    return EXIT_OK if report.ok else EXIT_FAILED
