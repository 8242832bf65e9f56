"""Robustness: the Tables 2–3 grid as whole weighings on worlds the dispensing policy never saw.

Each job is one weighing through `WeighingController` on a fresh simulated lab, built as
`powderbot weigh` builds it (the lab file's planner, dispensing policy and tolerance), in process.
The world's uncertain constants (`physics.DispenseParams`) differ per world; the container starts
full or at a share of `full_container_mass_g`. Seeds depend on (powder, target, run) only, so every
world and every fill meets the same draws (a paired comparison), and the numbers do not depend on
the number of workers.

Only this harness reads the simulated world (the load on the spatula when dispensing begins,
from the world's log); the controller sees the devices alone.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from powderbot.controller.controller import DispensePolicy, WeighingController
from powderbot.controller.events import EventBus
from powderbot.controller.lab.config import LabConfig
from powderbot.controller.lab.devices import build_devices
from powderbot.controller.policies import load_policy
from powderbot.controller.research.experiments.runner import run_tasks, task_seed
from powderbot.controller.research.experiments.tables import markdown_table
from powderbot.controller.results import JobRequest, JobResult, Outcome
from powderbot.controller.scoop_planner import build_scoop_planner
from powderbot.drivers.clock import LoopClock, run_fast
from powderbot.drivers.lab.materials import Material
from powderbot.drivers.sim import physics
from powderbot.drivers.sim.world import WorldEvent, full_container_mass_g

TARGETS_MG = (15.0, 20.0)  # Tables 2 and 3
RUNS = 10
MODE = "adaptive-dual"
FILLS = (1.0, 0.3)  # share of a full container at the job's start


@dataclass(frozen=True)
class RobustWorld:
    """A named set of the dispensing physics' uncertain constants."""

    name: str
    params: physics.DispenseParams
    description: str


# Nominal, and the load and release worlds held out of the policy's training (loads at a third of
# today's scale, near the paper's implied 20–60 mg, and at 1.5×; every release 30 % stronger or weaker).
WORLDS: dict[str, RobustWorld] = {
    w.name: w
    for w in (
        RobustWorld("nominal", physics.DEFAULT_DISPENSE_PARAMS, "today's constants"),
        RobustWorld("light-loads", physics.DispenseParams(carry_scale=1 / 3), "a spoon carries a third as much"),
        RobustWorld("heavy-loads", physics.DispenseParams(carry_scale=1.5), "a spoon carries 1.5× as much"),
        RobustWorld("strong-release", physics.DispenseParams(release_scale=1.3), "every release 30 % stronger"),
        RobustWorld("weak-release", physics.DispenseParams(release_scale=0.7), "every release 30 % weaker"),
    )
}
OUTCOMES = tuple(o.value for o in Outcome)

_policies: dict[tuple[str, Path | None], DispensePolicy] = {}  # one loaded policy per worker process and spec


def parse_worlds(text: str) -> list[RobustWorld]:
    """`all`, or a comma-separated list of names of `WORLDS`, each at most once."""
    if text.strip() == "all":
        return list(WORLDS.values())
    names = [n.strip() for n in text.split(",")]
    unknown = [n for n in names if n not in WORLDS]
    if unknown:
        raise ValueError(f"unknown world {unknown[0]!r}; expected all or a comma-separated list of {','.join(WORLDS)}")
    if len(set(names)) < len(names):
        raise ValueError(f"a world is named twice in {text!r}")
    return [WORLDS[n] for n in names]


def parse_fills(text: str) -> list[float]:
    """`full,30`: each container fill as `full` or a percentage of a full container in (0, 100]."""
    shares = []
    for item in (s.strip() for s in text.split(",")):
        if item == "full":
            shares.append(1.0)
            continue
        try:
            percent = float(item.removesuffix("%"))
        except ValueError:
            raise ValueError(f"fill {item!r}: expected full or a percentage in (0, 100]") from None
        if not (math.isfinite(percent) and 0.0 < percent <= 100.0):
            raise ValueError(f"fill {item!r}: a percentage must lie in (0, 100]")
        shares.append(percent / 100.0)
    if len(set(shares)) < len(shares):
        raise ValueError(f"a fill is named twice in {text!r}")
    return shares


def fill_label(share: float) -> str:
    return "full" if share == 1.0 else f"{100.0 * share:g}%"


@dataclass(frozen=True)
class RobustTask:
    lab: LabConfig
    material: Material
    world: RobustWorld
    fill: float  # share of a full container
    target_mg: float
    run: int
    seed: int
    mode: str
    policy: str
    lab_dir: Path | None


def build_tasks(
    lab: LabConfig,
    materials: Sequence[Material],
    worlds: Sequence[RobustWorld],
    fills: Sequence[float],
    *,
    targets: Sequence[float] = TARGETS_MG,
    runs: int = RUNS,
    seed: int = 0,
    mode: str = MODE,
    policy: str | None = None,
    lab_dir: Path | None = None,
) -> list[RobustTask]:
    """worlds × fills × powders × targets × runs; a job's seed is its (powder, target, run)'s alone."""
    if runs < 1:
        raise ValueError(f"runs must be at least 1, got {runs}")
    spec = policy or lab.dispense.policy_model
    return [
        RobustTask(lab, m, w, f, float(t), k + 1, task_seed(seed, "robustness", m.name, int(t * 1000), k), mode, spec,
                   lab_dir)
        for w in worlds
        for f in fills
        for m in materials
        for t in targets
        for k in range(runs)
    ]


