"""The job store, pinned as behaviour (issue 22): the atomic claim, status bookkeeping, queue order,
and a job with more than 1,000 events."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest

from powderbot.controller.results import JobRequest, JobResult, Outcome
from powderbot.controller.service.store import STATUSES, JobStore
from powderbot.controller.service.wire import Job


@pytest.fixture
def store(tmp_path: Path) -> Iterator[JobStore]:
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
    assert job is not None and job["status"] == "done"
    assert job["finished_at"] is not None and job["started_at"] is not None
    assert job["finished_at"] >= job["started_at"]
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
    assert job["result"] is not None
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


# --- failing writes, the writer thread, pages, the hold, Idempotency-Key (issue 22, second round) ----------
import sqlite3  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from concurrent.futures import ThreadPoolExecutor  # noqa: E402

from powderbot.controller.service import store as store_module  # noqa: E402
from powderbot.drivers.errors import ConfigError  # noqa: E402


def _disk_full() -> None:
    raise sqlite3.OperationalError("database or disk is full")


def _hold_writes(store: JobStore) -> None:
    """From now on every write fails as on a full disk (and stays pending in memory)."""
    store.fault_hook = _disk_full


def _free_space(store: JobStore) -> None:
    store.fault_hook = None
    assert store.retry() is True
    assert store.pending == 0 and store.failure is None


def _in_file(path: Path) -> JobStore:
    """A second connection: sees only what is in the file, nothing pending in another store."""
    return JobStore(path)


MODES = ("written", "pending", "mixed")


def _four_jobs(store: JobStore, mode: str) -> None:
    """Jobs a, b, c, d (seq 1-4), b done, the rest queued: all in the file, all pending, or a and b in
    the file with b's status change, c and d pending."""
    if mode == "pending":
        _hold_writes(store)
    _add(store, "a")
    _add(store, "b")
    if mode == "mixed":
        _hold_writes(store)
    _add(store, "c")
    _add(store, "d")
    store.set_status("b", "done")
    if mode != "written":
        assert store.pending > 0


def _ids(page: list[tuple[int, Job]]) -> list[tuple[int, str]]:
    return [(seq, job["id"]) for seq, job in page]


@pytest.mark.parametrize("mode", MODES)
def test_pages_in_submission_order_both_ways_past_the_cursor(store: JobStore, mode: str) -> None:
    _four_jobs(store, mode)
    for _ in range(2):  # as pending, then once written: the cursors do not move when the rows reach the file
        assert _ids(store.page()) == [(1, "a"), (2, "b"), (3, "c"), (4, "d")]
        assert _ids(store.page(descending=True)) == [(4, "d"), (3, "c"), (2, "b"), (1, "a")]
        assert _ids(store.page(after_seq=2)) == [(3, "c"), (4, "d")]
        assert _ids(store.page(after_seq=3)) == [(4, "d")]
        assert _ids(store.page(after_seq=3, descending=True)) == [(2, "b"), (1, "a")]
        assert _ids(store.page(after_seq=2, descending=True)) == [(1, "a")]
        assert _ids(store.page(after_seq=4)) == []
        assert _ids(store.page(limit=2)) == [(1, "a"), (2, "b")]
        assert _ids(store.page(limit=2, descending=True)) == [(4, "d"), (3, "c")]
        assert _ids(store.page(after_seq=1, limit=2)) == [(2, "b"), (3, "c")]
        assert _ids(store.page(status="queued")) == [(1, "a"), (3, "c"), (4, "d")]
        assert _ids(store.page(status="done")) == [(2, "b")]
        assert _ids(store.page(status="queued", after_seq=1)) == [(3, "c"), (4, "d")]
        assert _ids(store.page(status="queued", after_seq=4, descending=True)) == [(3, "c"), (1, "a")]
        assert _ids(store.page(status="running")) == []
        assert all("seq" not in job and job["status"] for _, job in store.page())
        store.fault_hook = None
        store.retry()
    assert store.pending == 0


def test_a_page_by_status_is_full_when_a_pending_change_moves_a_job_out_of_it(store: JobStore) -> None:
    """Job a's change to running is still pending (the writer has not committed it); the first page
    of queued jobs must then be b, not empty (an empty page tells a client there are no more)."""
    _add(store, "a")
    _add(store, "b")
    _hold_writes(store)
    store.set_status("a", "running")
    assert _ids(store.page(status="queued", limit=1)) == [(2, "b")]
    assert _ids(store.page(status="running", limit=1)) == [(1, "a")]


