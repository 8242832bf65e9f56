"""The daemon's job lifecycle, in process on simulated time, pinned as behaviour (issue 22): a hold
requested during a job, resume cancelling a pending hold, the status recorded for each outcome,
cancel of a running job, abort while the devices are being built, crash recovery."""

from __future__ import annotations

import asyncio
import sqlite3
import threading
from collections.abc import AsyncIterator
from types import SimpleNamespace
from typing import Any

import pytest

from powderbot.controller import controller as controller_module
from powderbot.controller.lab.devices import build_devices
from powderbot.controller.policies import load_policy
from powderbot.controller.results import JobRejected, JobRequest
from powderbot.controller.service import daemon as daemon_module
from powderbot.controller.service.batch import BatchRequest, VialSpec
from powderbot.controller.service.daemon import Conflict, Daemon, JobNotFound
from powderbot.controller.service.store import JobStore
from powderbot.drivers.clock import LoopClock
from powderbot.drivers.errors import DeviceFault
from powderbot.drivers.testing import FakeBench
from tests.controller.cell import ScriptedPolicy
from tests.controller.service.bay import LAB, LIBRARY, Bay, bay_daemon, finished, until

pytestmark = pytest.mark.simtime

POLICY = load_policy(LAB.dispense.policy_model)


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


def _kinds(store: JobStore, job_id: str) -> list[str]:
    return [e["kind"] for e in store.events(job_id)]


def _submit(daemon: Daemon, material: str = "sugar", **kw: Any) -> str:
    job_id: str = daemon.submit(JobRequest(material, 15.0, **kw))["id"]
    return job_id


# --- hold and resume -------------------------------------------------------------------------------
async def test_a_hold_requested_during_a_job_waits_for_it_then_stops_the_queue(cell: tuple[Daemon, JobStore]) -> None:
    daemon, store = cell
    first, second = _submit(daemon), _submit(daemon)
    await until(lambda: daemon.current_job == first, "the first job to start")
    snapshot = await daemon.hold("lunch")
    assert snapshot["hold_pending"] is True and snapshot["state"] != "held"
    assert (await finished(store, first))["status"] == "done"  # the running job is not interrupted
    await until(lambda: daemon.cell.state == "held", "the cell to hold")
    assert daemon.snapshot()["held_reason"] == "lunch" and daemon.snapshot()["hold_pending"] is False
    for _ in range(50):
        await asyncio.sleep(1.0)
    assert store.get(second)["status"] == "queued"  # type: ignore[index]
    assert daemon.snapshot()["queued"] == 1
    await daemon.resume()
    assert (await finished(store, second))["status"] == "done"


async def test_resume_before_the_job_ends_cancels_the_pending_hold(cell: tuple[Daemon, JobStore]) -> None:
    daemon, store = cell
    first, second = _submit(daemon), _submit(daemon)
    await until(lambda: daemon.current_job == first, "the first job to start")
    await daemon.hold()
    snapshot = await daemon.resume()
    assert snapshot["hold_pending"] is False
    assert (await finished(store, first))["status"] == "done"
    assert (await finished(store, second))["status"] == "done"  # the queue went on: no hold happened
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
    assert (await finished(store, job))["status"] == "done"


# --- the status recorded for each outcome ----------------------------------------------------------
async def test_a_simulated_job_that_runs_to_its_end_is_done_with_its_result(cell: tuple[Daemon, JobStore]) -> None:
    daemon, store = cell
    job = await finished(store, _submit(daemon, seed=3))
    # Within tolerance or not (the simulated powder's numbers change), a job that ran to its end is done.
    assert job["status"] == "done" and job["outcome"] in ("ok", "out_of_tolerance")
    assert job["result"]["final_mg"] is not None
    assert job["sim"]["seed"] == 3
    kinds = _kinds(store, job["id"])
    assert kinds[0] == "job_status" and "sim_world" in kinds and "job_result" in kinds


async def test_a_depleted_container_is_failed_not_done_and_asks_for_a_refill(cell: tuple[Daemon, JobStore]) -> None:
    daemon, store = cell
    daemon.refill("sugar", 0.05)  # a nearly empty container
    job = await finished(store, _submit(daemon))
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
    job = await finished(store, _submit(daemon))
    assert job["status"] == "failed" and job["outcome"] is None
    assert job["note"] == "RuntimeError: no balance on /dev/ttyUSB0"
    statuses = [e["data"]["status"] for e in store.events(job["id"]) if e["kind"] == "job_status"]
    assert statuses == ["queued", "running", "failed"]
    assert daemon.current_job is None and daemon.cell.state == "idle"  # the next job may run
    monkeypatch.undo()
    assert (await finished(store, _submit(daemon)))["status"] == "done"


# --- cancel and abort ------------------------------------------------------------------------------
async def test_only_a_queued_job_can_be_cancelled(cell: tuple[Daemon, JobStore]) -> None:
    daemon, store = cell
    running, queued = _submit(daemon), _submit(daemon)
    await until(lambda: daemon.current_job == running, "the first job to start")
    with pytest.raises(Conflict, match=f"job {running} is running: only queued jobs can be cancelled"):
        daemon.cancel(running)
    assert daemon.cancel(queued)["status"] == "cancelled"
    with pytest.raises(Conflict):
        daemon.cancel(queued)
    with pytest.raises(JobNotFound):
        daemon.cancel("nope")
    assert (await finished(store, running))["status"] == "done"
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
    real = build_devices  # what the daemon calls, until it is patched below

    def slow(*args: Any, **kwargs: Any) -> Any:
        building.set()
        release.wait(30)
        return real(*args, **kwargs)

    monkeypatch.setattr(daemon_module, "build_devices", slow)
    job_id = _submit(daemon)
    await until(building.is_set, "the devices to be built")
    assert await daemon.abort() == job_id
    release.set()
    job = await finished(store, job_id)
    assert (job["status"], job["outcome"]) == ("aborted", "aborted")
    assert job["note"] == "aborted by operator before the job started (nothing moved)"
    assert "transition" not in _kinds(store, job_id)  # no controller ever ran
    assert daemon.current_job is None and daemon.abort_requested is False


