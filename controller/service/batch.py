"""Batch jobs in the daemon: one powder into several vials of the rack, run as one job (issue 18).

The store keeps a batch as one job row. Its request (`BatchRequest`) lists the vials, and its
`target_mg` is their total, so that every view of a job row still reads; its result
(`BatchRecord`) is the trip: the totals, and one entry per vial with that vial's own result.

A batch stopped by a depletion, a fault, a crash or a daemon shutdown leaves the vials it had not
started dosing queued as one new batch job, its *remainder*: same powder, mode and targets, dosed
into the same rack positions (`first_vial`), run before any other queued job once the operator
resumes. A vial counts as started once it reached dispensing; one stopped before (the rescoop for
it found the container empty) goes into the remainder. An operator's abort ends the whole batch:
its vials not started are recorded `not_started` and nothing is queued.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from powderbot.controller.controller import validate_request
from powderbot.controller.lab.config import LabConfig
from powderbot.controller.results import JobRejected, JobRequest, JobResult, Outcome

STOPPED = (Outcome.DEPLETED, Outcome.ABORTED, Outcome.FAULT)  # outcomes that end a batch early
# A vial's fate in its batch's record (`wire.VialStatus`): dosed (done, failed, aborted,
# interrupted), left to the batch's remainder (queued), or never started because an operator
# aborted the batch.


@dataclass(frozen=True)
class VialSpec:
    """One vial of a batch: its target and, optionally, its own tolerance."""

    target_mg: float
    tolerance_mg: float | None = None


@dataclass(frozen=True)
class BatchRequest(JobRequest):
    """A job that doses `vials` in order into the rack positions from `first_vial` on.

    `target_mg` is the vials' total and `tolerance_mg` the default for a vial without its own.
    Build it with `BatchRequest.of`, which keeps the total right."""

    vials: tuple[VialSpec, ...] = ()
    first_vial: int = 0  # index into `[locations] vials` of vials[0]
    remainder_of: str | None = None  # the batch this one continues

    @classmethod
    def of(
        cls,
        material: str,
        vials: list[VialSpec] | tuple[VialSpec, ...],
        *,
        tolerance_mg: float | None = None,
        mode: str = "adaptive-dual",
        label: str = "",
        seed: int | None = None,
        first_vial: int = 0,
        remainder_of: str | None = None,
    ) -> BatchRequest:
        vials = tuple(vials)
        return cls(
            material=material,
            target_mg=sum(v.target_mg for v in vials),
            tolerance_mg=tolerance_mg,
            mode=mode,
            label=label,
            seed=seed,
            vials=vials,
            first_vial=first_vial,
            remainder_of=remainder_of,
        )

    @classmethod
    def from_row(cls, data: Mapping[str, Any]) -> BatchRequest:
        """The request as the store keeps it (JSON)."""
        vials = tuple(VialSpec(float(v["target_mg"]), v.get("tolerance_mg")) for v in data["vials"])
        return cls(**{**data, "vials": vials})

    def vial_requests(self) -> list[JobRequest]:
        """One request per vial for `run_batch`, all with the batch's id: every event of the trip
        is the batch job's, and the controller's `job_started`/`job_result` events say which vial."""
        n, prefix = len(self.vials), f"{self.label}: " if self.label else ""
        return [
            JobRequest(
                material=self.material,
                target_mg=v.target_mg,
                tolerance_mg=v.tolerance_mg if v.tolerance_mg is not None else self.tolerance_mg,
                mode=self.mode,
                label=f"{prefix}vial {i + 1} of {n}, rack position {self.first_vial + i + 1}",
                seed=self.seed,
                id=self.id,
            )
            for i, v in enumerate(self.vials)
        ]

    def remainder(self, start: int) -> BatchRequest:
        """The vials from `start` on, as a new queued batch for the same rack positions."""
        return BatchRequest.of(
            self.material,
            self.vials[start:],
            tolerance_mg=self.tolerance_mg,
            mode=self.mode,
            label=self.label,
            seed=self.seed,
            first_vial=self.first_vial + start,
            remainder_of=self.id,
        )


def is_batch(request: Mapping[str, Any]) -> bool:
    """Whether a stored job request is a batch's."""
    return "vials" in request


def single_request(data: Mapping[str, Any]) -> JobRequest:
    """A stored single job's request; TypeError for a damaged one (a field missing or unknown)."""
    return JobRequest(**data)


def validate_batch(lab: LabConfig, batch: BatchRequest) -> None:
    """The controller's batch checks, before anything is queued: no more vials than the rack
    positions left from `first_vial`, and each vial's target, tolerance and the mode as a single job's.
    JobRejected names the field (`vials`, `vials.<i>.target_mg`, `mode`)."""
    positions = len(lab.locations.vials) - batch.first_vial
    if not batch.vials:
        raise JobRejected("a batch needs at least one vial", "vials")
    if len(batch.vials) > positions:
        raise JobRejected(
            f"{len(batch.vials)} vials asked for, the lab file lists {len(lab.locations.vials)} "
            f"([locations] vials, {lab.source})",
            "vials",
        )
    for i, request in enumerate(batch.vial_requests()):
        try:
            validate_request(lab, request)
        except JobRejected as exc:
            where = "mode" if exc.field == "mode" else f"vials.{i}.{exc.field}"
            raise JobRejected(f"vial {i}: {exc}" if where != "mode" else str(exc), where) from None


