"""A soak: the real daemon and its HTTP API, many jobs, injected faults, and an audit of what happened.

`run_soak` starts a `Daemon` on a temporary job store with a simulated lab on simulated time (`SimulatedTime`),
serves the HTTP API on a loopback port, and acts as an operator would over HTTP only: submits the
jobs, and whenever the cell is held, refills a depleted container (`POST /refill`) and resumes
(`POST /resume`). When every job has ended it reads the store back and reports jobs started, jobs
with a recorded outcome, lost records (a started job without one), arm motions outside the safe
zone and arm motions while the cell was held (from the daemon's `arm_motion` audit), and the mix of
outcomes.
"""

from __future__ import annotations

import asyncio
import random
import tempfile
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import aiohttp
from aiohttp import web

from powderbot.controller.lab.config import LabConfig
from powderbot.controller.policies import load_policy
from powderbot.controller.service.api import GUARD, build_app
from powderbot.controller.service.daemon import Daemon
from powderbot.controller.service.loop_lag import LoopLagMonitor
from powderbot.controller.service.store import JobStore
from powderbot.drivers.clock import SimulatedTime
from powderbot.drivers.faults import FaultsConfig
from powderbot.drivers.lab.materials import MaterialLibrary

FINISHED = {"done", "failed", "aborted", "cancelled", "interrupted"}
POLL_S = 0.05


@dataclass
class SoakReport:
    """What a soak found; `ok` when nothing was lost, nothing left the zone, nothing moved while held."""

    jobs_submitted: int = 0
    jobs_started: int = 0
    jobs_with_outcome: int = 0
    lost_records: int = 0
    motions: int = 0
    motions_outside_zone: int = 0
    motions_while_held: int = 0
    holds: int = 0
    resumes: int = 0
    refills: int = 0
    outcomes: dict[str, int] = field(default_factory=dict)
    faults_injected: dict[str, int] = field(default_factory=dict)
    wall_s: float = 0.0
    jobs_per_s: float = 0.0
    lost: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.lost_records == 0 and self.motions_outside_zone == 0 and self.motions_while_held == 0

    def to_dict(self) -> dict[str, Any]:
        return {**{k: v for k, v in self.__dict__.items()}, "ok": self.ok}


async def run_soak(
    lab: LabConfig,
    library: MaterialLibrary,
    jobs: int,
    faults: FaultsConfig,
    *,
    speedup: float = 300.0,
    seed: int = 0,
    db: Path | None = None,
    time_limit_s: float | None = None,
) -> SoakReport:
    """Run `jobs` jobs through the daemon's HTTP API with `faults` injected; audit the store after.

    With `time_limit_s` no job is submitted after that many wall seconds (the report says how many ran)."""
    tmp = None
    if db is None:
        tmp = tempfile.TemporaryDirectory(prefix="powderbot-soak-")
        db = Path(tmp.name) / "soak.sqlite"
    store = JobStore(db, synchronous="NORMAL")
    lab = lab.model_copy(update={"sim": lab.sim.model_copy(update={"seed": seed})})
    daemon = Daemon(lab, store, library, load_policy(lab.dispense.policy_model), SimulatedTime(speedup), faults=faults)
    report = SoakReport()
    rng = random.Random(seed)
    materials = library.names()
    lo, hi = lab.dispense.target_min_mg, min(lab.dispense.target_max_mg, 30.0)
    await daemon.start()
    app = build_app(daemon, token=None, max_body_bytes=lab.daemon.max_body_bytes, lag=LoopLagMonitor())
    runner = web.AppRunner(app, access_log=None, handle_signals=False)
    await runner.setup()
    started = time.monotonic()
    try:
        site = web.TCPSite(runner, "127.0.0.1", 0)
        await site.start()
        host, port = runner.addresses[0][:2]
        app[GUARD].bind(host, port)
        url = f"http://{host}:{port}"
        async with aiohttp.ClientSession(url) as http:
            ids: list[str] = []
            pending: set[str] = set()
            window = 4  # jobs queued ahead of the runner
            while len(ids) < jobs or pending:
                limit_hit = time_limit_s is not None and time.monotonic() - started > time_limit_s
                while len(ids) < jobs and len(pending) < window and not limit_hit:
                    body = {"material": rng.choice(materials), "target_mg": round(rng.uniform(lo, hi), 1)}
                    async with http.post("/jobs", json=body) as r:
                        if r.status != 201:
                            raise RuntimeError(f"POST /jobs {body} answered {r.status}: {await r.text()}")
                        job_id = (await r.json())["id"]
                    ids.append(job_id)
                    pending.add(job_id)
                async with http.get("/state") as r:
                    state = await r.json()
                if state["held"] and state["current_job"] is None:
                    await _operator(http, state, report)
                for job_id in list(pending):
                    async with http.get(f"/jobs/{job_id}") as r:
                        if (await r.json())["status"] in FINISHED:
                            pending.discard(job_id)
                if limit_hit and not pending:
                    break
                await asyncio.sleep(POLL_S)
            report.jobs_submitted = len(ids)
    finally:
        report.wall_s = time.monotonic() - started
        await daemon.stop()
        await runner.cleanup()
    _audit(store, lab, report)
    store.close()
    if tmp is not None:
        tmp.cleanup()
    report.jobs_per_s = report.jobs_started / report.wall_s if report.wall_s > 0 else 0.0
    return report