def handed_over_mg(events: Sequence[WorldEvent]) -> float | None:
    """The spatula's true load when the first powder reached the vial: the last stroke's mass, less
    what fell elsewhere since (back into the container, or spilled). None before any stroke.

    Read from the simulated world's own log by this harness; the controller never sees it."""
    load: float | None = None
    for event in events:
        if event.kind == "scoop":
            load = float(event.detail["mass_mg"])
        elif load is not None and "released_mg" in event.detail:
            if event.detail["into"] == "vial":
                return load
            load -= float(event.detail["released_mg"])
    return load


def _policy(spec: str, lab_dir: Path | None) -> DispensePolicy:
    if (spec, lab_dir) not in _policies:
        _policies[(spec, lab_dir)] = load_policy(spec, lab_dir)
    return _policies[(spec, lab_dir)]


async def _weigh(task: RobustTask) -> tuple[JobResult, float | None, float | None, float]:
    """One job as `powderbot weigh` runs it; returns it, the load handed over, the accepted scoop's
    mass (the world's last stroke) and the container's grams at the start."""
    lab, material = task.lab, task.material
    container_g = full_container_mass_g(lab, material) * task.fill
    devices = build_devices(
        lab,
        material,
        LoopClock(),
        seed=task.seed,
        container_mass_g=None if task.fill == 1.0 else container_g,
        physics_params=task.world.params,
    )
    if devices.sim is None:
        raise ValueError("the robustness experiment runs on the simulated lab only (all [devices] 'sim')")
    world = devices.sim.world
    container_g = world.container_mass_mg / 1000.0
    events = EventBus(None, log_events=False)
    planner = build_scoop_planner(lab, material, devices, task.seed, task.lab_dir)
    controller = WeighingController(lab, devices, _policy(task.policy, task.lab_dir), events, scoop_planner=planner)
    request = JobRequest(material=material.name, target_mg=task.target_mg, mode=task.mode, seed=task.seed)
    try:
        result = await controller.run_job(request)
    finally:
        await devices.close()
    scoops = [e for e in world.events if e.kind == "scoop"]
    scooped = float(scoops[-1].detail["mass_mg"]) if scoops else None
    load = handed_over_mg(world.events) if result.dispense_steps else None
    return result, load, scooped, container_g


def run_job(task: RobustTask) -> dict[str, Any]:
    """One weighing as a row (error 0 − target when nothing reached the vial)."""
    result, load, scooped, container_g = run_fast(_weigh(task))
    final = result.final_mg if result.final_mg is not None else 0.0
    error = final - task.target_mg
    return {
        "world": task.world.name,
        "fill": fill_label(task.fill),
        "powder": task.material.name,
        "target_mg": task.target_mg,
        "run": task.run,
        "seed": task.seed,
        "container_g": container_g,
        "outcome": result.outcome.value,
        "final_mg": final,
        "error_mg": error,
        "abs_error_mg": abs(error),
        "scoop_attempts": len(result.scoop_attempts),
        "load_mg": load,
        "scooped_mg": scooped,
        "dispense_velocity": result.dispense_velocity,
        "dispense_steps": len(result.dispense_steps),
        "robot_time_s": result.total_s,
    }


def run_robustness(tasks: Sequence[RobustTask], *, workers: int = 1, progress: bool = False) -> list[dict[str, Any]]:
    """Every task's row, in task order (whatever the workers' finishing order)."""
    return run_tasks(run_job, tasks, workers=workers, desc="robustness jobs", progress=progress)


def _mean(values: Sequence[float]) -> float | None:
    return float(np.mean(values)) if values else None