async def test_abort_of_a_running_job_records_aborted(cell: tuple[Daemon, JobStore]) -> None:
    daemon, store = cell
    job_id = _submit(daemon)
    await until(
        lambda: daemon.controller is not None and daemon.controller.state.startswith("execute_dispense"),
        "dispensing",
    )
    assert await daemon.abort() == job_id
    job = await finished(store, job_id)
    assert (job["status"], job["outcome"]) == ("aborted", "aborted")
    assert daemon.cell.state == "idle"


async def test_stopping_the_daemon_mid_job_aborts_it_with_a_shutdown_note() -> None:
    store = JobStore(":memory:")
    daemon = Daemon(LAB, store, LIBRARY, POLICY, LoopClock())
    await daemon.start()
    try:
        job_id = _submit(daemon)
        await until(lambda: daemon.controller is not None and daemon.controller.state.startswith("execute"), "execute")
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
        assert (await finished(store, "next"))["status"] == "done"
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
        job = await finished(store, _submit(daemon))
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
    recording = daemon(LAB.model_copy(update={"scoop": cem}), record_dir=tmp_path)
    assert recording.lab.scoop.planner == "algorithm2"  # height maps are not recorded: Algorithm 2 scoops
    assert daemon(LAB.model_copy(update={"scoop": cem})).lab.scoop.planner == "cem"


# --- the daemon on a bench of fakes: jobs in milliseconds, decisions pinned -----------------------------
# The controller's fake devices (powderbot.drivers.testing): each job's cell is a scripted arm,
# gripper and balance; the fill of each scoop is scripted, and each shake pours what the test says.





async def test_a_job_on_target_is_done_with_its_statuses_and_sim_world_in_order(bay: Bay) -> None:
    job_id = bay.submit(seed=7)
    job = await bay.finished(job_id)
    assert (job["status"], job["outcome"], job["note"]) == ("done", "ok", None)
    assert bay.statuses(job_id) == ["queued", "running", "done"]
    kinds = [e["kind"] for e in bay.store.events(job_id)]
    assert kinds[:3] == ["job_status", "job_status", "sim_world"]
    assert kinds[-1] == "job_status" and "job_result" in kinds
    assert bay.data(job_id, "job_status")[0] == {"status": "queued", "material": "sugar", "target_mg": 15.0}
    assert bay.data(job_id, "job_status")[-1] == {"status": "done", "note": None}
    full_g = bay.built[0]["container_mass_g"]
    assert bay.data(job_id, "sim_world") == [{"seed": 7, "container_mass_g": full_g}]
    assert job["sim"] == {"seed": 7, "container_mass_g": full_g}
    assert bay.built[0]["seed"] == 7 and bay.built[0]["material"] == "sugar"
    assert bay.daemon.current_job is None and bay.daemon.controller is None and bay.daemon.cell.state == "idle"
    assert ("arm.close",) in bay.benches[0].calls  # the job's devices are closed after it


async def test_jobs_without_a_seed_draw_the_next_seeds_of_the_labs_stream(bay: Bay) -> None:
    from powderbot.drivers.sim.lab import SimStock

    first, second = bay.submit(), bay.submit()
    await bay.finished(first)
    await bay.finished(second)
    stream = SimStock(LAB)
    assert [b["seed"] for b in bay.built] == [stream.next_seed(), stream.next_seed()]


async def test_what_a_job_took_stays_out_of_the_container_for_the_next_job(bay: Bay) -> None:
    first = await bay.finished(bay.submit())
    full_g = first["sim"]["container_mass_g"]
    second = await bay.finished(bay.submit())
    assert second["sim"]["container_mass_g"] == pytest.approx(full_g - 0.015)  # 15 mg less
    assert bay.daemon.containers() == {"sugar": pytest.approx(full_g - 0.030)}
    assert bay.daemon.snapshot()["containers_g"] == bay.daemon.containers()


async def test_a_job_out_of_tolerance_is_done_and_its_result_says_it_missed(bay: Bay) -> None:
    bay.pour_mg = 20.0
    job = await bay.finished(bay.submit())
    assert (job["status"], job["outcome"]) == ("done", "out_of_tolerance")


async def test_a_depleted_job_is_failed_asks_for_a_refill_and_holds_the_cell(bay: Bay) -> None:
    bay.fills.fills = [3.0]
    lab = LAB.model_copy(update={"scoop": LAB.scoop.model_copy(update={"max_attempts": 1})})
    bay.daemon.lab = lab
    job_id = bay.submit()
    job = await bay.finished(job_id)
    assert (job["status"], job["outcome"]) == ("failed", "depleted")
    alert = [a for a in bay.data(job_id, "operator_alert") if a["alert"] == "refill_needed"]
    assert alert == [
        {
            "alert": "refill_needed",
            "material": "sugar",
            "message": 'the sugar container is depleted: POST /refill {"material": "sugar"} or '
            "`powderbot refill --material sugar`, then resume",
        }
    ]
    assert bay.daemon.cell.state == "held" and bay.store.held_reason() == job["result"]["reason"]
    waiting = bay.submit()
    for _ in range(20):
        await asyncio.sleep(1.0)
    assert bay.store.get(waiting)["status"] == "queued"  # type: ignore[index]
    bay.fills.fills = [22.0]
    await bay.daemon.resume()
    assert (await bay.finished(waiting))["status"] == "done"
    assert bay.store.held_reason() is None


