"""Issue 19, the daemon: holds persist in the store, a failed write holds the cell and the queue
recovers after space returns and resume, a power-on failure is a `fault` with the device's error,
and the event loop never waits on SQLite."""

from __future__ import annotations

import asyncio
import sqlite3
import threading
from pathlib import Path
from typing import Any

import pytest

from powderbot.controller.lab.config import load_lab
from powderbot.controller.policies import load_policy
from powderbot.controller.results import JobRequest
from powderbot.controller.service.daemon import Conflict, Daemon
from powderbot.controller.service.store import JobStore
from powderbot.drivers.clock import LoopClock
from powderbot.drivers.faults import FaultsConfig
from powderbot.drivers.lab.materials import builtin_library
from tests.controller.service.bay import finished, until

LAB = load_lab()
LIBRARY = builtin_library()
POLICY = load_policy(LAB.dispense.policy_model)


def _daemon(store: JobStore, **kw: Any) -> Daemon:
    return Daemon(LAB, store, LIBRARY, POLICY, LoopClock(), **kw)


@pytest.mark.simtime
async def test_an_operator_hold_survives_a_restart_and_the_queued_job_waits_for_resume(tmp_path: Path) -> None:
    db = tmp_path / "jobs.sqlite"
    store = JobStore(db, synchronous="NORMAL")
    daemon = _daemon(store)
    await daemon.start()
    await daemon.hold("calibrating the balance")
    job_id = daemon.submit(JobRequest("sugar", 15.0))["id"]
    await daemon.stop()
    store.close()

    store = JobStore(db, synchronous="NORMAL")
    daemon = _daemon(store)
    await daemon.start()
    try:
        assert daemon.cell.state == "held" and daemon.cell.held_reason == "calibrating the balance"
        await asyncio.sleep(2.0)
        assert store.get(job_id)["status"] == "queued"  # type: ignore[index]
        await daemon.resume()
        assert (await finished(store, job_id))["status"] == "done"
    finally:
        await daemon.stop()
        store.close()
    store = JobStore(db)
    assert store.held_reason() is None  # resumed: the next start is not held
    store.close()


@pytest.mark.simtime
async def test_a_crash_then_two_restarts_stays_held_with_the_job_interrupted(tmp_path: Path) -> None:
    db = tmp_path / "jobs.sqlite"
    store = JobStore(db)
    store.add(JobRequest("sugar", 15.0, id="crashed"), status="running")  # what kill -9 leaves
    store.add(JobRequest("sugar", 15.0, id="next"))
    store.close()
    for _ in range(2):  # the second restart, without a resume, must still be held
        store = JobStore(db, synchronous="NORMAL")
        daemon = _daemon(store)
        await daemon.start()
        try:
            assert daemon.cell.state == "held" and "job crashed was interrupted" in daemon.cell.held_reason
            assert store.get("crashed")["status"] == "interrupted"  # type: ignore[index]
            await asyncio.sleep(1.0)
            assert store.get("next")["status"] == "queued"  # type: ignore[index]
        finally:
            await daemon.stop()
            store.close()


@pytest.mark.simtime
async def test_a_fault_hold_survives_a_restart(tmp_path: Path) -> None:
    db = tmp_path / "jobs.sqlite"
    store = JobStore(db, synchronous="NORMAL")
    daemon = _daemon(store, faults=FaultsConfig(gripper_fault=1.0))
    await daemon.start()
    job = await finished(store, daemon.submit(JobRequest("sugar", 15.0))["id"])
    await daemon.stop()
    store.close()
    # the power-on failure: a fault with the device's own error, not "controller is held"
    assert (job["status"], job["outcome"]) == ("failed", "fault")
    assert "power-on failed" in job["result"]["reason"] and "fault 0x0B" in job["result"]["reason"]
    store = JobStore(db, synchronous="NORMAL")
    daemon = _daemon(store)
    await daemon.start()
    try:
        assert daemon.cell.state == "held" and "fault 0x0B" in daemon.cell.held_reason
    finally:
        await daemon.stop()
        store.close()


