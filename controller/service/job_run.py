"""The end of a job, the same in `powderbot weigh` and in the daemon: its outcome recorded where it belongs."""

from __future__ import annotations

from dataclasses import dataclass

from powderbot.controller.lab.config import LabConfig
from powderbot.controller.results import JobRequest, JobResult, Outcome
from powderbot.controller.service.batch import BatchRecord, BatchRequest, batch_outcome, batch_record, requeue_from
from powderbot.controller.service.store import JobStore
from powderbot.drivers.devices import Devices
from powderbot.drivers.replay.recorder import RecordingDevices


def record_outcome(result: JobResult, devices: Devices, store: JobStore, *, final: bool = True) -> str:
    """Store `result`, and finish the session folder if the job was recorded; returns the job's status.

    With `final=False` (the daemon) the stored status stays `running`: the daemon writes the status
    returned here after the job's last events, so nobody finds the job finished while its record grows."""
    if isinstance(devices, RecordingDevices):
        devices.record_result(result)
    status = result.outcome.job_status
    store.record_result(result, status if final else "running")
    return status


def power_on_failure(request: JobRequest, lab: LabConfig, device_error: str) -> JobResult:
    """The `fault` result of a job whose devices failed at power-on (nothing moved): the device's own error."""
    tolerance = request.tolerance_mg if request.tolerance_mg is not None else lab.dispense.tolerance_mg
    reason = f"power-on failed, nothing moved: {device_error or 'a device did not come up'}"
    return JobResult(request.id, request.material, request.target_mg, tolerance, request.mode, Outcome.FAULT, reason)


@dataclass
class BatchEnd:
    """How a batch job ended: its record, its job status and the remainder to queue (if any)."""

    record: BatchRecord
    status: str
    remainder: BatchRequest | None


def finish_batch(batch: BatchRequest, results: list[JobResult], *, requeue: bool) -> BatchEnd:
    """The record of a batch that ran (`results`: one per vial reached, as `run_batch` returns them).

    With `requeue` (the batch stopped for anything but an operator's abort) the vials it did not
    start dosing become the remainder."""
    outcome = batch_outcome(results)
    start = requeue_from(results, requeue and outcome in (Outcome.DEPLETED, Outcome.FAULT, Outcome.ABORTED))
    remainder = batch.remainder(start) if start is not None and start < len(batch.vials) else None
    stopper = results[-1] if results and results[-1].outcome is outcome else None
    reason = stopper.reason if stopper is not None and outcome is not Outcome.OK else ""
    if outcome is Outcome.OUT_OF_TOLERANCE:
        missed = [i for i, r in enumerate(results) if r.outcome is Outcome.OUT_OF_TOLERANCE]
        reason = f"vial(s) {', '.join(map(str, missed))} out of tolerance"
    if remainder is not None:
        reason += f"; {len(remainder.vials)} vial(s) queued as job {remainder.id}"
    record = batch_record(batch, results, outcome, reason, start, remainder)
    return BatchEnd(record, outcome.job_status, remainder)
