"""Robot time per dose and its error, per powder: today's method beside issue 18's, in one process.

Single doses: the seven powders at 15 and 20 mg, `--seeds` seeds each, on simulated time. "today"
runs the lab with `LabConfig.baseline()` (fixed-gap fill sampling, one velocity, tare at the vial,
no warm start, no top-up); "now" runs the lab as shipped, with the job memory of this run (each
powder's first job starts cold, later ones from its last accepted θ, D). Batched: 8 vials of 15 mg,
today as 8 separate jobs, now as one batch job. Robot time per dose of a batch = its total / vials.

Ablation (`--ablate FLAG`, repeatable; `a+b` reverts several at once, `all` each in turn): "now"
with that issue-18 setting set back to what `LabConfig.baseline()` has, single doses only, to find
which saving costs accuracy. FLAG is `sampling` ([fill]) or a `[throughput]` field.

Run: python bench/bench_throughput.py [--seeds N] [--quick] [--powders a,b] [--ablate FLAG ...]
"""

from __future__ import annotations

import argparse
import statistics
from collections import defaultdict
from typing import Any

from powderbot.controller.controller import WeighingController
from powderbot.controller.events import EventBus
from powderbot.controller.lab.config import LabConfig, ThroughputConfig, load_lab
from powderbot.controller.lab.devices import build_devices
from powderbot.controller.lab.logs import configure_logging
from powderbot.controller.policies import load_policy
from powderbot.controller.results import JobRequest, JobResult
from powderbot.controller.scoop_memory import learned_start
from powderbot.controller.scoop_planner import build_scoop_planner
from powderbot.drivers.clock import LoopClock, run_fast
from powderbot.drivers.lab.materials import builtin_library

POWDERS = ("SiO2", "sugar", "NaCl", "semolina", "NaHCO3", "pectin", "flour")
ABLATABLE = ("sampling", *ThroughputConfig.model_fields)
STAGES = ("load_container", "grasp_tool", "scoop_loop", "transfer", "dispense", "unload")


async def _jobs(
    lab: LabConfig, material: str, seed: int, targets: list[float], memory: list[dict[str, Any]], batch: bool
) -> list[JobResult]:
    """Run `targets` on one simulated lab: one job each, or one batch job (one vial each)."""
    powder = builtin_library().get(material)
    devices = build_devices(lab, powder, LoopClock(), seed=seed)
    planner = build_scoop_planner(lab, powder, devices, seed)  # the lab file's planner, as `weigh` runs it
    controller = WeighingController(
        lab, devices, load_policy(lab.dispense.policy_model), EventBus(log_events=False), scoop_planner=planner
    )
    start = learned_start(memory, material, lab.scoop) if lab.throughput.warm_start else None
    try:
        if batch:
            requests = [JobRequest(material, t) for t in targets]
            results = (await controller.run_batch(requests, start=start)).results
        else:
            results = [await controller.run_job(JobRequest(material, targets[0]), start=start)]
    finally:
        await devices.close()
    memory.extend({"result": r.to_dict()} for r in results)
    return results


def ablated(lab: LabConfig, flags: list[str]) -> LabConfig:
    """`lab` with each of `flags` set back to its value in `lab.baseline()`, the rest as shipped."""
    base = lab.baseline()
    fill, throughput = lab.fill, lab.throughput
    for flag in flags:
        if flag == "sampling":
            fill = fill.model_copy(update={"sampling": base.fill.sampling})
        elif flag in ThroughputConfig.model_fields:
            throughput = throughput.model_copy(update={flag: getattr(base.throughput, flag)})
        else:
            raise ValueError(f"unknown --ablate flag {flag!r}: choose from {', '.join(ABLATABLE)}, or all")
    out = lab.model_copy(update={"fill": fill, "throughput": throughput})
    out.source = lab.source
    return out


def _ablations(values: list[str]) -> list[list[str]]:
    """`--ablate` values as lists of flags: `all` expands to each flag alone, `a+b` is one combination."""
    runs: list[list[str]] = []
    for value in values:
        if value == "all":
            runs.extend([f] for f in ABLATABLE)
        else:
            runs.append([f.strip() for f in value.split("+") if f.strip()])
    return runs