@pytest.mark.simtime
async def test_a_full_disk_holds_the_cell_with_an_alert_and_the_queue_recovers_after_space_and_resume(
    tmp_path: Path,
) -> None:
    db = tmp_path / "jobs.sqlite"
    store = JobStore(db, synchronous="NORMAL")
    daemon = _daemon(store)
    alerts: list[dict[str, Any]] = []
    queue = daemon.events.subscribe()
    await daemon.start()
    try:
        first = daemon.submit(JobRequest("sugar", 15.0))["id"]
        second = daemon.submit(JobRequest("sugar", 15.0))["id"]
        await until(lambda: daemon.current_job == first, "the first job to start")
        pages = store._db.execute("PRAGMA page_count").fetchone()[0]
        store._db.execute(f"PRAGMA max_page_count={pages}")  # SQLITE_FULL from the next new page on
        await until(lambda: store.failure is not None, "a failed write")
        await until(lambda: daemon.current_job is None, "the first job to end")
        await until(lambda: daemon.cell.state == "held", "the cell to hold")
        assert "disk is full" in daemon.cell.held_reason and "then resume" in daemon.cell.held_reason
        while not queue.empty():
            event = queue.get_nowait()
            if event.kind == "operator_alert":
                alerts.append(event.data)
        assert any(a["alert"] == "store_write_failed" and "disk is full" in a["message"] for a in alerts)
        with pytest.raises(Conflict, match="disk is full"):
            daemon.submit(JobRequest("sugar", 15.0))
        with pytest.raises(Conflict, match="still held"):
            await daemon.resume()
        assert store.get(second)["status"] == "queued"  # type: ignore[index]
        store._db.execute("PRAGMA max_page_count=1073741823")  # space returns
        await daemon.resume()
        assert (await finished(store, second))["status"] == "done"
    finally:
        await daemon.stop()
        store.close()
    store = JobStore(db)  # nothing written while the disk was full is lost
    job = store.get(first)
    assert job is not None and job["status"] in ("done", "failed") and job["outcome"] is not None
    kinds = [e["kind"] for e in store.events(first)]
    assert kinds[-1] == "job_status" and "job_result" in kinds
    store.close()


def test_event_writes_never_wait_for_a_locked_database(tmp_path: Path) -> None:
    """A database locked by another process stalls the writer thread, not the caller (the loop)."""
    db = tmp_path / "jobs.sqlite"
    store = JobStore(db, synchronous="NORMAL", timeout_s=5.0)
    store.start_writer()
    store.add(JobRequest("sugar", 15.0, id="j"))
    assert store.drain()
    other = sqlite3.connect(db, isolation_level=None, timeout=0)
    other.execute("BEGIN EXCLUSIVE")
    writes: list[int] = []  # the threads that ran a statement on the write connection
    connection = store._db

    class Watched:
        def execute(self, *args: object) -> object:
            writes.append(threading.get_ident())
            return connection.execute(*args)  # type: ignore[arg-type]

        def __getattr__(self, name: str) -> object:
            return getattr(connection, name)

    store._db = Watched()  # type: ignore[assignment]
    for i in range(50):
        store.append_event("j", "scale_reading", {"mass_mg": float(i)})
        store.set_status("j", "running")
        assert store.get("j")["status"] == "running"  # type: ignore[index]
    assert len(store.events("j")) == 50  # readable while still pending
    assert threading.get_ident() not in writes  # the caller never touched the locked file
    store._db = connection
    other.execute("COMMIT")
    other.close()
    assert store.drain(15.0)
    store.close()
    check = JobStore(db)
    assert [e["data"]["mass_mg"] for e in check.events("j")] == [float(i) for i in range(50)]
    check.close()
