"""The daemon's job lifecycle, in process on simulated time, pinned as behaviour (issue 22): a hold
requested during a job, resume cancelling a pending hold, the status recorded for each outcome,
cancel of a running job, abort while the devices are being built, crash recovery."""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import AsyncIterator, Callable
from typing import Any

import pytest

from powderbot.controller.lab.config import load_lab
from powderbot.controller.policies import load_policy
from powderbot.controller.results import JobRejected, JobRequest
from powderbot.controller.service import daemon as daemon_module
from powderbot.controller.service.daemon import Conflict, Daemon, JobNotFound
from powderbot.controller.service.store import JobStore
from powderbot.drivers.clock import LoopClock
from powderbot.drivers.lab.materials import builtin_library

pytestmark = pytest.mark.simtime

LAB = load_lab()
LIBRARY = builtin_library()
POLICY = load_policy(LAB.dispense.policy_model)
FINISHED = {"done", "failed", "aborted", "cancelled", "interrupted"}


@pytest.fixture
async def cell() -> AsyncIterator[tuple[Daemon, JobStore]]:
    """A started daemon on an in-memory store; stopped even when the test fails."""
    store = JobStore(":memory:")
    daemon = Daemon(LAB, store, LIBRARY, POLICY, LoopClock())
    await daemon.start()
    try:
        yield daemon, store
    finally:
        await daemon.stop()
        store.close()


async def _until(cond: Callable[[], bool], what: str, wall_s: float = 90.0) -> None:
    """Wait on wall time: simulated time races ahead while devices are built in a thread."""
    deadline = time.monotonic() + wall_s
    while time.monotonic() < deadline:
        if cond():
            return
        await asyncio.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


async def _finished(store: JobStore, job_id: str) -> dict[str, Any]:
    await _until(lambda: store.get(job_id)["status"] in FINISHED, f"job {job_id} to finish")  # type: ignore[index]
    return store.get(job_id)  # type: ignore[return-value]


def _kinds(store: JobStore, job_id: str) -> list[str]:
    return [e["kind"] for e in store.events(job_id)]


def _submit(daemon: Daemon, material: str = "sugar", **kw: Any) -> str:
    return daemon.submit(JobRequest(material, 15.0, **kw))["id"]


# --- hold and resume -------------------------------------------------------------------------------
async def test_a_hold_requested_during_a_job_waits_for_it_then_stops_the_queue(cell: tuple[Daemon, JobStore]) -> None:
    daemon, store = cell
    first, second = _submit(daemon), _submit(daemon)
    await _until(lambda: daemon.current_job == first, "the first job to start")
    snapshot = await daemon.hold("lunch")
    assert snapshot["hold_pending"] is True and snapshot["state"] != "held"
    assert (await _finished(store, first))["status"] == "done"  # the running job is not interrupted
    await _until(lambda: daemon.cell.state == "held", "the cell to hold")
    assert daemon.snapshot()["held_reason"] == "lunch" and daemon.snapshot()["hold_pending"] is False
    for _ in range(50):
        await asyncio.sleep(1.0)
    assert store.get(second)["status"] == "queued"  # type: ignore[index]
    assert daemon.snapshot()["queued"] == 1
    await daemon.resume()
    assert (await _finished(store, second))["status"] == "done"


async def test_resume_before_the_job_ends_cancels_the_pending_hold(cell: tuple[Daemon, JobStore]) -> None:
    daemon, store = cell
    first, second = _submit(daemon), _submit(daemon)
    await _until(lambda: daemon.current_job == first, "the first job to start")
    await daemon.hold()
    snapshot = await daemon.resume()
    assert snapshot["hold_pending"] is False
    assert (await _finished(store, first))["status"] == "done"
    assert (await _finished(store, second))["status"] == "done"  # the queue went on: no hold happened
    assert "hold" not in [e["kind"] for e in store.events_after(0, limit=100_000)]


async def test_hold_on_an_idle_cell_holds_now_and_twice_is_harmless(cell: tuple[Daemon, JobStore]) -> None:
    daemon, store = cell
    snapshot = await daemon.hold()
    assert snapshot["state"] == "held" and snapshot["held"] is True and snapshot["held_reason"] == "operator hold"
    assert (await daemon.hold("again"))["held_reason"] == "operator hold"
    job = _submit(daemon)
    for _ in range(20):
        await asyncio.sleep(1.0)
    assert store.get(job)["status"] == "queued"  # type: ignore[index]
    assert (await daemon.resume())["state"] == "idle"
    assert (await daemon.resume())["state"] == "idle"  # idempotent
    assert (await _finished(store, job))["status"] == "done"