async def test_a_device_fault_fails_the_job_and_holds_the_cell_with_its_reason(bay: Bay) -> None:
    def scale_dies(bench: FakeBench) -> None:
        bench.readings = []

        async def read_stable(timeout_s: float = 10.0) -> Any:
            raise DeviceFault("fake scale", "no reply")

        bench.scale_fault = DeviceFault("fake scale", "no reply")

    bay.on_build = scale_dies
    job_id = bay.submit()
    job = await bay.finished(job_id)
    assert (job["status"], job["outcome"]) == ("failed", "fault")
    assert bay.daemon.cell.state == "held"
    assert bay.daemon.snapshot()["held_reason"] == "DeviceFault: fake scale: no reply"
    assert bay.store.held_reason() == "DeviceFault: fake scale: no reply"  # a restart comes back held


async def test_a_device_that_fails_at_power_on_fails_the_job_as_a_fault_nothing_moved(bay: Bay) -> None:
    def no_gripper(bench: FakeBench) -> None:
        bench.open_fault = DeviceFault("fake gripper", "not responding")

    bay.on_build = no_gripper
    job_id = bay.submit()
    job = await bay.finished(job_id)
    reason = "power-on failed, nothing moved: DeviceFault: fake gripper: not responding"
    assert (job["status"], job["outcome"]) == ("failed", "fault")
    assert job["result"]["reason"] == reason
    assert bay.data(job_id, "job_result")[-1] == {"outcome": "fault", "reason": reason}
    assert bay.daemon.cell.state == "held"
    assert not [c for c in bay.benches[0].calls if c[0] == "move"]


async def test_an_abort_of_a_running_job_retreats_records_aborted_and_the_queue_goes_on(bay: Bay) -> None:
    bay.pour_mg = 0.5
    first, second = bay.submit(), bay.submit()
    await until(
        lambda: bay.daemon.controller is not None and bay.daemon.controller.state.startswith("execute_dispense"),
        "dispensing",
    )
    assert await bay.daemon.abort() == first
    job = await bay.finished(first)
    assert (job["status"], job["outcome"], job["note"]) == ("aborted", "aborted", None)
    bay.pour_mg = 5.0
    assert (await bay.finished(second))["status"] == "done"  # an abort does not hold the cell


async def test_an_abort_while_the_job_powers_on_waits_for_it_to_start_then_aborts(bay: Bay) -> None:
    job_id = bay.submit()
    await until(lambda: bay.daemon.controller is not None, "the controller")
    assert bay.daemon.controller is not None and bay.daemon.controller.job is None
    assert await bay.daemon.abort() == job_id
    job = await bay.finished(job_id)
    assert (job["status"], job["outcome"]) == ("aborted", "aborted")


async def test_a_second_abort_of_a_job_already_retreating_is_a_conflict(bay: Bay) -> None:
    bay.pour_mg = 0.5
    job_id = bay.submit()
    await until(
        lambda: bay.daemon.controller is not None and bay.daemon.controller.state.startswith("execute_dispense"),
        "dispensing",
    )
    await bay.daemon.abort()
    with pytest.raises(Conflict, match=f"^job {job_id} is already ending \\(retreat\\)$"):
        await bay.daemon.abort()
    job = await bay.finished(job_id)
    assert job["status"] == "aborted" and job["result"]["reason"] == "aborted by operator"


async def test_shutdown_mid_job_aborts_it_with_a_shutdown_note(monkeypatch: pytest.MonkeyPatch) -> None:
    bay = bay_daemon(monkeypatch)
    daemon, store = bay.daemon, bay.store
    bay.pour_mg = 0.5
    await daemon.start()
    try:
        job_id = bay.submit()
        executing = lambda: daemon.controller is not None and daemon.controller.state.startswith("execute")  # noqa: E731
        await until(executing, "execute")
    finally:
        await daemon.stop()
    job = store.get(job_id)
    assert job is not None and (job["status"], job["outcome"]) == ("aborted", "aborted")
    assert job["note"] == "aborted by daemon shutdown"
    assert job["result"] is not None
    assert job["result"]["reason"] == "aborted by daemon shutdown"  # the job's own reason too, not the operator
    store.close()


# --- hold, resume and the hold that outlives a restart -------------------------------------------------
async def test_a_hold_during_a_job_is_pending_until_it_ends_then_persisted(bay: Bay) -> None:
    first, second = bay.submit(), bay.submit()
    await until(lambda: bay.daemon.current_job == first, "the first job")
    snapshot = await bay.daemon.hold("lunch")
    assert snapshot["hold_pending"] is True and bay.daemon.hold_pending == "lunch"
    assert (await bay.finished(first))["status"] == "done"
    await until(lambda: bay.daemon.cell.state == "held", "the hold")
    assert bay.daemon.cell.held_reason == "lunch" and bay.store.held_reason() == "lunch"
    assert bay.store.get(second)["status"] == "queued"  # type: ignore[index]
    assert bay.daemon.hold_pending is None
    resumed = await bay.daemon.resume()
    assert resumed["held"] is False and bay.store.held_reason() is None
    assert (await bay.finished(second))["status"] == "done"


async def test_hold_without_a_reason_is_an_operator_hold_and_is_persisted(bay: Bay) -> None:
    snapshot = await bay.daemon.hold()
    assert (snapshot["state"], snapshot["held_reason"]) == ("held", "operator hold")
    assert bay.store.held_reason() == "operator hold"
    again = await bay.daemon.hold("other")
    assert again["held_reason"] == "operator hold"


async def test_hold_is_refused_while_the_cell_is_off() -> None:
    daemon = Daemon(LAB, JobStore(":memory:"), LIBRARY, ScriptedPolicy(), LoopClock())
    with pytest.raises(Conflict, match="^the cell is off; hold applies to an idle cell or a running queue$"):
        await daemon.hold()


async def test_a_restarted_daemon_comes_back_held_with_the_stored_reason(monkeypatch: pytest.MonkeyPatch) -> None:
    store = JobStore(":memory:")
    store.set_hold("maintenance")
    store.add(JobRequest("sugar", 15.0, id="waiting"))
    daemon = Daemon(LAB, store, LIBRARY, ScriptedPolicy(), LoopClock())
    await daemon.start()
    try:
        assert daemon.cell.state == "held" and daemon.cell.held_reason == "maintenance"
        for _ in range(10):
            await asyncio.sleep(1.0)
        assert store.get("waiting")["status"] == "queued"  # type: ignore[index]
        assert daemon.snapshot()["queued"] == 1
    finally:
        await daemon.stop()
        store.close()