def test_a_page_defaults_to_200_jobs_oldest_first(tmp_path: Path) -> None:
    store = JobStore(":memory:")
    for i in range(201):
        store.add(JobRequest("sugar", 15.0, id=f"j{i}"))
    page = store.page()
    assert len(page) == 200 and page[0] == (1, store.get("j0")) and page[-1][0] == 200
    newest = store.recent()
    assert len(newest) == 200 and newest[0]["id"] == "j1" and newest[-1]["id"] == "j200"
    store.close()


@pytest.mark.parametrize("mode", ("written", "pending"))
def test_an_idempotency_key_finds_its_job_and_digest_and_the_first_submission_wins(
    store: JobStore, mode: str
) -> None:
    if mode == "pending":
        _hold_writes(store)
    for job_id in "abc":
        _add(store, job_id)
    assert store.by_idempotency_key("k1") is None
    store.set_idempotency("a", "k1", "digest-a")
    store.set_idempotency("b", "k2", "digest-b")
    store.set_idempotency("c", "k1", "digest-c")  # a retry with the same key does not replace the first
    store.set_idempotency("gone", "k3", "digest-x")  # a key whose job is not stored finds nothing
    for _ in range(2):
        found = store.by_idempotency_key("k1")
        assert found is not None and found[0]["id"] == "a" and found[1] == "digest-a"
        assert "seq" not in found[0]
        found = store.by_idempotency_key("k2")
        assert found is not None and found[0]["id"] == "b" and found[1] == "digest-b"
        assert store.by_idempotency_key("k3") is None
        assert store.by_idempotency_key("nope") is None
        store.fault_hook = None
        store.retry()
    assert store.pending == 0


@pytest.mark.parametrize("mode", ("written", "pending"))
def test_the_hold_is_persisted_and_cleared(tmp_path: Path, mode: str) -> None:
    path = tmp_path / "jobs.sqlite"
    store = JobStore(path)
    assert store.held_reason() is None  # a fresh cell is not held
    if mode == "pending":
        _hold_writes(store)
    store.set_hold("door open")
    assert store.held_reason() == "door open"
    if mode == "pending":
        assert _in_file(path).held_reason() is None
        _free_space(store)
    assert store.held_reason() == "door open"
    store.close()
    reopened = JobStore(path)  # a restart honours the hold
    assert reopened.held_reason() == "door open"
    if mode == "pending":
        _hold_writes(reopened)
    reopened.set_hold(None)
    assert reopened.held_reason() is None
    if mode == "pending":
        _free_space(reopened)
    reopened.close()
    assert JobStore(path).held_reason() is None


def test_once_the_hold_is_written_the_file_is_read_so_another_connections_change_is_seen(tmp_path: Path) -> None:
    path = tmp_path / "jobs.sqlite"
    first, second = JobStore(path), JobStore(path)
    _hold_writes(first)
    first.set_hold("door open")
    first.set_hold("e-stop")  # two pending changes: the last one counts
    assert first.held_reason() == "e-stop"
    _free_space(first)
    second.set_hold("cleared by another client")
    assert first.held_reason() == "cleared by another client"
    second.set_hold(None)
    assert first.held_reason() is None
    first.set_hold("door open")  # one change, written at once
    second.set_hold("e-stop")
    assert first.held_reason() == "e-stop"
    first.close()
    second.close()


def test_an_empty_hold_reason_set_twice_while_the_disk_is_full_is_written_once_space_is_free(store: JobStore) -> None:
    _hold_writes(store)
    store.set_hold("")
    store.set_hold("")
    assert store.held_reason() == ""
    _free_space(store)
    assert store.held_reason() == ""