# --- the status recorded for each outcome ----------------------------------------------------------
async def test_a_job_within_tolerance_is_done_with_its_result(cell: tuple[Daemon, JobStore]) -> None:
    daemon, store = cell
    job = await _finished(store, _submit(daemon, seed=3))
    assert (job["status"], job["outcome"]) == ("done", "ok")
    assert job["result"]["final_mg"] == pytest.approx(15.0, abs=2.0)
    assert job["sim"]["seed"] == 3
    kinds = _kinds(store, job["id"])
    assert kinds[0] == "job_status" and "sim_world" in kinds and "job_result" in kinds


async def test_a_depleted_container_is_failed_not_done_and_asks_for_a_refill(cell: tuple[Daemon, JobStore]) -> None:
    daemon, store = cell
    daemon.refill("sugar", 0.05)  # a nearly empty container
    job = await _finished(store, _submit(daemon))
    assert (job["status"], job["outcome"]) == ("failed", "depleted")
    alerts = [e["data"] for e in store.events(job["id"]) if e["kind"] == "operator_alert"]
    assert any(a.get("alert") == "refill_needed" and "POST /refill" in a["message"] for a in alerts)
    assert daemon.cell.state == "held"


async def test_a_job_whose_devices_cannot_be_built_is_failed_with_the_reason_never_done(
    cell: tuple[Daemon, JobStore], monkeypatch: pytest.MonkeyPatch
) -> None:
    daemon, store = cell

    def broken(*args: Any, **kwargs: Any) -> Any:
        raise RuntimeError("no balance on /dev/ttyUSB0")

    monkeypatch.setattr(daemon_module, "build_devices", broken)
    job = await _finished(store, _submit(daemon))
    assert job["status"] == "failed" and job["outcome"] is None
    assert job["note"] == "RuntimeError: no balance on /dev/ttyUSB0"
    statuses = [e["data"]["status"] for e in store.events(job["id"]) if e["kind"] == "job_status"]
    assert statuses == ["queued", "running", "failed"]
    assert daemon.current_job is None and daemon.cell.state == "idle"  # the next job may run
    monkeypatch.undo()
    assert (await _finished(store, _submit(daemon)))["status"] == "done"


# --- cancel and abort ------------------------------------------------------------------------------
async def test_only_a_queued_job_can_be_cancelled(cell: tuple[Daemon, JobStore]) -> None:
    daemon, store = cell
    running, queued = _submit(daemon), _submit(daemon)
    await _until(lambda: daemon.current_job == running, "the first job to start")
    with pytest.raises(Conflict, match=f"job {running} is running: only queued jobs can be cancelled"):
        daemon.cancel(running)
    assert daemon.cancel(queued)["status"] == "cancelled"
    with pytest.raises(Conflict):
        daemon.cancel(queued)
    with pytest.raises(JobNotFound):
        daemon.cancel("nope")
    assert (await _finished(store, running))["status"] == "done"
    for _ in range(20):
        await asyncio.sleep(1.0)
    job = store.get(queued)
    assert job is not None and job["status"] == "cancelled" and job["started_at"] is None
    assert job["note"] == "cancelled by operator"


async def test_abort_with_no_job_running_is_a_conflict(cell: tuple[Daemon, JobStore]) -> None:
    daemon, _ = cell
    with pytest.raises(Conflict, match="no job is running"):
        await daemon.abort()


async def test_abort_while_the_devices_are_built_ends_the_job_aborted_before_anything_moves(
    cell: tuple[Daemon, JobStore], monkeypatch: pytest.MonkeyPatch
) -> None:
    daemon, store = cell
    building, release = threading.Event(), threading.Event()
    real = daemon_module.build_devices

    def slow(*args: Any, **kwargs: Any) -> Any:
        building.set()
        release.wait(30)
        return real(*args, **kwargs)

    monkeypatch.setattr(daemon_module, "build_devices", slow)
    job_id = _submit(daemon)
    await _until(building.is_set, "the devices to be built")
    assert await daemon.abort() == job_id
    release.set()
    job = await _finished(store, job_id)
    assert (job["status"], job["outcome"]) == ("aborted", "aborted")
    assert job["note"] == "aborted by operator before the job started (nothing moved)"
    assert "transition" not in _kinds(store, job_id)  # no controller ever ran
    assert daemon.current_job is None and daemon.abort_requested is False


