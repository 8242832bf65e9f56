"""What is known of a job the daemon was running when it died: its request and its stored events.

The store gets every event as it happens, so after a kill -9 the attempts, steps and states up to
the crash are on disk; this rebuilds a `JobResult` from them for the job's `interrupted` record.
A batch is rebuilt vial by vial: the controller's `job_started` events open each vial and its
`job_result` events close one with its outcome, so the vials finished before the crash keep theirs.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import fields
from typing import Any

from powderbot.controller.results import DispenseStep, JobRequest, JobResult, Outcome, ScoopAttempt
from powderbot.controller.service.batch import BatchRecord, BatchRequest, batch_record, requeue_from


def _pick(cls: type, data: Mapping[str, Any], **extra: Any) -> Any:
    names = {f.name for f in fields(cls)}
    return cls(**{k: v for k, v in data.items() if k in names}, **extra)


def _fold(result: JobResult, events: Sequence[Mapping[str, Any]]) -> JobResult:
    """Add what `events` say (states, scoop attempts, dispense steps) to `result`."""
    for event in events:
        kind, data = event["kind"], event["data"]
        if kind == "transition" and data.get("state"):
            result.state_trace.append(data["state"])
        elif kind == "scoop_attempt":
            result.scoop_attempts.append(_pick(ScoopAttempt, data, samples=[]))
        elif kind == "dispense_step":
            step = _pick(DispenseStep, {**data, "raw_action": tuple(data.get("raw_action", (0.0, 0.0)))})
            result.dispense_steps.append(step)
            result.final_mg, result.error_mg = step.reading_mg, step.error_mg
    if events:
        result.total_s = events[-1]["at"] - events[0]["at"]  # wall seconds, the robot clock died with it
    return result


def _interrupted(result: JobResult) -> JobResult:
    last = result.state_trace[-1] if result.state_trace else "starting"
    result.outcome = Outcome.FAULT
    result.reason = f"interrupted: the daemon stopped while the job was in {last}; no result was recorded"
    return result


def interrupted_result(
    job: Mapping[str, Any], events: Sequence[Mapping[str, Any]], default_tolerance_mg: float
) -> JobResult:
    """A FAULT result whose reason says where the job was when the daemon stopped."""
    request = job["request"]
    result = JobResult(
        job_id=job["id"],
        material=request["material"],
        target_mg=request["target_mg"],
        tolerance_mg=request.get("tolerance_mg") or default_tolerance_mg,
        mode=request.get("mode", ""),
        outcome=Outcome.FAULT,
    )
    return _interrupted(_fold(result, events))


def interrupted_batch(
    batch: BatchRequest, events: Sequence[Mapping[str, Any]], default_tolerance_mg: float
) -> tuple[BatchRecord, BatchRequest | None]:
    """The record of a batch the daemon died in, and the remainder to queue (None: none left).

    Vials closed by a `job_result` event keep its outcome; the vial open at the crash is
    `interrupted` (and goes into the remainder if it never reached dispensing, as after a depletion)."""
    segments: list[list[Mapping[str, Any]]] = []
    for event in events:
        if event["kind"] == "job_started":
            segments.append([])
        if segments:
            segments[-1].append(event)
    requests = batch.vial_requests()
    vials = [_vial_result(r, s, default_tolerance_mg) for r, s in zip(requests, segments, strict=False)]
    results = [result for result, _ in vials]
    open_vial = not vials or not vials[-1][1]
    if not results:  # it died before the first vial started: nothing moved for this batch
        results.append(_interrupted(_vial_result(requests[0], [], default_tolerance_mg)[0]))
    start = requeue_from(results, requeue=True)
    remainder = batch.remainder(start) if start is not None and start < len(batch.vials) else None
    last = results[-1].state_trace[-1] if results[-1].state_trace else "starting"
    reason = f"interrupted: the daemon stopped while vial {len(results) - 1} was in {last}"
    if not open_vial:
        reason = f"interrupted: the daemon stopped after vial {len(results) - 1} ended"
    if remainder is not None:
        reason += f"; {len(remainder.vials)} vial(s) queued as job {remainder.id}"
    record = batch_record(batch, results, Outcome.FAULT, reason, start, remainder, interrupted=open_vial)
    return record, remainder


def _vial_result(
    request: JobRequest, events: Sequence[Mapping[str, Any]], default_tolerance_mg: float
) -> tuple[JobResult, bool]:
    """One vial's result from its events, and whether a `job_result` event closed it."""
    result = JobResult(
        job_id=request.id,
        material=request.material,
        target_mg=request.target_mg,
        tolerance_mg=request.tolerance_mg or default_tolerance_mg,
        mode=request.mode,
    )
    _fold(result, events)
    closed = next((e["data"] for e in events if e["kind"] == "job_result"), None)
    if closed is None:
        return _interrupted(result), False
    result.outcome = Outcome(closed["outcome"])
    result.final_mg, result.error_mg = closed.get("final_mg"), closed.get("error_mg")
    result.reason = closed.get("reason") or ""
    return result, True
