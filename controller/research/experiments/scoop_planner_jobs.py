"""Issue 16's whole-weighing comparison: scoop attempts and robot time per job, the CEM planner
against Algorithm 2 alone (`powderbot scoopmodel jobs`).

Three methods per powder and seed, each job on a fresh simulated lab with a full container:
`algorithm2` (today's lab: the flat bed), `algorithm2-bed` (Algorithm 2 on the carved height-field
bed the planner plans on, so the two differ only in the scoop decision) and `cem` (the planner on
that bed). Same seed, same dispensing policy, same target.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from powderbot.controller.controller import DispensePolicy, WeighingController
from powderbot.controller.events import EventBus
from powderbot.controller.lab.config import LabConfig
from powderbot.controller.lab.devices import build_devices
from powderbot.controller.lab.surface import bed_surface, carve_sim_bed
from powderbot.controller.policies import load_policy
from powderbot.controller.research.experiments.tables import markdown_table
from powderbot.controller.results import JobRequest, Outcome
from powderbot.controller.scoop_planner import ScoopPlanner, onnx_predictor
from powderbot.drivers.clock import LoopClock, run_fast
from powderbot.drivers.lab.materials import Material

METHODS = ("algorithm2", "algorithm2-bed", "cem")


@dataclass
class JobRow:
    material: str
    method: str
    seed: int
    outcome: str
    scoop_attempts: int
    robot_s: float
    scoop_loop_s: float
    error_mg: float | None


async def _one(
    lab: LabConfig, material: Material, method: str, seed: int, target_mg: float, policy: DispensePolicy
) -> JobRow:
    devices = build_devices(lab, material, LoopClock(), seed=seed)
    planner = None
    if method == "cem":
        predict = onnx_predictor(lab.scoop.planner_model, material)
        planner = ScoopPlanner(lab, bed_surface(lab, devices), predict, seed)
    elif method == "algorithm2-bed":
        carve_sim_bed(devices)
    controller = WeighingController(lab, devices, policy, EventBus(log_events=False), scoop_planner=planner)
    try:
        r = await controller.run_job(JobRequest(material.name, target_mg, seed=seed))
    finally:
        await devices.close()
    return JobRow(
        material.name,
        method,
        seed,
        r.outcome.value,
        len(r.scoop_attempts),
        r.total_s,
        r.durations_s.get("scoop_loop", float("nan")),
        r.error_mg,
    )


def run_jobs(
    lab: LabConfig,
    materials: Sequence[Material],
    seeds: Sequence[int],
    target_mg: float,
    methods: Sequence[str] = METHODS,
    progress: bool = True,
) -> dict[str, object]:
    """Every (powder, seed, method) job; per powder and method the mean attempts and robot time."""
    from tqdm import tqdm

    policy = load_policy(lab.dispense.policy_model)
    rows: list[JobRow] = []
    total = len(materials) * len(seeds) * len(methods)
    with tqdm(total=total, desc="jobs", unit="job", disable=not progress) as bar:
        for m in materials:
            for seed in seeds:
                for method in methods:
                    rows.append(run_fast(_one(lab, m, method, seed, target_mg, policy)))
                    bar.update(1)
    return {"target_mg": target_mg, "seeds": list(seeds), "summary": summarise(rows), "jobs": [asdict(r) for r in rows]}


def summarise(rows: Sequence[JobRow]) -> list[dict[str, object]]:
    out = []
    keys = sorted({(r.material, r.method) for r in rows}, key=lambda k: (k[0], METHODS.index(k[1])))
    for material, method in keys:
        sel = [r for r in rows if r.material == material and r.method == method]
        errors = [abs(r.error_mg) for r in sel if r.error_mg is not None]
        out.append(
            {
                "material": material,
                "method": method,
                "jobs": len(sel),
                "mean_scoop_attempts": float(np.mean([r.scoop_attempts for r in sel])),
                "mean_robot_s": float(np.mean([r.robot_s for r in sel])),
                "mean_scoop_loop_s": float(np.nanmean([r.scoop_loop_s for r in sel])),
                "ok": sum(r.outcome == Outcome.OK.value for r in sel),
                "depleted": sum(r.outcome == Outcome.DEPLETED.value for r in sel),
                "mean_abs_error_mg": float(np.mean(errors)) if errors else None,
            }
        )
    return out


def summary_markdown(summary: Sequence[dict[str, object]]) -> str:
    """The summary as a table a person reads: one row per powder and method, then each method over
    all powders (means weighted by job count, counts summed)."""

    def num(r: dict[str, object], key: str) -> float:
        value = r[key]
        assert isinstance(value, int | float), f"{key}: {value!r}"
        return float(value)

    def row(name: str, method: str, sel: Sequence[dict[str, object]]) -> list[str]:
        jobs = sum(num(r, "jobs") for r in sel)

        def mean(key: str, rows: Sequence[dict[str, object]] = sel) -> float:
            return sum(num(r, key) * num(r, "jobs") for r in rows) / sum(num(r, "jobs") for r in rows)

        with_error = [r for r in sel if r["mean_abs_error_mg"] is not None]
        error = f"{mean('mean_abs_error_mg', with_error):.2f}" if with_error else "–"
        ok, depleted = sum(num(r, "ok") for r in sel), sum(num(r, "depleted") for r in sel)
        return [name, method, f"{jobs:g}", f"{mean('mean_scoop_attempts'):.2f}", f"{mean('mean_robot_s'):.1f}",
                f"{mean('mean_scoop_loop_s'):.1f}", f"{ok:g}/{jobs:g}", f"{depleted:g}", error]

    rows = [row(str(r["material"]), str(r["method"]), [r]) for r in summary]
    rows += [row("all", method, [r for r in summary if r["method"] == method])
             for method in METHODS if any(r["method"] == method for r in summary)]
    header = ["powder", "method", "jobs", "scoop attempts", "robot s", "scoop loop s", "ok", "depleted",
              "mean |error| mg"]
    return markdown_table(header, rows)
