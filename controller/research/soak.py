"""A soak: the real daemon and its HTTP API, many jobs, injected faults, and an audit of what happened.

`run_soak` starts a `Daemon` on a temporary job store with a simulated lab on simulated time (`SimulatedTime`),
serves the HTTP API on a loopback port, and acts as an operator would over HTTP only: submits the
jobs, and whenever the cell is held, refills a depleted container (`POST /refill`) and resumes
(`POST /resume`). With `restarts` it shuts the daemon down and starts a new one on the same store
that many times along the way, as a SIGTERM and a restart would. When every job has ended it reads
the store back and audits it: one recorded outcome and one terminal status per started job, finite
numbers, `ok` only within tolerance (each vial's), no arm motion outside the safe zone or while the
cell was held, every event numbered once in order and none lost or renumbered by a restart, and
every fault of a job accounted for by an injected fault. Faults are broken down by cause.
"""

from __future__ import annotations

import asyncio
import math
import random
import re
import tempfile
import time
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import aiohttp
from aiohttp import web

from powderbot.controller.lab.config import LabConfig
from powderbot.controller.policies import load_policy
from powderbot.controller.service.api import GUARD, build_app
from powderbot.controller.service.daemon import Daemon
from powderbot.controller.service.limits import GuardedRunner
from powderbot.controller.service.loop_lag import LoopLagMonitor
from powderbot.controller.service.store import JobStore
from powderbot.controller.service.wire import Event
from powderbot.drivers.clock import SimulatedTime
from powderbot.drivers.faults import FaultsConfig
from powderbot.drivers.lab.materials import MaterialLibrary

FINISHED = {"done", "failed", "aborted", "cancelled", "interrupted"}
# How a job the daemon's shutdown stopped ends: with `restarts`, the soak itself caused it.
RESTART_INTERRUPTION = "interrupted: the daemon stopped"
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
    faults_by_cause: dict[str, int] = field(default_factory=dict)  # jobs whose outcome is `fault`, by cause
    uninjected_faults: int = 0  # of those, jobs that faulted for a reason no injected fault explains
    terminal_status_errors: int = 0  # started jobs without exactly one terminal `job_status` event
    non_finite_numbers: int = 0  # results with a number missing or not finite where one belongs
    ok_out_of_tolerance: int = 0  # vials reported `ok` with an error beyond their tolerance
    event_seq_errors: int = 0  # events out of order, numbered twice, missing, or renumbered by a restart
    restarts: int = 0
    wall_s: float = 0.0
    jobs_per_s: float = 0.0
    lost: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)  # one line per audit finding (the first 50)

    @property
    def ok(self) -> bool:
        return not any(
            (
                self.lost_records,
                self.motions_outside_zone,
                self.motions_while_held,
                self.uninjected_faults,
                self.terminal_status_errors,
                self.non_finite_numbers,
                self.ok_out_of_tolerance,
                self.event_seq_errors,
            )
        )

    def problem(self, line: str) -> None:
        if len(self.problems) < 50:
            self.problems.append(line)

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
    restarts: int = 0,
) -> SoakReport:
    """Run `jobs` jobs through the daemon's HTTP API with `faults` injected; audit the store after.

    With `time_limit_s` no job is submitted after that many wall seconds (the report says how many
    ran). With `restarts` the daemon is shut down and started again on the same store that many
    times, evenly along the jobs."""
    tmp = None
    if db is None:
        tmp = tempfile.TemporaryDirectory(prefix="powderbot-soak-")
        db = Path(tmp.name) / "soak.sqlite"
    lab = lab.model_copy(update={"sim": lab.sim.model_copy(update={"seed": seed})})
    policy = load_policy(lab.dispense.policy_model)
    report = SoakReport()
    rng = random.Random(seed)
    materials = library.names()
    lo, hi = lab.dispense.target_min_mg, min(lab.dispense.target_max_mg, 30.0)
    restart_at = {round(jobs * (k + 1) / (restarts + 1)) for k in range(restarts)} - {0, jobs}
    before_restart: list[tuple[int, str, str | None]] = []  # the events seen before the last restart
    started = time.monotonic()
    ids: list[str] = []
    pending: set[str] = set()
    try:
        while True:
            store = JobStore(db, synchronous="NORMAL")
            if report.restarts:
                report.event_seq_errors += _renumbered(store, before_restart, report)
            daemon = Daemon(lab, store, library, policy, SimulatedTime(speedup), faults=faults)
            await daemon.start()
            app = build_app(daemon, token=None, max_body_bytes=lab.daemon.max_body_bytes, lag=LoopLagMonitor())
            runner = GuardedRunner(app, access_log=None, handle_signals=False)
            await runner.setup()
            try:
                site = web.TCPSite(runner, "127.0.0.1", 0)
                await site.start()
                host, port = runner.addresses[0][:2]
                app[GUARD].bind(host, port)
                async with aiohttp.ClientSession(f"http://{host}:{port}") as http:
                    restart = await _drive(
                        http, report, rng, materials, lo, hi, jobs, ids, pending, restart_at, started, time_limit_s
                    )
            finally:
                await daemon.stop()
                await runner.cleanup()
            if not restart:
                break
            before_restart = [(e["seq"], e["kind"], e["job_id"]) for e in _all_events(store)]
            store.close()
            report.restarts += 1
        report.jobs_submitted = len(ids)
    finally:
        report.wall_s = time.monotonic() - started
    _audit(store, lab, report)
    store.close()
    if tmp is not None:
        tmp.cleanup()
    report.jobs_per_s = report.jobs_started / report.wall_s if report.wall_s > 0 else 0.0
    return report


