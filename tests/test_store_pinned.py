"""The job store, pinned as behaviour (issue 22): the atomic claim, status bookkeeping, queue order,
and a job with more than 1,000 events."""

from __future__ import annotations

from pathlib import Path

import pytest

from powderbot.controller.results import JobRequest, JobResult, Outcome
from powderbot.controller.service.store import STATUSES, JobStore


@pytest.fixture
def store(tmp_path: Path) -> JobStore:
    s = JobStore(tmp_path / "sub" / "jobs.sqlite")  # the folder is created
    yield s
    s.close()


def _add(store: JobStore, job_id: str, status: str = "queued") -> None:
    store.add(JobRequest("sugar", 15.0, id=job_id), status=status)


def test_a_queued_job_is_claimed_exactly_once(store: JobStore) -> None:
    _add(store, "a")
    assert store.claim("a") is True
    assert store.claim("a") is False  # a second runner (or a retry) does not get it again
    job = store.get("a")
    assert job is not None and job["status"] == "running" and job["started_at"] is not None


def test_a_cancelled_or_unknown_job_cannot_be_claimed(store: JobStore) -> None:
    _add(store, "a")
    store.set_status("a", "cancelled", note="cancelled by operator")
    assert store.claim("a") is False
    assert store.get("a")["status"] == "cancelled"  # type: ignore[index]
    assert store.claim("nope") is False


def test_two_connections_racing_for_one_job_one_wins(tmp_path: Path) -> None:
    path = tmp_path / "jobs.sqlite"
    first, second = JobStore(path), JobStore(path)
    _add(first, "a")
    assert [first.claim("a"), second.claim("a")] == [True, False]
    first.close()
    second.close()


def test_the_queue_is_first_in_first_out_and_skips_jobs_no_longer_queued(store: JobStore) -> None:
    for job_id in "abc":
        _add(store, job_id)
    assert store.next_queued()["id"] == "a"  # type: ignore[index]
    store.claim("a")
    store.set_status("b", "cancelled")
    assert store.next_queued()["id"] == "c"  # type: ignore[index]
    store.claim("c")
    assert store.next_queued() is None
    assert [j["id"] for j in store.with_status("running")] == ["a", "c"]
    assert store.count() == 3


def test_running_sets_started_at_and_finishing_sets_finished_at(store: JobStore) -> None:
    _add(store, "a")
    job = store.get("a")
    assert job is not None and job["started_at"] is None and job["finished_at"] is None
    store.set_status("a", "running")
    job = store.get("a")
    assert job is not None and job["status"] == "running" and job["started_at"] is not None
    assert job["finished_at"] is None
    store.set_status("a", "done", note="fine")
    job = store.get("a")
    assert job is not None and job["status"] == "done" and job["finished_at"] >= job["started_at"]
    assert job["note"] == "fine"


def test_requeueing_leaves_finished_at_unset_and_a_missing_note_keeps_the_old_one(store: JobStore) -> None:
    _add(store, "a")
    store.set_status("a", "queued", note="first")
    job = store.get("a")
    assert job is not None and job["finished_at"] is None and job["note"] == "first"
    store.set_status("a", "running")
    assert store.get("a")["note"] == "first"  # type: ignore[index]


@pytest.mark.parametrize("status", [s for s in STATUSES if s not in ("queued", "running")])
def test_every_final_status_is_recorded_with_a_finish_time(store: JobStore, status: str) -> None:
    _add(store, "a")
    store.set_status("a", status)
    job = store.get("a")
    assert job is not None and job["status"] == status and job["finished_at"] is not None


def test_an_unknown_status_or_synchronous_mode_is_refused(store: JobStore, tmp_path: Path) -> None:
    _add(store, "a")
    with pytest.raises(ValueError, match="unknown job status 'finished'"):
        store.set_status("a", "finished")
    with pytest.raises(ValueError, match="synchronous must be FULL or NORMAL"):
        JobStore(tmp_path / "x.sqlite", synchronous="OFF")
    JobStore(tmp_path / "y.sqlite", synchronous="NORMAL").close()