async def test_take_jobs_before_start_is_an_error_and_a_daemon_started_without_it_waits() -> None:
    store = JobStore(":memory:")
    daemon = Daemon(LAB, store, LIBRARY, ScriptedPolicy(), LoopClock())
    with pytest.raises(RuntimeError, match=r"^Daemon.take_jobs\(\) before Daemon.start\(\)$"):
        daemon.take_jobs()
    await daemon.start(take_jobs=False)
    try:
        store.add(JobRequest("sugar", 15.0, id="early"))
        for _ in range(10):
            await asyncio.sleep(1.0)
        assert store.get("early")["status"] == "queued"  # type: ignore[index]
        assert daemon.cell.state == "idle"
    finally:
        await daemon.stop()
        store.close()


async def test_a_failed_store_write_alerts_and_holds_an_idle_cell_and_refuses_jobs(bay: Bay) -> None:
    bay.daemon._store_failed("the job store x cannot be written (disk full)")
    await until(lambda: bay.daemon.cell.state == "held", "the hold")
    reason = "the job store x cannot be written (disk full): free space (or release the database), then resume"
    assert bay.daemon.cell.held_reason == reason
    assert bay.data(None, "operator_alert")[-1] == {"alert": "store_write_failed", "message": reason}
    bay.store.failure = "the job store x cannot be written (disk full)"  # (the fake failure's write went through)
    with pytest.raises(
        Conflict,
        match=r"^the job store x cannot be written \(disk full\): no job is accepted until space is freed and the cell",
    ):
        bay.submit()
    bay.store.failure = None
    assert bay.daemon._tasks == set()  # the hold's task is let go once done
    bay.daemon._store_failed("again")  # already held: no second hold, none pending
    await asyncio.sleep(1.0)
    assert bay.daemon.cell.held_reason == reason and bay.daemon.hold_pending is None


async def test_a_store_failure_during_a_job_holds_the_cell_once_the_job_ends(bay: Bay) -> None:
    first, second = bay.submit(), bay.submit()
    await until(lambda: bay.daemon.current_job == first, "the first job")
    bay.daemon._store_failed("disk full")
    assert bay.daemon.hold_pending == "disk full: free space (or release the database), then resume"
    assert bay.data(first, "operator_alert")[-1]["alert"] == "store_write_failed"
    await bay.finished(first)
    await until(lambda: bay.daemon.cell.state == "held", "the hold")
    assert bay.store.get(second)["status"] == "queued"  # type: ignore[index]


async def test_resume_while_the_store_still_cannot_be_written_stays_held(
    bay: Bay, monkeypatch: pytest.MonkeyPatch
) -> None:
    await bay.daemon.hold("disk")
    bay.store.failure = "the job store x cannot be written (disk full)"
    monkeypatch.setattr(bay.store, "retry", lambda: False)
    with pytest.raises(Conflict, match=r"^still held: the job store x cannot be written \(disk full\); free space"):
        await bay.daemon.resume()
    assert bay.daemon.cell.state == "held"
    monkeypatch.setattr(bay.store, "retry", lambda: True)
    bay.store.failure = None
    assert (await bay.daemon.resume())["state"] == "idle"


# --- submit, cancel, refill --------------------------------------------------------------------------
async def test_submit_names_the_bad_field_and_queues_nothing(bay: Bay) -> None:
    with pytest.raises(JobRejected) as info:
        bay.daemon.submit(JobRequest("moondust", 15.0))
    assert info.value.field == "material" and "moondust" in str(info.value)
    with pytest.raises(JobRejected) as info:
        bay.daemon.submit(JobRequest("sugar", 15.0, mode="turbo"))
    assert info.value.field == "mode"
    batch = BatchRequest.of("sugar", [VialSpec(10.0)] * 9)
    with pytest.raises(JobRejected) as info:
        bay.daemon.submit(batch)
    assert info.value.field == "vials"
    assert bay.store.count() == 0


def test_a_recording_daemon_refuses_batches(tmp_path: Any) -> None:
    daemon = Daemon(LAB, JobStore(":memory:"), LIBRARY, ScriptedPolicy(), LoopClock(), record_dir=tmp_path)
    with pytest.raises(JobRejected) as info:
        daemon.submit(BatchRequest.of("sugar", [VialSpec(10.0), VialSpec(10.0)]))
    assert info.value.field == "vials"
    assert str(info.value).startswith("this daemon records every job as a session (--record)")
    assert daemon.store.count() == 0


def test_a_daemons_faults_option_replaces_the_lab_files(tmp_path: Any) -> None:
    from powderbot.drivers.faults import FaultsConfig

    faults = FaultsConfig()
    daemon = Daemon(LAB, JobStore(":memory:"), LIBRARY, ScriptedPolicy(), LoopClock(), faults=faults)
    assert daemon.lab.faults is faults
    assert Daemon(LAB, JobStore(":memory:"), LIBRARY, ScriptedPolicy(), LoopClock()).lab is LAB


async def test_cancel_of_a_job_being_claimed_is_a_conflict(bay: Bay) -> None:
    bay.store.add(JobRequest("sugar", 15.0, id="claimed"))
    bay.daemon._claiming = "claimed"
    with pytest.raises(Conflict, match="^job claimed is starting: abort it once it runs$"):
        bay.daemon.cancel("claimed")
    bay.daemon._claiming = None