def rack_lab(lab: LabConfig, batch: BatchRequest) -> LabConfig:
    """The lab as the controller sees it for `batch`: the rack from the batch's first position on
    (a remainder doses the positions its batch did not reach)."""
    if batch.first_vial == 0:
        return lab
    locations = lab.locations.model_copy(update={"vials": lab.locations.vials[batch.first_vial :]})
    return lab.model_copy(update={"locations": locations})


def reached_dispense(result: JobResult) -> bool:
    """Whether powder may have gone into this vial (its trace entered dispensing)."""
    return any(state.startswith("execute_dispense") for state in result.state_trace)


@dataclass
class BatchRecord(JobResult):
    """A batch's stored result: the trip's totals (`target_mg`/`final_mg` summed over the vials,
    robot time and stage durations of the whole trip) and `vials`, one entry per vial asked for."""

    vials: list[dict[str, Any]] = field(default_factory=list)
    first_vial: int = 0
    remainder: str | None = None  # the queued job that doses the vials left, if any


def batch_outcome(results: list[JobResult]) -> Outcome:
    """How the batch ended: the stopping vial's outcome, else ok only if every vial is."""
    if not results:
        return Outcome.FAULT
    if results[-1].outcome in STOPPED:
        return results[-1].outcome
    return Outcome.OK if all(r.outcome is Outcome.OK for r in results) else Outcome.OUT_OF_TOLERANCE


def requeue_from(results: list[JobResult], requeue: bool) -> int | None:
    """Index of the first vial the remainder doses (None: nothing is queued).

    With `requeue` (the batch stopped for a depletion, fault, crash or shutdown) the remainder
    starts after the last vial that reached dispensing."""
    if not requeue:
        return None
    done = len(results)
    if results and results[-1].outcome in STOPPED and not reached_dispense(results[-1]):
        done -= 1
    return done


def batch_record(
    batch: BatchRequest,
    results: list[JobResult],
    outcome: Outcome,
    reason: str,
    start: int | None,
    remainder: BatchRequest | None,
    *,
    interrupted: bool = False,
) -> BatchRecord:
    """The stored record of `batch`: its results so far, and each vial's fate (`status`).

    `interrupted`: the last result is the vial a daemon crash stopped (rebuilt from its events)."""
    vial_status = {
        Outcome.OK: "done",
        Outcome.OUT_OF_TOLERANCE: "done",
        Outcome.DEPLETED: "failed",
        Outcome.FAULT: "failed",
        Outcome.ABORTED: "aborted",
    }
    requests = batch.vial_requests()
    entries: list[dict[str, Any]] = []
    for i, request in enumerate(requests):
        result = results[i] if i < len(results) else None
        queued = start is not None and i >= start and remainder is not None
        if queued:
            status = "queued"
        elif result is None:
            status = "not_started"
        elif interrupted and i == len(results) - 1:
            status = "interrupted"
        else:
            status = vial_status[result.outcome]
        entries.append(
            {
                "vial": i,
                "rack": batch.first_vial + i,
                "target_mg": request.target_mg,
                "tolerance_mg": result.tolerance_mg if result is not None else request.tolerance_mg,
                "status": status,
                "outcome": None if result is None else result.outcome.value,
                "final_mg": None if result is None else result.final_mg,
                "error_mg": None if result is None else result.error_mg,
                "reason": "" if result is None else result.reason,
                "total_s": None if result is None else result.total_s,
                "queued_as": remainder.id if queued and remainder is not None else None,
                "result": None if result is None else result.to_dict(),
            }
        )
    finals = [r.final_mg for r in results if r.final_mg is not None]
    durations: dict[str, float] = {}
    for r in results:
        for stage, seconds in r.durations_s.items():
            durations[stage] = durations.get(stage, 0.0) + seconds
    first = results[0] if results else None
    return BatchRecord(
        job_id=batch.id,
        material=batch.material,
        target_mg=batch.target_mg,
        tolerance_mg=first.tolerance_mg if first is not None else (batch.tolerance_mg or 0.0),
        mode=first.mode if first is not None else batch.mode,
        outcome=outcome,
        reason=reason,
        final_mg=sum(finals) if finals else None,
        error_mg=None,  # per vial: a total's error says nothing about any one dose
        dispense_velocity=first.dispense_velocity if first is not None else "",
        scoop_attempts=[a for r in results for a in r.scoop_attempts],
        dispense_steps=[s for r in results for s in r.dispense_steps],
        state_trace=[s for r in results for s in r.state_trace],
        durations_s=durations,
        started_at_s=first.started_at_s if first is not None else 0.0,
        total_s=sum(r.total_s for r in results),
        vials=entries,
        first_vial=batch.first_vial,
        remainder=None if remainder is None else remainder.id,
    )


def vial_summaries(record: BatchRecord) -> list[dict[str, Any]]:
    """The vial entries without their full results (for events and logs)."""
    return [{k: v for k, v in entry.items() if k != "result"} for entry in record.vials]