def test_a_result_is_stored_with_its_outcome_and_status(store: JobStore) -> None:
    _add(store, "a")
    store.claim("a")
    result = JobResult("a", "sugar", 15.0, 2.0, "adaptive-dual", Outcome.DEPLETED, "empty")
    store.record_result(result, "failed")
    job = store.get("a")
    assert job is not None
    assert (job["status"], job["outcome"]) == ("failed", "depleted")
    assert job["result"]["reason"] == "empty" and job["finished_at"] is not None
    assert job["request"]["material"] == "sugar" and job["request"]["target_mg"] == 15.0


def test_the_simulated_world_is_recorded_for_replay(store: JobStore) -> None:
    _add(store, "a")
    assert store.get("a")["sim"] is None  # type: ignore[index]
    store.record_sim("a", {"seed": 7, "container_mass_g": 3.5})
    assert store.get("a")["sim"] == {"seed": 7, "container_mass_g": 3.5}  # type: ignore[index]
    assert store.get("missing") is None


def test_recent_gives_the_newest_jobs_oldest_first(store: JobStore) -> None:
    for job_id in "abcd":
        _add(store, job_id)
    assert [j["id"] for j in store.recent(2)] == ["c", "d"]
    assert [j["id"] for j in store.recent()] == ["a", "b", "c", "d"]


def test_a_job_with_more_than_1000_events_gets_every_one_back_in_order(store: JobStore) -> None:
    _add(store, "a")
    _add(store, "b")
    for i in range(1500):
        store.append_event("a", "tick", {"i": i})
        if i % 500 == 0:
            store.append_event("b", "other", {"i": i})
    events = store.events("a")
    assert len(events) == 1500
    assert [e["data"]["i"] for e in events] == list(range(1500))
    assert all(e["kind"] == "tick" and "job_id" not in e for e in events)
    assert len(store.events("a", limit=10)) == 10
    after = store.events("a", after_seq=events[1099]["seq"])
    assert [e["data"]["i"] for e in after] == list(range(1100, 1500))
    # The SSE view pages by 1,000 and mixes jobs unless asked for one.
    page = store.events_after(0)
    assert len(page) == 1000 and {e["job_id"] for e in page} == {"a", "b"}
    assert len(store.events_after(0, "b")) == 3
    assert store.events_after(0, "a", limit=5)[-1]["data"] == {"i": 4}


def test_event_ids_increase_and_data_that_json_cannot_encode_is_stored_as_text(store: JobStore) -> None:
    first = store.append_event(None, "refill", {"path": Path("/x")})
    second = store.append_event(None, "refill", {})
    assert second > first > 0
    assert store.events_after(0)[0]["data"] == {"path": "/x"}
    assert store.events_after(0)[0]["job_id"] is None


def test_a_store_from_before_the_sim_column_is_upgraded(tmp_path: Path) -> None:
    import sqlite3

    path = tmp_path / "old.sqlite"
    db = sqlite3.connect(path)
    db.execute(
        "CREATE TABLE jobs (seq INTEGER PRIMARY KEY AUTOINCREMENT, id TEXT UNIQUE NOT NULL, request TEXT NOT NULL,"
        " status TEXT NOT NULL, created_at REAL NOT NULL, started_at REAL, finished_at REAL, outcome TEXT,"
        " result TEXT, note TEXT)"
    )
    db.commit()
    db.close()
    store = JobStore(path)
    _add(store, "a")
    store.record_sim("a", {"seed": 1})
    assert store.get("a")["sim"] == {"seed": 1}  # type: ignore[index]
    store.close()
    JobStore(path).close()  # opening it again does not add the column twice


def test_a_job_the_writer_commits_between_the_two_reads_is_still_seen(tmp_path: Path) -> None:
    """The daemon's writer thread may commit a pending job row at any moment; a query racing it
    must see the job either pending or in the file. Here the commit lands right after the file
    read: read in the wrong order, the queue looks empty and a waiting job is never run."""
    store = JobStore(tmp_path / "jobs.sqlite")
    store.failure = "simulated: the writer has not run yet"  # keeps new writes pending in memory
    try:
        _add(store, "waiting")
        assert store.pending == 1
        store.failure = None
        read_file = store._query_jobs

        def read_then_commit(query: str, params: tuple[object, ...] = ()) -> list[dict[str, object]]:
            rows = read_file(query, params)
            store.retry()  # the writer commits now, between the file read and the pending read
            return rows

        store._query_jobs = read_then_commit  # type: ignore[method-assign]
        queued = store.next_queued()
        assert queued is not None and queued["id"] == "waiting"
    finally:
        store.close()
