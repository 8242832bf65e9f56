"""Submit a weighing job to the daemon and follow it to its end: what every integration shares.

Synchronous (the standard-library client): the SiLA server runs each command in a worker thread,
and the PyLabRobot backend calls it through `asyncio.to_thread`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from powderbot.controller.service.client import Client, DaemonError, DaemonUnavailable
from powderbot.drivers.errors import PowderbotError

FINISHED = ("done", "failed", "aborted", "cancelled", "interrupted")
RECONNECT_S = 30.0  # how long to keep trying to get back to a daemon whose stream broke off


class JobRefused(PowderbotError):
    """The daemon refused the job before anything moved; `field` names the request field at fault."""

    def __init__(self, message: str, field: str) -> None:
        super().__init__(message)
        self.field = field


@dataclass(frozen=True)
class Progress:
    """Where a job stands: its stage, the latest balance reading, reading/target once it dispenses,
    and `overall` (0–1): the stages before dispensing, then the dispensed mass, then the unload."""

    stage: str
    mass_mg: float | None
    fraction: float | None
    overall: float = 0.0


# Where each stage starts on the whole job's 0–1 progress. Dispensing spans DISPENSE_SPAN, moved
# along it by the dispensed mass (reading/target), since that is what the job is for.
STAGE_PROGRESS = (
    ("running", 0.02),
    ("execute_loadContainer", 0.05),
    ("execute_graspTool", 0.10),
    ("execute_scoopLoop", 0.15),
    ("execute_transfer", 0.25),
    ("execute_dispense", 0.30),
    ("execute_nextVial", 0.30),
    ("execute_unload", 0.95),
    ("complete", 1.0),
)
DISPENSE_SPAN = (0.30, 0.90)


@dataclass(frozen=True)
class JobEnd:
    """How a job ended, as the daemon stored it."""

    job_id: str
    status: str
    outcome: str | None
    target_mg: float
    final_mg: float | None
    error_mg: float | None
    reason: str

    @classmethod
    def from_job(cls, job: dict[str, Any]) -> JobEnd:
        result = job.get("result") or {}
        return cls(
            job_id=job["id"],
            status=job["status"],
            outcome=job.get("outcome") or result.get("outcome"),
            target_mg=float(job["request"]["target_mg"]),
            final_mg=result.get("final_mg"),
            error_mg=result.get("error_mg"),
            reason=job.get("note") or result.get("reason") or "",
        )


def submit(
    client: Client,
    material: str,
    target_mg: float,
    tolerance_mg: float | None = None,
    label: str = "",
    seed: int | None = None,
) -> str:
    """Queue a job and return its id; a refusal (422) becomes JobRefused with the problem's field.

    `seed` fixes the simulated lab's world for the job (reproducible runs); real devices ignore it.
    """
    try:
        job = client.submit(material, float(target_mg), tolerance_mg=tolerance_mg, label=label, seed=seed)
    except DaemonError as exc:
        if exc.status != 422:
            raise
        raise JobRefused(exc.detail, exc.field or "other") from None
    return str(job["id"])


def follow(
    client: Client,
    job_id: str,
    on_progress: Callable[[Progress], None] | None = None,
    reconnect_s: float = RECONNECT_S,
    *,
    target_mg: float | None = None,
) -> JobEnd:
    """Follow a job on the daemon's event stream until it ends; returns the stored end.

    A stream that breaks off is resumed after the last event seen (for up to `reconnect_s`), so a
    brief network loss or daemon restart does not lose the job. A daemon that shuts down before the
    job finished raises DaemonUnavailable.
    """
    tracker = _Tracker(on_progress, target_mg)
    last_seq: int | None = None
    connected, deadline = False, 0.0
    while True:
        try:
            for kind, event in client.stream(f"/events?job={job_id}", last_event_id=last_seq):
                connected, deadline = True, 0.0
                if kind == "closing":
                    raise DaemonUnavailable(f"the daemon shut down before job {job_id} finished ({event})")
                if isinstance(event.get("seq"), int):
                    last_seq = event["seq"]
                finished_now = kind == "job_status" and event.get("data", {}).get("status") in FINISHED
                if kind == "state" or finished_now:  # on (re)connect the job may have ended unseen
                    job = client.job(job_id)
                    if job["status"] in FINISHED:
                        return JobEnd.from_job(dict(job))
                    continue
                tracker.update(kind, event.get("data", {}))
        except DaemonUnavailable as exc:
            if not connected or "shut down" in str(exc):
                raise
            deadline = deadline or time.monotonic() + reconnect_s
            if time.monotonic() > deadline:
                raise
            time.sleep(0.5)


class _Tracker:
    """Turns the job's events into Progress updates: stage from transitions, mass from readings.

    `overall` never goes back: a batch's next vial, or a reading that dips, keeps what was shown."""

    def __init__(self, on_progress: Callable[[Progress], None] | None, target_mg: float | None = None) -> None:
        self.on_progress = on_progress
        self.target_mg = target_mg
        self.stage = "queued"
        self.mass_mg: float | None = None
        self.fraction: float | None = None
        self.overall = 0.0

    def update(self, kind: str, data: dict[str, Any]) -> None:
        if kind == "job_status":
            self.stage = str(data.get("status", self.stage))
        elif kind == "transition" and data.get("state"):
            self.stage = str(data["state"])
        elif kind == "job_started" and data.get("target_mg"):
            self.target_mg = float(data["target_mg"])  # a batch's vial: its own target
        elif kind == "scale_reading" and data.get("mass_mg") is not None:
            self.mass_mg = float(data["mass_mg"])
            self._fraction(self.target_mg)
        elif kind == "dispense_step":
            self.mass_mg = float(data["reading_mg"])
            self._fraction(self.mass_mg - float(data["error_mg"]))
        else:
            return
        self.overall = max(self.overall, self._overall())
        if self.on_progress is not None:
            self.on_progress(Progress(self.stage, self.mass_mg, self.fraction, self.overall))

    def _fraction(self, target: float | None) -> None:
        if target is not None and target > 0 and self.mass_mg is not None:
            self.fraction = max(0.0, min(1.0, self.mass_mg / target))

    def _overall(self) -> float:
        if self.stage.startswith("execute_dispense"):
            lo, hi = DISPENSE_SPAN
            return lo + (hi - lo) * (self.fraction or 0.0)
        at = 0.0
        for prefix, start in STAGE_PROGRESS:
            if self.stage.startswith(prefix):
                at = start
        return at