async def test_cancel_records_the_operator_and_an_event(bay: Bay) -> None:
    await bay.daemon.hold()
    job_id = bay.submit()
    assert bay.daemon.cancel(job_id)["status"] == "cancelled"
    assert bay.store.get(job_id)["note"] == "cancelled by operator"  # type: ignore[index]
    assert bay.statuses(job_id) == ["queued", "cancelled"]
    with pytest.raises(Conflict, match=f"^job {job_id} is cancelled: only queued jobs can be cancelled"):
        bay.daemon.cancel(job_id)
    with pytest.raises(JobNotFound, match="^no job 'nope'$"):
        bay.daemon.job("nope")


async def test_refill_fills_a_container_for_the_next_job_and_says_what_it_held(bay: Bay) -> None:
    await bay.finished(bay.submit())
    before = bay.daemon.containers()["sugar"]
    answer = bay.daemon.refill("SUGAR", 12.5)
    assert answer == {"material": "sugar", "before_g": pytest.approx(before), "container_mass_g": 12.5}
    assert bay.data(None, "refill")[-1] == answer
    assert bay.daemon.containers()["sugar"] == 12.5
    job = await bay.finished(bay.submit())
    assert job["sim"]["container_mass_g"] == 12.5
    with pytest.raises(JobRejected) as info:
        bay.daemon.refill("sugar", 0.0)
    assert info.value.field == "mass_g"
    with pytest.raises(JobRejected) as info:
        bay.daemon.refill("moondust")
    assert info.value.field == "material"


async def test_refill_of_the_container_a_job_is_using_waits_for_the_job(bay: Bay) -> None:
    bay.pour_mg = 0.5
    job_id = bay.submit()
    await until(lambda: bay.daemon.controller is not None, "the job")
    with pytest.raises(Conflict, match=f"^job {job_id} is using the sugar container: refill after it ends$"):
        bay.daemon.refill("sugar")
    bay.daemon.refill("flour")  # another container: fine
    await bay.daemon.abort()
    await bay.finished(job_id)
    bay.daemon.refill("sugar")


def test_a_real_lab_is_refilled_by_hand() -> None:
    arm = LAB.devices.arm.model_copy(update={"driver": "franky"})
    real = LAB.model_copy(update={"devices": LAB.devices.model_copy(update={"arm": arm})})
    daemon = Daemon(real, JobStore(":memory:"), LIBRARY, ScriptedPolicy(), LoopClock())
    assert daemon.stock is None and daemon.containers() == {}
    with pytest.raises(Conflict, match="^this lab's arm is real: refill the container by hand, then resume$"):
        daemon.refill("sugar")


async def test_the_snapshot_says_what_the_cell_is_doing(bay: Bay) -> None:
    snap = bay.daemon.snapshot()
    assert snap == {
        "state": "idle",
        "held": False,
        "held_reason": "",
        "hold_pending": False,
        "current_job": None,
        "queued": 0,
        "lab": LAB.name,
        "simulated": True,
        "speedup": 1.0,
        "containers_g": {},
    }


# --- batches in the daemon -------------------------------------------------------------------------
async def test_a_batch_is_one_job_doses_its_vials_and_reports_each(bay: Bay) -> None:
    batch = BatchRequest.of("sugar", [VialSpec(10.0), VialSpec(10.0)])
    queued = bay.daemon.submit(batch)
    assert bay.data(batch.id, "job_status")[0]["vials"] == 2
    job = await bay.finished(queued["id"])
    assert (job["status"], job["outcome"]) == ("done", "ok")
    result = bay.data(batch.id, "batch_result")
    assert len(result) == 1 and result[0]["outcome"] == "ok" and len(result[0]["vials"]) == 2
    assert len(bay.benches) == 1  # one trip


async def test_a_depleted_batch_queues_its_remaining_vials_first_and_says_so(bay: Bay) -> None:
    bay.fills.fills = [3.0]
    bay.daemon.lab = LAB.model_copy(update={"scoop": LAB.scoop.model_copy(update={"max_attempts": 1})})
    await bay.daemon.hold()
    batch = BatchRequest.of("sugar", [VialSpec(10.0)] * 3)
    bay.daemon.submit(batch)
    other = bay.submit()
    await bay.daemon.resume()
    job = await bay.finished(batch.id)
    assert (job["status"], job["outcome"]) == ("failed", "depleted")
    remainder = [j for j in bay.store.with_status("queued") if j["request"].get("remainder_of") == batch.id]
    assert len(remainder) == 1
    rest = remainder[0]
    assert job["note"] == f"3 vial(s) queued as job {rest['id']}"
    assert bay.data(batch.id, "batch_result")[0]["remainder"] == rest["id"]
    alert = [a for a in bay.data(batch.id, "operator_alert") if a["alert"] == "refill_needed"][0]
    assert alert["message"].endswith(
        f", then resume (the batch's 3 vial(s) left wait as job {rest['id']}, which runs first: cancel it to skip them)"
    )
    assert bay.daemon.cell.state == "held"
    bay.fills.fills = [22.0]
    bay.daemon.lab = LAB
    await bay.daemon.resume()
    await bay.finished(rest["id"])
    await bay.finished(other)
    started = [e["job_id"] for e in bay.store.events_after(0, limit=100_000)
               if e["kind"] == "job_status" and e["data"]["status"] == "running"]
    assert started.index(rest["id"]) < started.index(other)  # the remainder runs first


async def test_an_aborted_batch_queues_nothing(bay: Bay) -> None:
    bay.pour_mg = 0.5
    batch = BatchRequest.of("sugar", [VialSpec(10.0)] * 2)
    bay.daemon.submit(batch)
    await until(
        lambda: bay.daemon.controller is not None and bay.daemon.controller.state.startswith("execute_dispense"),
        "dispensing",
    )
    await bay.daemon.abort()
    job = await bay.finished(batch.id)
    assert job["status"] == "aborted" and job["note"] is None
    assert bay.store.with_status("queued") == []