async def test_abort_of_a_running_job_records_aborted(cell: tuple[Daemon, JobStore]) -> None:
    daemon, store = cell
    job_id = _submit(daemon)
    await _until(
        lambda: daemon.controller is not None and daemon.controller.state.startswith("execute_dispense"),
        "dispensing",
    )
    assert await daemon.abort() == job_id
    job = await _finished(store, job_id)
    assert (job["status"], job["outcome"]) == ("aborted", "aborted")
    assert daemon.cell.state == "idle"


async def test_stopping_the_daemon_mid_job_aborts_it_with_a_shutdown_note() -> None:
    store = JobStore(":memory:")
    daemon = Daemon(LAB, store, LIBRARY, POLICY, LoopClock())
    await daemon.start()
    try:
        job_id = _submit(daemon)
        await _until(lambda: daemon.controller is not None and daemon.controller.state.startswith("execute"), "execute")
    finally:
        await daemon.stop()
    job = store.get(job_id)
    assert job is not None and (job["status"], job["note"]) == ("aborted", "aborted by daemon shutdown")
    store.close()


# --- submit checks and crash recovery --------------------------------------------------------------
async def test_a_bad_job_is_rejected_naming_the_field_and_never_queued(cell: tuple[Daemon, JobStore]) -> None:
    daemon, store = cell
    with pytest.raises(JobRejected) as info:
        daemon.submit(JobRequest("moondust", 15.0))
    assert info.value.field == "material"
    with pytest.raises(JobRejected) as info:
        daemon.submit(JobRequest("sugar", 500.0))
    assert info.value.field == "target_mg"
    assert store.count() == 0
    accepted = daemon.submit(JobRequest("SUGAR", 15.0))  # the library's spelling is stored
    assert accepted["request"]["material"] == "sugar" and accepted["status"] in ("queued", "running")


async def test_a_job_left_running_by_a_crash_is_interrupted_and_the_cell_starts_held() -> None:
    store = JobStore(":memory:")
    store.add(JobRequest("sugar", 15.0, id="crashed"), status="running")
    store.add(JobRequest("sugar", 15.0, id="next"))
    daemon = Daemon(LAB, store, LIBRARY, POLICY, LoopClock())
    await daemon.start()
    try:
        job = store.get("crashed")
        assert job is not None and job["status"] == "interrupted"
        assert daemon.cell.state == "held" and "job crashed was interrupted" in daemon.cell.held_reason
        for _ in range(20):
            await asyncio.sleep(1.0)
        assert store.get("next")["status"] == "queued"  # type: ignore[index]
        await daemon.resume()
        assert (await _finished(store, "next"))["status"] == "done"
    finally:
        await daemon.stop()
        store.close()


# --- the scoop planner (issue 16) -------------------------------------------------------------------
async def test_a_lab_that_asks_for_the_cem_planner_gets_it_in_the_daemon() -> None:
    lab = LAB.model_copy(update={"scoop": LAB.scoop.model_copy(update={"planner": "cem"})})
    store = JobStore(":memory:")
    daemon = Daemon(lab, store, LIBRARY, POLICY, LoopClock())
    await daemon.start()
    try:
        job = await _finished(store, _submit(daemon))
        assert job["status"] == "done", job["note"]
        assert "scoop_plan" in _kinds(store, job["id"])  # planned on the bed, not Algorithm 2 alone
    finally:
        await daemon.stop()
        store.close()


def test_a_cem_planner_the_daemon_cannot_run_is_refused_before_any_job(tmp_path: Any) -> None:
    from powderbot.drivers.errors import ConfigError

    cem = LAB.scoop.model_copy(update={"planner": "cem"})
    camera = LAB.devices.camera.model_copy(update={"driver": "realsense"})
    real_camera = LAB.devices.model_copy(update={"camera": camera})

    def daemon(lab: Any, **kwargs: Any) -> Daemon:
        return Daemon(lab, JobStore(":memory:"), LIBRARY, POLICY, LoopClock(), **kwargs)

    with pytest.raises(ConfigError, match="needs the bed's height map"):
        daemon(LAB.model_copy(update={"scoop": cem, "devices": real_camera}))
    with pytest.raises(ConfigError, match="recording does not record the scoop planner's height maps"):
        daemon(LAB.model_copy(update={"scoop": cem}), record_dir=tmp_path)
    daemon(LAB, record_dir=tmp_path)  # Algorithm 2 records as before