def test_a_write_that_fails_keeps_every_pending_write_in_order_readable_and_calls_on_failure_once(
    tmp_path: Path,
) -> None:
    path = tmp_path / "jobs.sqlite"
    store = JobStore(path)
    calls: list[str] = []
    written: list[int] = []
    store.on_failure = calls.append
    store.on_events_written = lambda seq, renumbered: written.append(seq)
    assert store.failure is None
    _add(store, "a")
    first = store.append_event("a", "start", {"n": 0})
    assert written == [first]
    _hold_writes(store)
    _add(store, "b")
    store.set_status("a", "running")
    seqs = [store.append_event("a", "tick", {"n": n}) for n in range(1, 4)]
    store.set_hold("door open")
    assert len(calls) == 1  # once, not once per failed write
    assert str(path) in calls[0] and "disk is full" in calls[0] and store.failure == calls[0]
    assert store.pending == 6 and written == [first]
    assert store.retry() is False  # still full
    assert len(calls) == 1
    # Readable as if written, in order.
    assert [e["data"]["n"] for e in store.events("a")] == [0, 1, 2, 3]
    assert [e["seq"] for e in store.events("a", after_seq=first)] == seqs
    assert store.get("a")["status"] == "running" and store.get("b")["status"] == "queued"
    assert [j["id"] for j in store.with_status("queued")] == ["b"]
    assert store.held_reason() == "door open"
    # The file has none of it.
    other = _in_file(path)
    assert [j["id"] for j in other.recent()] == ["a"] and other.get("a")["status"] == "queued"
    assert len(other.events("a")) == 1 and other.held_reason() is None
    _free_space(store)
    assert written == [first, seqs[-1]]
    assert [e["data"]["n"] for e in other.events("a")] == [0, 1, 2, 3]
    assert other.get("a")["status"] == "running" and other.get("b") is not None
    assert other.held_reason() == "door open"
    # A new failure is reported again.
    _hold_writes(store)
    store.append_event(None, "tick", {})
    assert len(calls) == 2
    other.close()
    store.close()


def test_a_failing_write_without_an_on_failure_callback_still_keeps_the_write(store: JobStore) -> None:
    _hold_writes(store)
    seq = store.append_event(None, "tick", {"n": 1})
    assert store.failure is not None and "disk is full" in store.failure
    assert store.events_after(0) == [
        {"seq": seq, "at": store.events_after(0)[0]["at"], "kind": "tick", "job_id": None, "data": {"n": 1}}
    ]


def test_every_write_is_in_the_file_at_once_without_the_writer(tmp_path: Path) -> None:
    path = tmp_path / "jobs.sqlite"
    store = JobStore(path)
    other = _in_file(path)
    _add(store, "a")
    store.record_sim("a", {"seed": 3})
    store.claim("a")
    store.record_result(JobResult("a", "sugar", 15.0, 14.8, "adaptive-dual", Outcome.OK, "within tolerance"), "done")
    seq = store.append_event("a", "done", {"mass_mg": 14.8})
    store.set_idempotency("a", "k", "d")
    store.set_hold("door open")
    assert store.pending == 0 and store.failure is None
    job = other.get("a")
    assert job is not None and job["status"] == "done" and job["outcome"] == "ok"
    assert job["result"] is not None
    assert job["sim"] == {"seed": 3} and job["result"]["reason"] == "within tolerance"
    assert other.events("a") == [{"seq": seq, "at": job["finished_at"] and other.events("a")[0]["at"],
                                  "kind": "done", "data": {"mass_mg": 14.8}}]
    assert other.by_idempotency_key("k")[1] == "d"  # type: ignore[index]
    assert other.held_reason() == "door open"
    other.close()
    store.close()


def test_a_job_with_a_pending_change_is_counted_once(store: JobStore) -> None:
    _add(store, "a")
    _add(store, "b")
    _hold_writes(store)
    store.set_status("a", "running")  # pending, and already in the file
    store.set_status("b", "done")
    assert store.count() == 2
    _add(store, "c")  # pending only
    assert store.count() == 3
    _free_space(store)
    assert store.count() == 3


def test_a_store_reopened_continues_the_numbering_of_jobs_and_events(tmp_path: Path) -> None:
    path = tmp_path / "jobs.sqlite"
    store = JobStore(path)
    for job_id in "ab":
        _add(store, job_id)
    assert [store.append_event(None, "tick", {}) for _ in range(3)] == [1, 2, 3]
    store.close()
    store = JobStore(path)
    assert store.append_event(None, "tick", {}) == 4  # a client's cursor at 3 sees the next event
    _hold_writes(store)
    _add(store, "c")
    assert [j["id"] for j in store.with_status("queued")] == ["a", "b", "c"]
    assert _ids(store.page())[-1] == (3, "c")
    _free_space(store)
    assert _ids(store.page())[-1] == (3, "c")
    store.close()


