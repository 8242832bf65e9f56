"""What is known of a job the daemon was running when it died: its request and its stored events.

The store gets every event as it happens, so after a kill -9 the attempts, steps and states up to
the crash are on disk; this rebuilds a `JobResult` from them for the job's `interrupted` record.
"""

from __future__ import annotations

from dataclasses import fields
from typing import Any

from powderbot.controller.results import DispenseStep, JobResult, Outcome, ScoopAttempt


def _pick(cls: type, data: dict[str, Any], **extra: Any) -> Any:
    names = {f.name for f in fields(cls)}
    return cls(**{k: v for k, v in data.items() if k in names}, **extra)


def interrupted_result(job: dict[str, Any], events: list[dict[str, Any]], default_tolerance_mg: float) -> JobResult:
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
    last = result.state_trace[-1] if result.state_trace else "starting"
    result.reason = f"interrupted: the daemon stopped while the job was in {last}; no result was recorded"
    if events:
        result.total_s = events[-1]["at"] - events[0]["at"]  # wall seconds, the robot clock died with it
    return result
