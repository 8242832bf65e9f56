"""A lab session: many weighing jobs, one after another, on one persistent simulated lab.

The paper-table experiments (grid search, calibration, lighting, end-to-end) give every job or
trial a fresh, full world so that methods meet the same containers (a paired comparison). A
session is what a lab's day looks like instead: one `SimStock` for the whole run, so every job
gets a fresh world and an empty vial but its container starts where the previous job of that
powder left it, and each job draws the next seed of the run's stream. Each row records the seed
and the container's mass at the job's start, which is all `replay_job` needs to run it again.
A job that ends `depleted` leaves the container as it is; with `refill`, the operator then
refills it (the action the depletion alert asks for) before that powder's next job.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TypedDict

from powderbot.controller.controller import DispensePolicy, WeighingController
from powderbot.controller.events import EventBus
from powderbot.controller.lab.config import LabConfig
from powderbot.controller.lab.devices import SimStock, build_devices
from powderbot.controller.modes import Mode
from powderbot.controller.policies import load_policy
from powderbot.controller.research.experiments.tables import Row, markdown_table, write_csv
from powderbot.controller.results import JobRequest, JobResult
from powderbot.controller.scoop_planner import build_scoop_planner
from powderbot.drivers.clock import LoopClock, run_fast
from powderbot.drivers.lab.materials import Material
from powderbot.drivers.sim.world import PowderWorld

DEFAULT_JOBS = 20

_policies: dict[str, DispensePolicy] = {}  # one loaded policy per spec


def _policy(spec: str) -> DispensePolicy:
    if spec not in _policies:
        _policies[spec] = load_policy(spec)
    return _policies[spec]


class SessionRow(TypedDict):
    """One job of a session, a line of session.csv: enough to replay it (seed, starting container)."""

    job: int
    powder: str
    target_mg: float
    mode: str
    seed: int
    refilled_before: bool
    container_g_before: float
    container_g_after: float
    taken_mg: float
    outcome: str
    final_mg: float
    error_mg: float
    scoop_attempts: int
    robot_time_s: float


@dataclass(frozen=True)
class SessionJob:
    """What one job of a session needs to run, or to be replayed."""

    index: int
    material: Material
    target_mg: float
    mode: str
    seed: int
    container_g: float  # the container's mass when the job starts


async def _weigh(lab: LabConfig, job: SessionJob, policy: str) -> tuple[JobResult, PowderWorld]:
    """Run one job on a fresh world whose container holds `job.container_g`; returns the world after."""
    devices = build_devices(lab, job.material, LoopClock(), seed=job.seed, container_mass_g=job.container_g)
    # The lab file's planner for an adaptive job, as `weigh` and the daemon run it.
    planner = build_scoop_planner(lab, job.material, devices, job.seed) if Mode(job.mode).adaptive else None
    events = EventBus(None, log_events=False)
    controller = WeighingController(lab, devices, _policy(policy), events, scoop_planner=planner)
    request = JobRequest(material=job.material.name, target_mg=job.target_mg, mode=job.mode, seed=job.seed)
    try:
        result = await controller.run_job(request)
    finally:
        await devices.close()
    if devices.sim is None:
        raise ValueError("a lab session runs on the simulated lab only (all [devices] 'sim')")
    return result, devices.sim.world


def replay_job(lab: LabConfig, job: SessionJob, policy: str | None = None) -> tuple[JobResult, float]:
    """Run a recorded job again from its seed and starting container; returns it and the grams left."""
    result, world = run_fast(_weigh(lab, job, policy or lab.dispense.policy_model))
    return result, world.container_mass_mg / 1000.0


def run_session(
    lab: LabConfig,
    materials: Sequence[Material],
    out_dir: Path | None,
    *,
    jobs: int = DEFAULT_JOBS,
    targets: Sequence[float] = (15.0, 20.0),
    mode: str = "adaptive-dual",
    seed: int = 0,
    policy: str | None = None,
    container_g: float | None = None,
    refill: bool = False,
) -> tuple[list[SessionRow], list[Path]]:
    """`jobs` jobs in turn (powders round-robin, then targets) on one persistent lab.

    `container_g` starts every container at that mass (the operator's fill; default: full).
    Writes session.csv (one row per job) and session.md when `out_dir` is given.
    """
    if jobs < 1:
        raise ValueError(f"a session needs at least 1 job, got {jobs}")
    if not materials or not targets:
        raise ValueError("a session needs at least one powder and one target")
    spec = policy or lab.dispense.policy_model
    stock = SimStock(lab, seed=seed)
    if container_g is not None:
        for m in materials:
            stock.refill(m, container_g)
    rows: list[SessionRow] = []
    refill_next: set[str] = set()
    for k in range(jobs):
        material = materials[k % len(materials)]
        target = float(targets[(k // len(materials)) % len(targets)])
        refilled = material.name in refill_next
        if refilled:
            stock.refill(material)
            refill_next.discard(material.name)
        job = SessionJob(k + 1, material, target, mode, stock.next_seed(), stock.container_mass_g(material))
        result, world = run_fast(_weigh(lab, job, spec))
        stock.keep(world)  # what was taken out stays out, whatever the outcome
        left_g = stock.container_mass_g(material)
        if refill and result.outcome.value == "depleted":
            refill_next.add(material.name)
        rows.append(_row(job, result, left_g, refilled))
    paths: list[Path] = []
    if out_dir is not None:
        out_dir = Path(out_dir)
        paths = [write_csv(out_dir / "session.csv", rows), _summary_md(rows, out_dir / "session.md", seed, spec)]
    return rows, paths


def _row(job: SessionJob, result: JobResult, left_g: float, refilled: bool) -> SessionRow:
    final = result.final_mg if result.final_mg is not None else 0.0
    return {
        "job": job.index,
        "powder": job.material.name,
        "target_mg": job.target_mg,
        "mode": job.mode,
        "seed": job.seed,
        "refilled_before": refilled,
        "container_g_before": job.container_g,
        "container_g_after": left_g,
        "taken_mg": (job.container_g - left_g) * 1000.0,
        "outcome": result.outcome.value,
        "final_mg": final,
        "error_mg": final - job.target_mg,
        "scoop_attempts": len(result.scoop_attempts),
        "robot_time_s": result.total_s,
    }


def session_job(row: Row, materials: Sequence[Material]) -> SessionJob:
    """The replayable job of a session.csv row (as written, or as read back as strings)."""
    by_name = {m.name: m for m in materials}
    name = str(row["powder"])
    if name not in by_name:
        raise ValueError(f"powder {name!r} of job {row['job']} is not among the materials given")
    return SessionJob(
        int(row["job"]),
        by_name[name],
        float(row["target_mg"]),
        str(row["mode"]),
        int(row["seed"]),
        float(row["container_g_before"]),
    )


def _summary_md(rows: Sequence[Row], path: Path, seed: int, spec: str) -> Path:
    powders = list(dict.fromkeys(r["powder"] for r in rows))
    body = []
    for p in powders:
        group = [r for r in rows if r["powder"] == p]
        body.append(
            [
                p,
                len(group),
                f"{group[0]['container_g_before']:.3f}",
                f"{group[-1]['container_g_after']:.3f}",
                f"{sum(r['taken_mg'] for r in group):.0f}",
                sum(r["outcome"] == "ok" for r in group),
                sum(r["outcome"] == "depleted" for r in group),
                sum(bool(r["refilled_before"]) for r in group),
            ]
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(
        "# A lab session on one persistent simulated lab\n\n"
        f"{len(rows)} jobs in turn, seed {seed}, policy `{spec}`. One `SimStock` for the run: the containers "
        "deplete across jobs, each job draws the next seed (recorded in session.csv with the container's "
        "starting mass, enough to replay it).\n\n"
        + markdown_table(
            [
                "powder",
                "jobs",
                "container at start (g)",
                "container at end (g)",
                "taken (mg)",
                "ok",
                "depleted",
                "refills",
            ],
            body,
        )
    )
    return path