def test_a_duplicate_job_id_is_refused_by_name_and_the_default_status_is_queued(store: JobStore) -> None:
    store.add(JobRequest("sugar", 15.0, id="a"))
    assert store.get("a")["status"] == "queued"  # type: ignore[index]
    with pytest.raises(ValueError, match="a job with id 'a' already exists"):
        store.add(JobRequest("salt", 5.0, id="a"))
    _hold_writes(store)
    store.add(JobRequest("sugar", 15.0, id="b"))
    with pytest.raises(ValueError, match="'b' already exists"):
        store.add(JobRequest("salt", 5.0, id="b"))


def test_recent_with_pending_jobs_and_small_limits(store: JobStore) -> None:
    _add(store, "a")
    _hold_writes(store)
    _add(store, "b")
    assert store.recent(0) == [] and store.recent(-1) == []
    assert [j["id"] for j in store.recent(1)] == ["b"]
    assert [j["id"] for j in store.recent(5)] == ["a", "b"]


def test_a_claim_while_the_store_cannot_write_is_refused(tmp_path: Path) -> None:
    store = JobStore(tmp_path / "jobs.sqlite", timeout_s=0.05)
    _add(store, "a")
    _hold_writes(store)
    _add(store, "b")
    assert store.claim("a") is False  # its pending writes cannot be flushed first
    store.fault_hook = None
    # Another process holds the write lock: the claim's own UPDATE cannot run.
    blocker = sqlite3.connect(tmp_path / "jobs.sqlite", isolation_level=None)
    assert store.retry() is True
    blocker.execute("BEGIN IMMEDIATE")
    assert store.claim("a") is False  # it gives up after its timeout (0.05 s), not the 5 s default
    assert store._timeout_s == 0.05
    assert store.failure is not None and "locked" in store.failure
    blocker.execute("ROLLBACK")
    blocker.close()
    assert store.retry() is True and store.failure is None
    assert store.claim("a") is True
    store.close()


def test_a_locked_database_keeps_the_write_and_reports_it(tmp_path: Path) -> None:
    store = JobStore(tmp_path / "jobs.sqlite", timeout_s=0.05)
    blocker = sqlite3.connect(tmp_path / "jobs.sqlite", isolation_level=None)
    blocker.execute("BEGIN IMMEDIATE")
    calls: list[str] = []
    store.on_failure = calls.append
    store.append_event(None, "tick", {})  # waits the store's timeout (0.05 s) at most, then keeps it
    assert store._timeout_s == 0.05
    assert store.pending == 1 and len(calls) == 1 and "locked" in calls[0]
    blocker.execute("ROLLBACK")
    blocker.close()
    assert store.retry() is True
    store.close()


def test_an_event_is_stored_with_nan_and_infinity_as_null(store: JobStore) -> None:
    store.append_event(None, "reading", {"mass": float("nan"), "trace": [1.5, float("inf"), -float("inf")]})
    assert store.events_after(0)[0]["data"] == {"mass": None, "trace": [1.5, None, None]}


@pytest.mark.parametrize("mode", ("written", "pending", "mixed"))
def test_events_after_filters_by_job_and_cursor_and_limits_across_pending_and_written(
    store: JobStore, mode: str
) -> None:
    if mode == "pending":
        _hold_writes(store)
    seqs = []
    for n in range(6):
        if mode == "mixed" and n == 3:
            _hold_writes(store)
        seqs.append(store.append_event("a" if n % 2 == 0 else "b", "tick", {"n": n}))
    assert seqs == [1, 2, 3, 4, 5, 6]
    for _ in range(2):
        every = store.events_after(0)
        assert [e["data"]["n"] for e in every] == [0, 1, 2, 3, 4, 5]
        assert all(set(e) == {"seq", "at", "kind", "job_id", "data"} and e["kind"] == "tick" for e in every)
        assert [e["job_id"] for e in every] == ["a", "b", "a", "b", "a", "b"]
        assert [e["seq"] for e in store.events_after(3)] == [4, 5, 6]
        assert [e["seq"] for e in store.events_after(2, "a")] == [3, 5]
        assert [e["seq"] for e in store.events_after(0, "b")] == [2, 4, 6]
        assert [e["seq"] for e in store.events_after(0, limit=2)] == [1, 2]
        assert [e["seq"] for e in store.events_after(3, limit=2)] == [4, 5]
        assert store.events_after(0, limit=0) == []
        assert [e["seq"] for e in store.events("b", limit=2)] == [2, 4]
        assert [e["seq"] for e in store.events("a")] == [1, 3, 5]
        store.fault_hook = None
        store.retry()


