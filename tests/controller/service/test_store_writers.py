"""Several processes on one job store (two `weigh` runs, a daemon beside a `weigh`): every job and
every event is in the file exactly once, numbered by the store in one sequence, and no writer fails."""

from __future__ import annotations

import asyncio
import multiprocessing
from pathlib import Path

from powderbot.controller.events import EventBus
from powderbot.controller.results import JobRequest
from powderbot.controller.service.store import JobStore

JOBS, EVENTS = 8, 25


def _writer(path: str, name: str, background: bool, start: object) -> None:
    """One process's work: jobs, their events and statuses, as `weigh` (inline) or the daemon (writer thread)."""
    start.wait()  # type: ignore[attr-defined]
    store = JobStore(path, synchronous="NORMAL")
    if background:
        store.start_writer()
    for j in range(JOBS):
        job_id = f"{name}-{j}"
        store.add(JobRequest("sugar", 15.0, id=job_id), status="running")
        for e in range(EVENTS):
            store.append_event(job_id, "tick", {"writer": name, "job": j, "n": e})
        store.set_status(job_id, "done")
    store.close()
    if store.pending or store.failure is not None:
        raise SystemExit(f"{name}: {store.pending} writes left, failure {store.failure}")


def test_four_writers_at_once_record_every_job_and_event_once_in_one_sequence(tmp_path: Path) -> None:
    path = tmp_path / "jobs.sqlite"
    JobStore(path).close()  # the schema, before the writers race to make it
    ctx = multiprocessing.get_context("spawn")
    start = ctx.Event()
    names = ["weigh-a", "weigh-b", "daemon", "experiment"]
    procs = [ctx.Process(target=_writer, args=(str(path), n, n == "daemon", start)) for n in names]
    for p in procs:
        p.start()
    start.set()
    for p in procs:
        p.join()
    assert [p.exitcode for p in procs] == [0, 0, 0, 0]
    store = JobStore(path)
    try:
        jobs = store.recent(10_000)
        assert sorted(j["id"] for j in jobs) == sorted(f"{n}-{j}" for n in names for j in range(JOBS))
        assert all(j["status"] == "done" for j in jobs)
        events = store.events_after(0, limit=100_000)
        assert [e["seq"] for e in events] == list(range(1, len(names) * JOBS * EVENTS + 1))
        for name in names:  # each writer's events once each, in the order it emitted them
            mine = [(e["data"]["job"], e["data"]["n"]) for e in events if e["data"]["writer"] == name]
            assert mine == [(j, n) for j in range(JOBS) for n in range(EVENTS)]
    finally:
        store.close()


async def test_a_bus_shows_subscribers_the_seq_the_file_gave_an_event_another_writer_moved(tmp_path: Path) -> None:
    path = tmp_path / "jobs.sqlite"
    mine, other = JobStore(path), JobStore(path)
    bus = EventBus(mine, log_events=False)
    queue = bus.subscribe()
    first = bus.emit("tick", n=0)
    other.append_event(None, "other", {})  # takes seq 2 in the file
    bus.emit("tick", n=1)  # numbered 2 here, filed as 3
    got = [queue.get_nowait(), queue.get_nowait()]
    assert [(e.seq, e.data["n"]) for e in got] == [(first.seq, 0), (3, 1)]
    assert [(e["seq"], e["kind"]) for e in mine.events_after(0)] == [(1, "tick"), (2, "other"), (3, "tick")]
    assert bus.emit("tick", n=2).seq == 4  # and it numbers on from the file
    await asyncio.sleep(0)
    other.close()
    mine.close()
