"""The end of a job, the same in `powderbot weigh` and in the daemon: its outcome recorded where it belongs."""

from __future__ import annotations

from powderbot.controller.lab.config import LabConfig
from powderbot.controller.results import JobRequest, JobResult, Outcome
from powderbot.controller.service.store import JobStore
from powderbot.drivers.devices import Devices
from powderbot.drivers.replay.recorder import RecordingDevices


def record_outcome(result: JobResult, devices: Devices, store: JobStore) -> str:
    """Store `result`, and finish the session folder if the job was recorded; returns the job's status."""
    if isinstance(devices, RecordingDevices):
        devices.record_result(result)
    status = result.outcome.job_status
    store.record_result(result, status)
    return status


def power_on_failure(request: JobRequest, lab: LabConfig, device_error: str) -> JobResult:
    """The `fault` result of a job whose devices failed at power-on (nothing moved): the device's own error."""
    tolerance = request.tolerance_mg if request.tolerance_mg is not None else lab.dispense.tolerance_mg
    reason = f"power-on failed, nothing moved: {device_error or 'a device did not come up'}"
    return JobResult(request.id, request.material, request.target_mg, tolerance, request.mode, Outcome.FAULT, reason)