def test_an_event_the_writer_commits_between_the_two_reads_is_given_once(store: JobStore) -> None:
    _hold_writes(store)
    store.append_event(None, "tick", {"n": 1})
    store.fault_hook = None
    real = store._read

    class CommitFirst:
        """The read connection, but the writer commits right before each query."""

        def execute(self, *args: Any) -> sqlite3.Cursor:
            store.retry()
            return real.execute(*args)

    store._read = CommitFirst()  # type: ignore[assignment]
    try:
        assert [e["data"] for e in store.events_after(0)] == [{"n": 1}]
    finally:
        store._read = real


def test_an_in_memory_store_works(tmp_path: Path) -> None:
    store = JobStore(":memory:")
    _add(store, "a")
    store.append_event("a", "tick", {})
    assert store.get("a")["status"] == "queued" and len(store.events("a")) == 1  # type: ignore[index]
    store.close()


def test_the_store_can_be_used_from_another_thread(tmp_path: Path) -> None:
    store = JobStore(tmp_path / "jobs.sqlite")  # opened here, used by the daemon's worker thread
    with ThreadPoolExecutor(1) as pool:
        pool.submit(_add, store, "a").result()
        assert pool.submit(store.get, "a").result()["id"] == "a"  # type: ignore[index]
        assert len(pool.submit(store.events_after, 0).result()) == 0
    store.close()


def test_a_store_in_folders_that_do_not_exist_yet_creates_them(tmp_path: Path) -> None:
    JobStore(tmp_path / "a" / "b" / "jobs.sqlite").close()
    assert (tmp_path / "a" / "b" / "jobs.sqlite").is_file()


def test_a_store_path_that_is_a_directory_is_a_config_error_naming_the_path(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=f"{tmp_path}: the job store path is a directory"):
        JobStore(tmp_path)


def test_a_store_path_that_is_not_sqlite_is_a_config_error_naming_the_path(tmp_path: Path) -> None:
    path = tmp_path / "notes.txt"
    path.write_text("not a database, just some text that is long enough to be a header\n" * 20)
    with pytest.raises(ConfigError, match=r"notes.txt: not a usable job store \(SQLite: file is not a database\)"):
        JobStore(path)


def test_a_store_under_a_file_is_a_config_error_naming_the_path(tmp_path: Path) -> None:
    (tmp_path / "file").write_text("x")
    with pytest.raises(ConfigError, match=r"file/jobs.sqlite: cannot open the job store: "):
        JobStore(tmp_path / "file" / "jobs.sqlite")


def test_close_closes_the_file(tmp_path: Path) -> None:
    store = JobStore(tmp_path / "jobs.sqlite")
    store.close()
    with pytest.raises(sqlite3.ProgrammingError):
        store.get("a")  # the read connection is closed too
    with pytest.raises(sqlite3.ProgrammingError):
        store._db.execute("SELECT 1")


# --- the background writer ---------------------------------------------------------------------------------
def test_with_the_writer_events_are_written_off_the_callers_thread_and_drain_waits_for_them(tmp_path: Path) -> None:
    path = tmp_path / "jobs.sqlite"
    store = JobStore(path)
    writers: list[threading.Thread] = []
    release = threading.Event()

    def slow_disk() -> None:
        writers.append(threading.current_thread())
        release.wait(5.0)

    store.fault_hook = slow_disk
    store.start_writer()
    store.start_writer()  # a second start does not start a second thread
    written: list[int] = []
    store.on_events_written = lambda seq, renumbered: written.append(seq)
    seq = store.append_event(None, "tick", {"n": 1})  # returns while the disk is still busy
    assert store.events_after(0)[0]["seq"] == seq  # readable at once
    assert store.drain(timeout_s=0.05) is False  # the writer cannot finish in time
    release.set()
    assert store.drain(timeout_s=5.0) is True
    assert store.pending == 0 and written == [seq]
    assert {t.name for t in writers} == {"jobstore-writer"} and all(t.daemon for t in writers)
    assert threading.current_thread() not in writers
    assert _in_file(path).events_after(0)[0]["seq"] == seq
    # A second event after a successful write is written promptly too (the writer does not sleep).
    store.append_event(None, "tick", {"n": 2})
    assert store.drain(timeout_s=1.0) is True
    store.close()
    assert not writers[0].is_alive()  # close stops the writer