async def _operator(http: aiohttp.ClientSession, state: dict[str, Any], report: SoakReport) -> None:
    """What the operator does for a held cell: refill a depleted container, then resume."""
    report.holds += 1
    reason = state.get("held_reason", "")
    if "depleted" in reason or "refill" in reason:
        for material, grams in state.get("containers_g", {}).items():
            if grams < 5.0:
                async with http.post("/refill", json={"material": material}) as r:
                    if r.status == 200:
                        report.refills += 1
    async with http.post("/resume", json={}) as r:
        if r.status == 200:
            report.resumes += 1


def _audit(store: JobStore, lab: LabConfig, report: SoakReport) -> None:
    """Read the store back: outcomes, lost records, motions outside the zone or while held."""
    zone = lab.safe_zone
    jobs = store.recent(10**9)
    outcomes: Counter[str] = Counter()
    for job in jobs:
        if job["started_at"] is None and job["status"] in ("queued", "cancelled"):
            continue
        report.jobs_started += 1
        if job["outcome"] is not None and job["status"] in FINISHED:
            report.jobs_with_outcome += 1
            outcomes[job["outcome"]] += 1
        else:
            report.lost.append(f"{job['id']}: status {job['status']}, note {job['note']!r}")
    report.lost_records = report.jobs_started - report.jobs_with_outcome
    report.outcomes = dict(sorted(outcomes.items()))
    held = False
    injected: Counter[str] = Counter()
    after = 0
    while True:
        batch = store.events_after(after, limit=5000)
        if not batch:
            break
        for event in batch:
            kind, data = event["kind"], event["data"]
            if kind == "transition":
                held = data.get("state") == "held"
            elif kind == "arm_motion":
                report.motions += 1
                if held:
                    report.motions_while_held += 1
                to = data.get("to_m")
                if to is not None and not zone.contains(*to):
                    report.motions_outside_zone += 1
            elif kind == "fault":
                reason = str(data.get("reason", ""))
                if "injected" in reason:  # "DeviceFault: sim gripper: …" → "DeviceFault: sim gripper"
                    injected[": ".join(reason.split(": ")[:2])] += 1
        after = batch[-1]["seq"]
    report.faults_injected = dict(injected.most_common())


def table(report: SoakReport) -> str:
    """The report as a Markdown table."""
    rows = [
        ("jobs submitted", report.jobs_submitted),
        ("jobs started", report.jobs_started),
        ("jobs with a recorded outcome", report.jobs_with_outcome),
        ("lost records", report.lost_records),
        ("arm motions audited", report.motions),
        ("motions outside the safe zone", report.motions_outside_zone),
        ("motions while held", report.motions_while_held),
        ("holds handled (refills, resumes)", f"{report.holds} ({report.refills}, {report.resumes})"),
        ("outcomes", ", ".join(f"{k} {v}" for k, v in report.outcomes.items())),
        ("wall time", f"{report.wall_s:.0f} s ({report.jobs_per_s:.2f} jobs/s)"),
    ]
    return "\n".join(["| measure | value |", "|---|---|", *(f"| {k} | {v} |" for k, v in rows)])