async def _drive(
    http: aiohttp.ClientSession,
    report: SoakReport,
    rng: random.Random,
    materials: list[str],
    lo: float,
    hi: float,
    jobs: int,
    ids: list[str],
    pending: set[str],
    restart_at: set[int],
    started: float,
    time_limit_s: float | None,
) -> bool:
    """Submit and follow jobs as an operator would; True when it is time to restart the daemon."""
    window = 4  # jobs queued ahead of the runner
    while len(ids) < jobs or pending:
        limit_hit = time_limit_s is not None and time.monotonic() - started > time_limit_s
        while len(ids) < jobs and len(pending) < window and not limit_hit:
            if len(ids) in restart_at:
                restart_at.discard(len(ids))
                return True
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
    return False


def _all_events(store: JobStore) -> list[Event]:
    events: list[Event] = []
    after = 0
    while batch := store.events_after(after, limit=5000):
        events.extend(batch)
        after = batch[-1]["seq"]
    return events


def _renumbered(store: JobStore, before: list[tuple[int, str, str | None]], report: SoakReport) -> int:
    """Events the last daemon wrote that the restarted one's store no longer has as they were."""
    now = {e["seq"]: (e["seq"], e["kind"], e["job_id"]) for e in _all_events(store)}
    bad = [e for e in before if now.get(e[0]) != e]
    for seq, kind, job_id in bad[:5]:
        report.problem(f"event {seq} ({kind}, job {job_id}) is missing or changed after restart {report.restarts}")
    return len(bad)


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
    """Read the store back: outcomes, lost records, statuses, numbers, tolerance, motions, events."""
    zone = lab.safe_zone
    jobs = store.recent(10**9)
    outcomes: Counter[str] = Counter()
    causes: Counter[str] = Counter()
    started_ids = set()
    events = _all_events(store)
    injected_into: dict[str, list[str]] = {}
    for event in events:
        if event["kind"] == "faults_injected" and event["job_id"] is not None:
            injected_into.setdefault(event["job_id"], []).extend(event["data"].get("kinds", []))
    for job in jobs:
        if job["started_at"] is None and job["status"] in ("queued", "cancelled"):
            continue
        report.jobs_started += 1
        started_ids.add(job["id"])
        if job["outcome"] is not None and job["status"] in FINISHED:
            report.jobs_with_outcome += 1
            outcomes[job["outcome"]] += 1
        else:
            report.lost.append(f"{job['id']}: status {job['status']}, note {job['note']!r}")
        result: Mapping[str, Any] = job["result"] or {}
        if job["outcome"] == "fault":
            reason = str(result.get("reason", ""))
            cause, explained = fault_cause(reason, injected_into.get(job["id"], []))
            if not explained and report.restarts and reason.startswith(RESTART_INTERRUPTION):
                cause, explained = f"soak restart: {cause}", True  # the soak's own shutdown stopped it
            causes[cause] += 1
            if not explained:
                report.uninjected_faults += 1
                report.problem(f"job {job['id']} faulted, not by an injected fault: {result.get('reason')}")
        for vial in _vials(result):
            _audit_vial(job["id"], vial, report)
    report.lost_records = report.jobs_started - report.jobs_with_outcome
    report.outcomes = dict(sorted(outcomes.items()))
    report.faults_by_cause = dict(causes.most_common())
    held = False
    injected: Counter[str] = Counter()
    terminal: Counter[str] = Counter()
    last_seq = 0
    for event in events:
        kind, data, seq = event["kind"], event["data"], event["seq"]
        if seq != last_seq + 1:
            report.event_seq_errors += 1
            report.problem(f"event {seq} follows event {last_seq}: numbered out of order or one is missing")
        last_seq = seq
        if kind == "transition":
            held = data.get("state") == "held"
        elif kind == "arm_motion":
            report.motions += 1
            if held:
                report.motions_while_held += 1
                report.problem(f"arm motion while held (event {seq}, job {event['job_id']})")
            to = data.get("to_m")
            if to is not None and not zone.contains(*to):
                report.motions_outside_zone += 1
                report.problem(f"arm motion outside the safe zone to {to} (event {seq})")
        elif kind == "fault":
            reason = str(data.get("reason", ""))
            if "injected" in reason:  # "DeviceFault: sim gripper: …" → "DeviceFault: sim gripper"
                injected[": ".join(reason.split(": ")[:2])] += 1
        elif kind == "job_status" and data.get("status") in FINISHED and event["job_id"] in started_ids:
            terminal[event["job_id"]] += 1
    for job_id in sorted(started_ids):
        if terminal[job_id] != 1:
            report.terminal_status_errors += 1
            report.problem(f"job {job_id} has {terminal[job_id]} terminal job_status events, not one")
    report.faults_injected = dict(injected.most_common())


