"""An operator's hold outlives the daemon: asked for while a job runs, it is on disk at once, so a
shutdown (SIGTERM: the job is aborted) restarts held with the operator's reason, and a crash
(kill -9: the job is interrupted) keeps that reason and adds its own."""

from __future__ import annotations

import pytest

from powderbot.controller.results import JobRequest
from powderbot.controller.service.daemon import Daemon
from powderbot.controller.service.store import JobStore
from powderbot.drivers.clock import LoopClock
from tests.controller.cell import ScriptedPolicy
from tests.controller.service.bay import LAB, LIBRARY, bay_daemon, job_status, until

pytestmark = pytest.mark.simtime


async def test_a_hold_asked_for_during_a_job_survives_a_shutdown_with_its_reason(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    bay = bay_daemon(monkeypatch)
    bay.pour_mg = 0.5  # a long dispense: the job is still running when the hold and the shutdown come
    daemon, store = bay.daemon, bay.store
    await daemon.start()
    first, second = bay.submit(), bay.submit()
    await until(lambda: daemon.current_job == first and daemon.controller is not None, "the first job", wall_s=60)
    await daemon.hold("lunch")
    assert store.held_reason() == "lunch"  # on disk before the job ends
    await daemon.stop()
    assert job_status(store, first) == "aborted"
    again = Daemon(LAB, store, LIBRARY, ScriptedPolicy(), LoopClock())
    await again.start()
    try:
        assert (again.cell.state, again.cell.held_reason) == ("held", "lunch")
        assert job_status(store, second) == "queued"  # the queue waits for the operator
    finally:
        await again.stop()
        store.close()


async def test_a_crash_keeps_the_operators_hold_reason_and_adds_its_own() -> None:
    store = JobStore(":memory:")
    store.add(JobRequest("sugar", 15.0, id="a"), status="running")
    store.set_hold("lunch")  # asked for while job a ran; then kill -9
    daemon = Daemon(LAB, store, LIBRARY, ScriptedPolicy(), LoopClock())
    await daemon.start()
    try:
        crash = "job a was interrupted by a daemon crash: make the cell safe, then resume"
        assert daemon.cell.held_reason == f"lunch; {crash}"
        assert store.held_reason() == daemon.cell.held_reason
    finally:
        await daemon.stop()
        store.close()


async def test_resume_before_the_job_ends_clears_the_persisted_pending_hold(monkeypatch: pytest.MonkeyPatch) -> None:
    bay = bay_daemon(monkeypatch)
    bay.pour_mg = 0.5
    daemon, store = bay.daemon, bay.store
    await daemon.start()
    try:
        job_id = bay.submit()
        await until(lambda: daemon.current_job == job_id, "the job", wall_s=60)
        await daemon.hold("lunch")
        assert store.held_reason() == "lunch"
        await daemon.resume()
        assert store.held_reason() is None and daemon.hold_pending is None
        await bay.finished(job_id)
        assert daemon.cell.state == "idle"
    finally:
        await daemon.stop()
        store.close()