# --- crash recovery, fast --------------------------------------------------------------------------
async def test_a_crash_mid_job_is_recorded_interrupted_with_an_event_and_the_reason() -> None:
    store = JobStore(":memory:")
    store.add(JobRequest("sugar", 15.0, id="a"), status="running")
    store.add(JobRequest("sugar", 15.0, id="b"), status="running")
    daemon = Daemon(LAB, store, LIBRARY, ScriptedPolicy(), LoopClock())
    await daemon.start()
    try:
        reason = "interrupted: the daemon stopped while the job was in starting; no result was recorded"
        for job_id in ("a", "b"):
            job = store.get(job_id)
            assert job is not None and (job["status"], job["outcome"], job["note"]) == ("interrupted", "fault", reason)
            assert [e["data"] for e in store.events(job_id) if e["kind"] == "job_status"] == [
                {"status": "interrupted", "reason": reason}
            ]
        assert daemon.cell.held_reason == (
            "job a, b was interrupted by a daemon crash: make the cell safe, then resume"
        )
        assert store.held_reason() == daemon.cell.held_reason
    finally:
        await daemon.stop()
        store.close()


async def test_a_batch_a_crash_stopped_before_dispensing_is_queued_again_once() -> None:
    store = JobStore(":memory:")
    batch = BatchRequest.of("sugar", [VialSpec(10.0)] * 2, seed=1)
    store.add(batch, status="running")
    daemon = Daemon(LAB, store, LIBRARY, ScriptedPolicy(), LoopClock())
    await daemon.start()
    await daemon.stop()
    queued = store.with_status("queued")
    assert [q["request"]["remainder_of"] for q in queued] == [batch.id]
    assert len(queued[0]["request"]["vials"]) == 2
    assert store.get(batch.id)["status"] == "interrupted"  # type: ignore[index]
    remainder_events = [e["data"] for e in store.events(queued[0]["id"]) if e["kind"] == "job_status"]
    assert remainder_events == [
        {"status": "queued", "material": "sugar", "target_mg": 20.0, "vials": 2, "remainder_of": batch.id}
    ]
    # The daemon dies again (the remainder is already queued): a restart does not queue it twice.
    store.set_status(batch.id, "running")
    again = Daemon(LAB, store, LIBRARY, ScriptedPolicy(), LoopClock())
    await again.start(take_jobs=False)
    await again.stop()
    assert len(store.with_status("queued")) == 1
    store.close()


def test_an_event_for_another_job_leaves_the_current_jobs_id(bay: Bay) -> None:
    bus = bay.daemon.events
    bus.job_id = "current"
    bay.daemon._emit_for("other", "note", x=1)
    assert bus.job_id == "current"
    assert [e["job_id"] for e in bay.store.events_after(0, limit=100_000) if e["kind"] == "note"] == ["other"]


async def test_resume_during_a_job_cancels_the_pending_hold_and_the_queue_goes_on(bay: Bay) -> None:
    first, second = bay.submit(), bay.submit()
    await until(lambda: bay.daemon.current_job == first, "the first job")
    await bay.daemon.hold("later")
    assert (await bay.daemon.resume())["hold_pending"] is False
    assert (await bay.finished(first))["status"] == "done"
    assert (await bay.finished(second))["status"] == "done"
    assert bay.data(None, "hold") == [] and bay.store.held_reason() is None


async def test_a_job_whose_devices_cannot_be_built_fails_with_the_error_and_the_next_job_runs(bay: Bay) -> None:
    def broken(bench: FakeBench) -> None:
        raise RuntimeError("no balance on /dev/ttyUSB0")

    bay.on_build = broken
    job_id = bay.submit()
    job = await bay.finished(job_id)
    assert (job["status"], job["outcome"], job["note"]) == ("failed", None, "RuntimeError: no balance on /dev/ttyUSB0")
    assert bay.statuses(job_id) == ["queued", "running", "failed"]
    assert bay.data(job_id, "job_status")[-1] == {"status": "failed", "note": job["note"]}
    assert bay.daemon.cell.state == "idle" and bay.daemon.current_job is None and bay.daemon._job_material is None
    bay.on_build = None
    assert (await bay.finished(bay.submit()))["status"] == "done"


# --- what the daemon wraps around each job ---------------------------------------------------------------
async def test_every_motion_of_a_job_is_on_the_event_bus(bay: Bay) -> None:
    job_id = bay.submit()
    await bay.finished(job_id)
    motions = bay.data(job_id, "arm_motion")
    assert motions and {m["motion"] for m in motions} >= {"shake"}


async def test_a_recording_daemon_records_each_job_into_its_own_session_folder(
    bay: Bay, monkeypatch: pytest.MonkeyPatch, tmp_path: Any
) -> None:
    recorded: list[tuple[Any, ...]] = []

    def start_recording(devices: Any, session_dir: Any, lab: Any, material: Any, request: Any, policy: Any,
                        lab_dir: Any, **kw: Any) -> Any:  # fmt: skip
        recorded.append((session_dir, lab, material.name, request.id, policy, lab_dir, kw))
        return devices

    monkeypatch.setattr(daemon_module, "start_recording", start_recording)
    bay.daemon.record_dir, bay.daemon.lab_dir = tmp_path, tmp_path / "labs"
    job_id = bay.submit()
    assert (await bay.finished(job_id))["status"] == "done"
    assert recorded == [
        (tmp_path / job_id, bay.daemon.lab, "sugar", job_id, LAB.dispense.policy_model, tmp_path / "labs",
         {"embed_policy": True}),
    ]  # fmt: skip


def test_on_a_real_time_loop_the_store_is_called_on_its_worker_thread_not_the_loop() -> None:
    daemon = Daemon(LAB, JobStore(":memory:"), LIBRARY, ScriptedPolicy(), LoopClock())

    async def where() -> tuple[str, str]:
        return threading.current_thread().name, await daemon._db(lambda: threading.current_thread().name)

    loop_thread, store_thread = asyncio.run(where())
    assert store_thread.startswith("jobstore") and store_thread != loop_thread
    daemon._db_pool.shutdown()