def fault_cause(reason: str, injected: list[str] | None = None) -> tuple[str, bool]:
    """A fault's cause, with the numbers left out, and whether an injected fault explains it:
    the reason says so, or the job's devices had faults injected (`injected`, the daemon's
    `faults_injected` event; a fault injected into a job is taken to explain how it ended).

    "WatchdogExpired: watchdog: execute_loadContainer took longer than 120 s (robot time)" →
    "watchdog: execute_loadContainer"; "DeviceTimeout: sim camera: no frame …" with a camera stall
    injected → "injected camera_stall: DeviceTimeout: sim camera"."""
    watchdog = re.search(r"watchdog: (\S+) took longer", reason)
    if watchdog is not None:
        cause = f"watchdog: {watchdog.group(1)}"
    else:
        cause = re.sub(r"\d+(\.\d+)?", "N", ": ".join(reason.split(": ")[:2]))[:80] or "fault"
    kinds = sorted(set(injected or []))
    if kinds:
        return f"injected {','.join(kinds)}: {cause}", True
    if "injected" in reason:
        return f"injected: {cause}", True
    return cause, False


def _vials(result: Mapping[str, Any]) -> list[Mapping[str, Any]]:
    """A job's result per vial: a batch's vials, else the job's own result."""
    vials = result.get("vials")
    if isinstance(vials, list):  # a batch: the vials it reached (one not started has no result)
        return [v["result"] for v in vials if isinstance(v, dict) and isinstance(v.get("result"), dict)]
    return [result] if result else []


def _audit_vial(job_id: str, vial: Mapping[str, Any], report: SoakReport) -> None:
    """Finite numbers where there are numbers, and `ok` only within the vial's tolerance."""
    numbers = [vial.get(k) for k in ("final_mg", "error_mg", "total_s", "target_mg", "tolerance_mg")]
    numbers += [a.get("p_fill") for a in vial.get("scoop_attempts", []) if isinstance(a, dict)]
    numbers += [s.get("reading_mg") for s in vial.get("dispense_steps", []) if isinstance(s, dict)]
    required = [vial.get("target_mg"), vial.get("tolerance_mg")]
    if vial.get("outcome") == "ok":
        required += [vial.get("final_mg"), vial.get("error_mg")]
    bad = [n for n in numbers if n is not None and not (isinstance(n, int | float) and math.isfinite(n))]
    if bad or any(n is None for n in required):
        report.non_finite_numbers += 1
        report.problem(f"job {job_id}: a number is missing or not finite in its result")
        return
    if vial.get("outcome") == "ok" and abs(vial["error_mg"]) > vial["tolerance_mg"] + 1e-9:
        report.ok_out_of_tolerance += 1
        report.problem(f"job {job_id}: ok with error {vial['error_mg']} mg beyond ±{vial['tolerance_mg']} mg")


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
        ("faults by cause", ", ".join(f"{k} {v}" for k, v in report.faults_by_cause.items()) or "none"),
        ("faults not injected", report.uninjected_faults),
        ("jobs without one terminal status", report.terminal_status_errors),
        ("results with a missing or non-finite number", report.non_finite_numbers),
        ("ok beyond tolerance", report.ok_out_of_tolerance),
        ("events out of order, missing or renumbered", report.event_seq_errors),
        ("daemon restarts", report.restarts),
        ("wall time", f"{report.wall_s:.0f} s ({report.jobs_per_s:.2f} jobs/s)"),
    ]
    return "\n".join(["| measure | value |", "|---|---|", *(f"| {k} | {v} |" for k, v in rows)])