def _row(results: list[JobResult]) -> dict[str, float]:
    doses = len(results)
    stages = defaultdict(float)
    for r in results:
        for k, v in r.durations_s.items():
            stages[k] += v / doses
    errors = [abs(r.error_mg) for r in results if r.error_mg is not None]
    return {
        "per_dose_s": sum(r.total_s for r in results) / doses,
        "abs_error_mg": statistics.fmean(errors) if errors else float("nan"),
        "ok": sum(r.within_tolerance for r in results) / doses,
        **{k: stages.get(k, 0.0) for k in STAGES},
    }


def _print(title: str, table: dict[str, dict[str, dict[str, float]]]) -> None:
    print(title)
    head = "  ".join(f"{s[:8]:>8s}" for s in STAGES)
    width = max(5, *(len(run) for runs in table.values() for run in runs))
    print(f"  {'powder':9s} {'run':{width}s} {'s/dose':>7s} {'|err|mg':>7s} {'ok':>5s}  {head}")
    for powder, runs in table.items():
        for run, row in runs.items():
            stages = "  ".join(f"{row[s]:8.1f}" for s in STAGES)
            print(
                f"  {powder:9s} {run:{width}s} {row['per_dose_s']:7.1f} {row['abs_error_mg']:7.2f} "
                f"{row['ok']:5.0%}  {stages}"
            )
    for run in next(iter(table.values())):
        rows = [runs[run] for runs in table.values()]
        print(
            f"  {'mean':9s} {run:{width}s} {statistics.fmean(r['per_dose_s'] for r in rows):7.1f} "
            f"{statistics.fmean(r['abs_error_mg'] for r in rows):7.2f} {statistics.fmean(r['ok'] for r in rows):5.0%}"
        )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=2, help="seeds per powder and target (single doses)")
    parser.add_argument("--first-seed", type=int, default=1, help="first seed of the single doses (fresh seeds: > 1)")
    parser.add_argument("--quick", action="store_true", help="three powders, one seed, 4 vials")
    parser.add_argument("--powders", help=f"comma-separated subset of {','.join(POWDERS)}")
    parser.add_argument(
        "--ablate",
        action="append",
        default=[],
        metavar="FLAG",
        help=f"also run now with FLAG back at today's value (single doses only): {', '.join(ABLATABLE)}, a+b, all",
    )
    args = parser.parse_args(argv)
    if args.seeds < 1:
        parser.error(f"--seeds must be at least 1, got {args.seeds}")
    powders = POWDERS[:3] if args.quick else POWDERS
    if args.powders:
        powders = tuple(p.strip() for p in args.powders.split(",") if p.strip())
        unknown = [p for p in powders if p not in POWDERS]
        if unknown or not powders:
            named = ", ".join(unknown) or "(none given)"
            parser.error(f"--powders: unknown powder(s) {named}; choose from {', '.join(POWDERS)}")
    configure_logging(json=False, level="ERROR")
    lab = load_lab()
    labs = {"today": lab.baseline(), "now": lab}
    for flags in _ablations(args.ablate):
        try:
            labs["now-" + "+".join(flags)] = ablated(lab, flags)
        except ValueError as exc:
            parser.error(str(exc))
    seeds = range(args.first_seed, args.first_seed + (1 if args.quick else args.seeds))
    vials = 4 if args.quick else 8

    single: dict[str, dict[str, dict[str, float]]] = {}
    batched: dict[str, dict[str, dict[str, float]]] = {}
    for powder in powders:
        single[powder], batched[powder] = {}, {}
        for run, run_lab in labs.items():
            memory: list[dict[str, Any]] = []
            results = [
                r
                for seed in seeds
                for target in (15.0, 20.0)
                for r in run_fast(_jobs(run_lab, powder, seed, [target], memory, batch=False))
            ]
            single[powder][run] = _row(results)
            if args.ablate:
                continue
            targets = [15.0] * vials
            if run == "today":  # today: every vial is its own job, each paying the whole trip
                results = [
                    r for i in range(vials) for r in run_fast(_jobs(run_lab, powder, 100 + i, [15.0], [], False))
                ]
            else:
                results = run_fast(_jobs(run_lab, powder, 100, targets, memory, batch=True))
            batched[powder][run] = _row(results)
    span = f"seeds {seeds.start}-{seeds.stop - 1}"
    _print(f"single doses, 15 and 20 mg × {span}: robot time per dose (s), stages per dose (s)", single)
    if args.ablate:
        return
    print()
    _print(f"{vials} vials of 15 mg: today {vials} jobs, now one batch job (robot s per dose)", batched)


if __name__ == "__main__":
    main()