def test_drain_returns_at_once_when_nothing_is_pending(store: JobStore) -> None:
    assert store.drain() is True
    store.start_writer()
    assert store.drain() is True
    store.append_event(None, "tick", {})
    assert store.drain() is True and store.pending == 0


def test_the_writer_retries_a_failed_write_by_itself(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(store_module, "RETRY_EVERY_S", 0.05)
    store = JobStore(tmp_path / "jobs.sqlite")
    failures = [1]

    def full_once() -> None:
        if failures:
            failures.pop()
            _disk_full()

    store.fault_hook = full_once
    store.start_writer()
    store.append_event(None, "tick", {})
    deadline = time.monotonic() + 5.0
    while store.pending and time.monotonic() < deadline:
        time.sleep(0.01)
    assert store.pending == 0 and store.failure is None  # no retry() was called
    store.close()


def test_drain_writes_at_once_when_the_disk_is_free_again(tmp_path: Path) -> None:
    """The writer waits RETRY_EVERY_S (2 s) after a failure; drain does not wait for it."""
    store = JobStore(tmp_path / "jobs.sqlite")
    _hold_writes(store)
    store.start_writer()
    store.append_event(None, "tick", {})
    deadline = time.monotonic() + 5.0
    while store.failure is None and time.monotonic() < deadline:
        time.sleep(0.005)
    assert store.failure is not None
    assert store.drain(timeout_s=0.5) is False  # still full
    store.fault_hook = None
    assert store.drain(timeout_s=0.5) is True
    assert store.pending == 0
    store.close()


def test_an_idle_writer_waits_rather_than_spinning(tmp_path: Path) -> None:
    store = JobStore(tmp_path / "jobs.sqlite")
    store.start_writer()
    store.append_event(None, "tick", {})
    assert store.drain() is True
    cpu = time.process_time()
    time.sleep(0.3)
    assert time.process_time() - cpu < 0.05  # a writer polling an empty queue would burn a core
    store.close()


def test_two_stores_numbering_events_in_one_file_both_land_the_later_write_after_the_first(tmp_path: Path) -> None:
    """Two stores on one file (two `weigh` runs) number their events alike; the store allocates
    the file's seq at the write, so the second's event follows the first's and its job lands too."""
    path = tmp_path / "jobs.sqlite"
    first, second = JobStore(path), JobStore(path)
    first.append_event(None, "tick", {"by": "first"})  # seq 1, which the second store also numbered
    _hold_writes(second)
    _add(second, "x")
    provisional = second.append_event(None, "tick", {"by": "second"})
    second.fault_hook = None
    assert provisional == 1 and second.retry() is True
    assert not second._db.in_transaction
    assert first.get("x") is not None
    assert [(e["seq"], e["data"]["by"]) for e in first.events_after(0)] == [(1, "first"), (2, "second")]
    assert second.append_event(None, "tick", {"by": "second"}) == 3  # it numbers on from the file
    first.close()
    second.close()


def test_drain_returns_soon_after_the_writer_has_written(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    store = JobStore(tmp_path / "jobs.sqlite")
    store.fault_hook = lambda: time.sleep(0.1)  # a slow disk: each write takes 0.1 s
    store.start_writer()
    store.append_event(None, "tick", {})
    naps: list[float] = []

    def nap(s: float) -> None:
        naps.append(s)
        time.sleep(s)

    clock = SimpleNamespace(monotonic=time.monotonic, time=time.time, sleep=nap)
    monkeypatch.setattr(store_module, "time", clock)
    assert store.drain(timeout_s=5.0) is True
    assert naps and max(naps) <= 0.01  # it polls; it does not sleep for long stretches
    store.close()


def test_a_write_connection_left_read_only_is_opened_again_on_retry(tmp_path: Path) -> None:
    # A connection opened while the file was read-only stays read-only after `chmod u+w`; root ignores
    # file modes, so the connection is made read-only itself (`query_only`), as SQLite reports it alike.
    import sqlite3

    path = tmp_path / "jobs.sqlite"
    store = JobStore(path)
    try:
        store._db.execute("PRAGMA query_only = ON")
        store.set_hold("the operator's reason")
        assert store.failure is not None and "readonly" in store.failure and store.pending == 1
        assert store.retry() is True  # a fresh write connection, without the read-only state
        assert store.failure is None and store.pending == 0
        with sqlite3.connect(path) as other:
            row = other.execute("SELECT value FROM cell WHERE key='held_reason'").fetchone()
        assert row == ("the operator's reason",)
    finally:
        store.close()