def summarise(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """One cell per (world, fill), in the rows' order."""
    cells = []
    for world, fill in dict.fromkeys((r["world"], r["fill"]) for r in rows):
        group = [r for r in rows if (r["world"], r["fill"]) == (world, fill)]
        per_powder = {
            p: float(np.mean([r["abs_error_mg"] for r in group if r["powder"] == p]))
            for p in dict.fromkeys(r["powder"] for r in group)
        }
        worst = max(per_powder, key=lambda p: per_powder[p])
        loads = [r["load_mg"] for r in group if r["load_mg"] is not None]
        outcomes = {o: sum(r["outcome"] == o for r in group) for o in OUTCOMES}
        cells.append(
            {
                "world": world,
                "fill": fill,
                "jobs": len(group),
                "mae_mg": float(np.mean([r["abs_error_mg"] for r in group])),
                "worst_powder": worst,
                "worst_powder_mae_mg": per_powder[worst],
                "within_tolerance": outcomes[Outcome.OK.value] / len(group),
                "scoop_attempts": float(np.mean([r["scoop_attempts"] for r in group])),
                "load_mg": _mean(loads),
                "dispensed_jobs": len(loads),
                "robot_time_s": float(np.mean([r["robot_time_s"] for r in group])),
                "outcomes": outcomes,
                "per_powder_mae_mg": per_powder,
            }
        )
    return cells


def report_json(
    cells: Sequence[dict[str, Any]], tasks: Sequence[RobustTask], *, seed: int, runs: int, planner: str
) -> dict[str, Any]:
    """The machine-readable result: the run's settings, the worlds, one cell per world × fill."""
    first = tasks[0]
    worlds = dict.fromkeys(t.world for t in tasks)
    return {
        "experiment": "robustness",
        "seed": seed,
        "runs": runs,
        "mode": first.mode,
        "policy": first.policy,
        "scoop_planner": planner,
        "tolerance_mg": first.lab.dispense.tolerance_mg,
        "powders": list(dict.fromkeys(t.material.name for t in tasks)),
        "targets_mg": list(dict.fromkeys(t.target_mg for t in tasks)),
        "fills": list(dict.fromkeys(fill_label(t.fill) for t in tasks)),
        "worlds": {
            w.name: {"carry_scale": w.params.carry_scale, "release_scale": w.params.release_scale,
                     "description": w.description}
            for w in worlds
        },
        "cells": list(cells),
    }


def _outcome_counts(outcomes: dict[str, int]) -> str:
    shown = ["ok", "out_of_tolerance", "depleted", "fault"]
    text = " / ".join(str(outcomes[o]) for o in shown)
    return text + (f" (+{outcomes['aborted']} aborted)" if outcomes.get("aborted") else "")


def table_markdown(cells: Sequence[dict[str, Any]]) -> str:
    """The human table: one row per world × fill."""
    return markdown_table(
        [
            "world",
            "fill",
            "jobs",
            "mean |e| (mg)",
            "worst powder (mg)",
            "within tol.",
            "scoop attempts",
            "load handed over (mg)",
            "robot s/dose",
            "ok / out of tol. / depleted / fault",
        ],
        [
            [
                c["world"],
                c["fill"],
                c["jobs"],
                f"{c['mae_mg']:.2f}",
                f"{c['worst_powder']} {c['worst_powder_mae_mg']:.2f}",
                f"{100.0 * c['within_tolerance']:.0f} %",
                f"{c['scoop_attempts']:.2f}",
                "—" if c["load_mg"] is None else f"{c['load_mg']:.0f}",
                f"{c['robot_time_s']:.0f}",
                _outcome_counts(c["outcomes"]),
            ]
            for c in cells
        ],
    )


# docs/results.md's section on this experiment (`report.write_results` keeps it when regenerating).
ROBUSTNESS_NOTE = """## Robustness: held-out worlds and emptying containers

`powderbot experiment robustness` runs the Tables 2–3 grid (the seven powders × 15 and 20 mg ×
`--runs`, default 10; adaptive-dual with the lab file's scoop planner and dispensing policy) as whole
weighings through the controller on the simulated lab, on each world and each container fill (it is
not part of `experiment all`):

    powderbot experiment robustness [--json] [--runs N] [--worlds nominal,light-loads,...]
        [--fills full,30] [--powders ...] [--target-mg 15 20] [--seed S] [--workers K]

Worlds (`--worlds`, default all): `nominal` (today's constants), `light-loads` and `heavy-loads`
(a stroke carries 1/3 and 1.5× as much: `DispenseParams.carry_scale`), `strong-release` and
`weak-release` (every tilt and shake releases 1.3 and 0.7× as much: `release_scale`). Fills
(`--fills`, default `full,30`): `full`, or a percentage of a full container's mass at the job's
start. A job's seed depends on its powder, target and run only, so every world and fill meets the
same draws; the same seed gives the same numbers with any number of workers. The per-job rows go to
`<out>/robustness/robustness.csv`; `--json` prints the cells as one JSON object.

One row per world × fill:

| column | meaning |
|---|---|
| mean \\|e\\| | mean absolute error of the dose over every job (0 − target when nothing reached the vial) |
| worst powder | the powder with the largest mean absolute error, and that error |
| within tol. | share of jobs that ended `ok` (within the lab file's tolerance, 2 mg) |
| scoop attempts | mean scoop attempts per job (accepted or not) |
| load handed over | mean true load on the spatula as dispensing began (the last stroke's mass less what fell \
elsewhere before the first powder reached the vial), over the jobs that dispensed; the harness reads it from the \
simulated world's log, the controller never does |
| robot s/dose | mean simulated robot time per job, from start to unload |
| ok / out of tol. / depleted / fault | how the jobs ended |

JSON keys: `experiment`, `seed`, `runs`, `mode`, `policy`, `scoop_planner`, `tolerance_mg`,
`powders`, `targets_mg`, `fills`, `worlds` (name → `carry_scale`, `release_scale`,
`description`) and `cells`, each with `world`, `fill`, `jobs`, `mae_mg`, `worst_powder`,
`worst_powder_mae_mg`, `within_tolerance` (a share), `scoop_attempts`, `load_mg` (null when no job
reached dispensing), `dispensed_jobs`, `robot_time_s`, `outcomes` (count per outcome) and
`per_powder_mae_mg`.
"""