async def test_a_store_failure_reported_from_the_writer_thread_holds_the_cell(bay: Bay) -> None:
    assert bay.store.on_failure is not None
    writer = threading.Thread(target=bay.store.on_failure, args=("the job store x cannot be written (disk full)",))
    writer.start()
    writer.join()
    await until(lambda: bay.daemon.cell.state == "held", "the hold")
    assert bay.daemon.cell.held_reason.startswith("the job store x cannot be written (disk full): free space")


def _disk_full() -> None:
    raise sqlite3.OperationalError("database or disk is full")


async def test_a_daemon_started_on_a_store_that_already_failed_starts_held() -> None:
    # A store whose disk is really full (every write fails), not a `failure` string on a working store:
    # the daemon's first writes are flushed by the background writer, and on a working store that flush
    # succeeds and clears the failure, a race the daemon's start could lose on a busy machine.
    store = JobStore(":memory:")
    store.fault_hook = _disk_full
    store.set_hold(None)  # a write before the daemon (no hold): it fails and stays pending
    assert store.failure is not None and store.pending == 1
    daemon = Daemon(LAB, store, LIBRARY, ScriptedPolicy(), LoopClock())
    await daemon.start()
    try:
        await until(lambda: daemon.cell.state == "held", "the hold")
        assert daemon.cell.held_reason.startswith("the job store :memory: cannot be written (database or disk is full)")
    finally:
        store.fault_hook = None
        assert store.retry()
        await daemon.stop()
        store.close()


async def test_a_batch_remainder_doses_the_rack_positions_its_batch_did_not_reach(bay: Bay) -> None:
    batch = BatchRequest.of("sugar", [VialSpec(10.0)], first_vial=2)
    bay.daemon.submit(batch)
    await bay.finished(batch.id)
    third = LAB.locations.vials[2].pose().position()
    assert any(p.position() == third and p.pitch_deg == 10.0 for p in bay.benches[0].moves())
    first = LAB.locations.vials[0].pose().position()
    assert not any(p.position() == first and p.pitch_deg == 10.0 for p in bay.benches[0].moves())


async def test_a_job_claimed_as_the_daemon_stops_goes_back_to_the_queue(
    bay: Bay, monkeypatch: pytest.MonkeyPatch
) -> None:
    real_claim = bay.store.claim

    def claim_then_stop(job_id: str) -> bool:
        claimed = real_claim(job_id)
        bay.daemon._stopping = True  # the daemon began to stop during the claim
        return claimed

    monkeypatch.setattr(bay.store, "claim", claim_then_stop)
    job_id = bay.submit()
    for _ in range(10):
        await asyncio.sleep(1.0)
    assert bay.store.get(job_id)["status"] == "queued"  # type: ignore[index]
    assert bay.statuses(job_id) == ["queued"] and bay.benches == []


async def test_a_batch_aborted_while_its_devices_are_built_queues_nothing_and_says_nothing_moved(bay: Bay) -> None:
    building, release = threading.Event(), threading.Event()

    def slow(bench: FakeBench) -> None:
        building.set()
        release.wait(10)

    bay.on_build = slow
    batch = BatchRequest.of("sugar", [VialSpec(10.0)] * 2)
    bay.daemon.submit(batch)
    await until(building.is_set, "the devices to be built")
    assert await bay.daemon.abort() == batch.id
    release.set()
    job = await bay.finished(batch.id)
    assert (job["status"], job["outcome"]) == ("aborted", "aborted")
    assert job["note"] == "aborted by operator before the job started (nothing moved)"
    assert bay.store.with_status("queued") == []
    assert bay.data(batch.id, "batch_result")[0]["outcome"] == "aborted"
    assert job["result"]["tolerance_mg"] == LAB.dispense.tolerance_mg


async def test_a_single_job_aborted_while_its_devices_are_built_keeps_its_own_tolerance(bay: Bay) -> None:
    building, release = threading.Event(), threading.Event()

    def slow(bench: FakeBench) -> None:
        building.set()
        release.wait(10)

    bay.on_build = slow
    job_id = bay.submit(tolerance_mg=1.5)
    await until(building.is_set, "the devices to be built")
    await bay.daemon.abort()
    release.set()
    job = await bay.finished(job_id)
    assert job["result"]["tolerance_mg"] == 1.5 and job["result"]["outcome"] == "aborted"
    assert job["result"]["reason"] == "aborted by operator before the job started (nothing moved)"
    assert bay.benches == [] or not [c for c in bay.benches[0].calls if c[0] == "move"]


async def test_a_batch_stopped_by_shutdown_queues_its_remaining_vials(monkeypatch: pytest.MonkeyPatch) -> None:
    bay = bay_daemon(monkeypatch)
    daemon, store = bay.daemon, bay.store
    bay.pour_mg = 0.5
    await daemon.start()
    batch = BatchRequest.of("sugar", [VialSpec(10.0)] * 3)
    try:
        daemon.submit(batch)
        dispensing = lambda: daemon.controller is not None and daemon.controller.state.startswith("execute_dispense")  # noqa: E731
        await until(dispensing, "dispensing")
    finally:
        await asyncio.wait_for(daemon.stop(), 3600)
    job = store.get(batch.id)
    rest = store.with_status("queued")
    assert job is not None and job["status"] == "aborted" and len(rest) == 1
    assert len(rest[0]["request"]["vials"]) == 2 and rest[0]["request"]["first_vial"] == 1
    assert job["note"] == f"aborted by daemon shutdown; 2 vial(s) queued as job {rest[0]['id']}"
    store.close()


