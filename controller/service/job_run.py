"""The end of a job, the same in `powderbot weigh` and in the daemon: its outcome recorded where it belongs."""

from __future__ import annotations

from powderbot.controller.results import JobResult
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