# --- more edges of the daemon's lifecycle -------------------------------------------------------------
async def test_a_restarted_daemon_continues_the_seed_stream_after_the_stored_jobs(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from powderbot.drivers.sim.lab import SimStock

    store = JobStore(":memory:")
    store.add(JobRequest("sugar", 15.0, id="old1"), status="done")
    store.add(JobRequest("sugar", 15.0, id="old2"), status="done")
    bay = bay_daemon(monkeypatch, store=store)
    await bay.daemon.start()
    try:
        await bay.finished(bay.submit())
    finally:
        await asyncio.wait_for(bay.daemon.stop(), 3600)
    stream = SimStock(LAB)
    seeds = [stream.next_seed() for _ in range(3)]
    assert bay.built[0]["seed"] == seeds[2]
    store.close()


async def test_a_held_cell_without_a_reason_is_stored_as_held(bay: Bay) -> None:
    await bay.daemon.hold()
    bay.daemon.cell.held_reason = ""
    bay.daemon._sync_hold()
    assert bay.store.held_reason() == "held"


async def test_a_store_failure_before_the_cell_is_up_holds_it_once_it_is(bay: Bay) -> None:
    bay.daemon.cell = SimpleNamespace(state="off", held_reason="")
    bay.daemon._store_failed("disk full")
    assert bay.daemon.hold_pending == "disk full: free space (or release the database), then resume"


async def test_a_job_that_fails_after_powder_moved_still_takes_it_out_of_the_container(
    bay: Bay, monkeypatch: pytest.MonkeyPatch
) -> None:
    class Breaks(controller_module.WeighingController):
        async def run_job(self, request: Any, *args: Any, **kw: Any) -> Any:
            await super().run_job(request, *args, **kw)
            raise RuntimeError("the result could not be read")

    full_g = bay.daemon.containers().get("sugar")
    monkeypatch.setattr(daemon_module, "WeighingController", Breaks)
    job_id = bay.submit()
    job = await bay.finished(job_id)
    assert (job["status"], job["note"]) == ("failed", "RuntimeError: the result could not be read")
    first_g = job["sim"]["container_mass_g"]
    assert full_g is None and bay.daemon.containers()["sugar"] == pytest.approx(first_g - 0.015)


async def test_a_real_labs_depletion_alert_asks_for_a_refill_by_hand(monkeypatch: pytest.MonkeyPatch) -> None:
    arm = LAB.devices.arm.model_copy(update={"driver": "franky"})
    real = LAB.model_copy(
        update={
            "devices": LAB.devices.model_copy(update={"arm": arm}),
            "scoop": LAB.scoop.model_copy(update={"max_attempts": 1}),
        }
    )
    bay = bay_daemon(monkeypatch, lab=real)
    bay.fills.fills = [3.0]
    await bay.daemon.start()
    try:
        job_id = bay.submit()
        job = await bay.finished(job_id)
        assert job["outcome"] == "depleted" and job["sim"] is None
        alert = [a for a in bay.data(job_id, "operator_alert") if a["alert"] == "refill_needed"]
        assert alert[0]["message"] == "the sugar container is depleted: refill it by hand, then resume"
        assert bay.built[0]["seed"] is None and bay.built[0]["container_mass_g"] is None
    finally:
        await asyncio.wait_for(bay.daemon.stop(), 3600)
        bay.store.close()


@pytest.mark.parametrize("vials", [0, 3])
async def test_shutdown_while_a_job_is_built_ends_it_aborted_before_anything_moved(
    monkeypatch: pytest.MonkeyPatch, vials: int
) -> None:
    bay = bay_daemon(monkeypatch)
    building, release = threading.Event(), threading.Event()

    def slow(bench: FakeBench) -> None:
        building.set()
        release.wait(10)

    bay.on_build = slow
    await bay.daemon.start()
    request = BatchRequest.of("sugar", [VialSpec(10.0)] * vials) if vials else JobRequest("sugar", 15.0)
    try:
        bay.daemon.submit(request)
        await until(building.is_set, "the devices to be built")
        stopping = asyncio.ensure_future(bay.daemon.stop())
        await until(lambda: bay.daemon.abort_requested, "the abort")
        release.set()
        await until(stopping.done, "the daemon to stop")  # wall time: the build is a thread
        await stopping
    finally:
        release.set()
    job = bay.store.get(request.id)
    assert job is not None and job["status"] == "aborted"
    note = "aborted by daemon shutdown before the job started (nothing moved)"
    if vials:
        rest = bay.store.with_status("queued")
        assert len(rest) == 1 and len(rest[0]["request"]["vials"]) == 3  # nothing was dosed: all of it again
        assert job["note"] == f"{note}; 3 vial(s) queued as job {rest[0]['id']}"
    else:
        assert job["note"] == note
    bay.store.close()


async def test_an_abort_of_a_job_whose_controller_is_gone_is_already_ending(bay: Bay) -> None:
    bay.daemon.current_job, bay.daemon.controller, bay.daemon._starting = "x", None, False
    with pytest.raises(Conflict, match="^job x is already ending$"):
        await bay.daemon.abort()
    bay.daemon.current_job = None


async def test_each_job_gets_the_scoop_planner_built_for_its_material_devices_and_seed(
    bay: Bay, monkeypatch: pytest.MonkeyPatch, tmp_path: Any
) -> None:
    asked: list[tuple[Any, ...]] = []

    def build_scoop_planner(lab: Any, material: Any, devices: Any, seed: Any, lab_dir: Any) -> None:
        asked.append((lab, material.name, devices.arm, seed, lab_dir))

    monkeypatch.setattr(daemon_module, "build_scoop_planner", build_scoop_planner)
    bay.daemon.lab_dir = tmp_path
    await bay.finished(bay.submit(seed=5))
    assert asked == [(bay.daemon.lab, "sugar", bay.benches[0], 5, tmp_path)]


async def test_the_lab_folder_given_to_the_daemon_is_where_each_jobs_planner_looks(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Any
) -> None:
    bay = bay_daemon(monkeypatch, lab_dir=tmp_path)
    folders: list[Any] = []
    monkeypatch.setattr(daemon_module, "build_scoop_planner", lambda *args: folders.append(args[4]))
    await bay.daemon.start()
    try:
        await bay.finished(bay.submit())
    finally:
        await asyncio.wait_for(bay.daemon.stop(), 3600)
        bay.store.close()
    assert folders == [tmp_path]
