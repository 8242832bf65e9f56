"""The job store: every job, its status, its events and its result in one SQLite file per lab.

Written as things happen, in WAL mode, so a crash loses at most the event in flight. The default
is synchronous=FULL (an fsync per commit: survives a power cut too); the daemon opens it with
synchronous=NORMAL, which still survives a killed process (what crash recovery needs) without an
fsync per event, each of which would cost the event loop ~5 ms on an ordinary disk. The daemon
keeps its queue here too, and the cell's hold (so a hold survives a restart); `powderbot weigh`
records its single job the same way.

Writes that fail (a full disk, a database locked by another process, an I/O error) are not lost
and do not raise into the caller: they stay in memory, in order, readable as if written, the store
reports `failure` (and calls `on_failure` once), and `retry()` writes them when the cause is gone.
`on_events_written` says which events are in the file, so that the event bus shows clients only
what a crash cannot take back.
With `start_writer()` (the daemon) events are written by one background thread, so a slow or
locked database never stalls the event loop; job rows are written by the caller, which in the
daemon is a worker thread.
"""

from __future__ import annotations

import json
import math
import sqlite3
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, cast

from powderbot.controller.results import JobRequest, JobResult
from powderbot.controller.service import wire
from powderbot.controller.service.wire import STATUSES, Event, Job
from powderbot.drivers.errors import ConfigError

# A job row as the store holds it: the public `Job` plus its submission `seq`. Rows leave the
# store only through `_public` (a `Job`), events only as `Event`s.
_Row = dict[str, Any]

__all__ = ["STATUSES", "JobStore", "json_safe"]
RETRY_EVERY_S = 2.0  # the background writer's retry period after a failed write
CLOSE_LOCKED_WAIT_S = 60.0  # how long close() waits for another process to release the file

_SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    id TEXT UNIQUE NOT NULL,
    request TEXT NOT NULL,
    status TEXT NOT NULL,
    created_at REAL NOT NULL,
    started_at REAL,
    finished_at REAL,
    outcome TEXT,
    result TEXT,
    note TEXT
);
CREATE TABLE IF NOT EXISTS events (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    job_id TEXT,
    at REAL NOT NULL,
    kind TEXT NOT NULL,
    data TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS events_job ON events(job_id, seq);
CREATE TABLE IF NOT EXISTS cell (
    key TEXT PRIMARY KEY,
    value TEXT
);
CREATE TABLE IF NOT EXISTS idempotency (
    key TEXT PRIMARY KEY,
    job_id TEXT NOT NULL,
    digest TEXT NOT NULL
);
"""
_IDEMPOTENCY_INSERT = "INSERT OR IGNORE INTO idempotency (key, job_id, digest) VALUES (?, ?, ?)"

_JOB_COLUMNS = (
    "id",
    "request",
    "status",
    "created_at",
    "started_at",
    "finished_at",
    "outcome",
    "result",
    "note",
    "sim",
)
_UPSERT_JOB = (
    f"INSERT INTO jobs ({', '.join(_JOB_COLUMNS)}) VALUES ({', '.join('?' for _ in _JOB_COLUMNS)}) "
    "ON CONFLICT(id) DO UPDATE SET " + ", ".join(f"{c}=excluded.{c}" for c in _JOB_COLUMNS if c != "id")
)


def json_safe(value: Any) -> Any:
    """`value` with every NaN or infinite float replaced by None: JSON has no NaN."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    return value


def _dumps(value: Any) -> str:
    return json.dumps(json_safe(value), default=str, allow_nan=False)


@dataclass
class _Write:
    """One write not yet in the file: a job row (its whole new state) or an event or the hold."""

    sql: str
    params: tuple[Any, ...]
    job: _Row | None = None  # the job row as it will be once written
    event: _Row | None = None  # the event as the SSE stream sends it
    cell: tuple[str, str | None] | None = None


class JobStore:
    def __init__(self, path: Path | str, *, synchronous: str = "FULL", timeout_s: float = 5.0) -> None:
        """`synchronous="NORMAL"` (WAL) survives a killed process but not a power cut; FULL survives both.

        Raises ConfigError naming the path when it is a directory or not an SQLite database.
        """
        if synchronous not in ("FULL", "NORMAL"):
            raise ValueError(f"synchronous must be FULL or NORMAL, got {synchronous!r}")
        self.path = Path(path)
        memory = str(path) == ":memory:"
        try:
            if not memory:
                if self.path.is_dir():
                    raise ConfigError(f"{self.path}: the job store path is a directory, not an SQLite file")
                self.path.parent.mkdir(parents=True, exist_ok=True)
            self._synchronous, self._timeout_s = synchronous, timeout_s
            self._db = self._connect_writer()
            self._db.executescript(_SCHEMA)
            columns = {row["name"] for row in self._db.execute("PRAGMA table_info(jobs)")}
            if "sim" not in columns:  # a store from before the simulated lab's record (seed, container)
                self._db.execute("ALTER TABLE jobs ADD COLUMN sim TEXT")
            # Reads use their own connection: in WAL they never wait for a writer.
            self._read = self._db
            if not memory:
                self._read = sqlite3.connect(
                    str(path), isolation_level=None, check_same_thread=False, timeout=timeout_s
                )
                self._read.row_factory = sqlite3.Row
                self._read.text_factory = _text
            self._next_event_seq = int(self._read.execute("SELECT COALESCE(MAX(seq), 0) FROM events").fetchone()[0]) + 1
            self._next_job_seq = int(self._read.execute("SELECT COALESCE(MAX(seq), 0) FROM jobs").fetchone()[0]) + 1
        except sqlite3.DatabaseError as exc:
            raise ConfigError(f"{self.path}: not a usable job store (SQLite: {exc})") from None
        except OSError as exc:
            raise ConfigError(f"{self.path}: cannot open the job store: {exc}") from None
        self._lock = threading.RLock()  # the pending writes and the write connection
        self._read_lock = threading.Lock()
        self._pending: list[_Write] = []
        self._jobs: dict[str, _Row] = {}  # job rows with a pending write, as they will be
        self._cell: dict[str, str | None] = {}  # cell keys with a pending write
        self.failure: str | None = None  # why the last write failed; None once everything is written
        self.on_failure: Callable[[str], None] | None = None  # called (any thread) when writes start failing
        # Called (any thread) after each commit with the highest event seq now in the file, as
        # `append_event` gave it, and {that seq: the seq in the file} for events another process's
        # writes moved on (see `_event_seqs`).
        self.on_events_written: Callable[[int, dict[int, int]], None] | None = None
        self.fault_hook: Callable[[], None] | None = None  # tests: raise from here to fail a write
        self._write_lock = threading.RLock()  # one flush at a time on the write connection
        self._writer: threading.Thread | None = None
        self._wake = threading.Condition(self._lock)
        self._retry = threading.Event()
        self._closing = False

    # --- writing ---------------------------------------------------------------------------------
    def start_writer(self) -> None:
        """From now on events are written by a background thread (the caller never waits on SQLite)."""
        if self._writer is None:
            self._writer = threading.Thread(target=self._write_loop, name="jobstore-writer", daemon=True)
            self._writer.start()

    def _write_loop(self) -> None:
        while True:
            with self._lock:
                while not self._pending and not self._closing:
                    self._wake.wait()
                if self._closing:
                    return
            if not self._flush():
                self._retry.wait(RETRY_EVERY_S)  # a failing store is retried now and then, or on retry()
                self._retry.clear()

    def _enqueue(self, write: _Write) -> None:
        with self._lock:
            self._pending.append(write)
            if write.job is not None:
                self._jobs[write.job["id"]] = write.job
            if write.cell is not None:
                self._cell[write.cell[0]] = write.cell[1]
            if self._writer is not None:
                self._wake.notify()
                return
            if self.failure is not None:
                return  # kept, in order, until retry()
        self._flush()

    def _flush(self) -> bool:
        """Write every pending write in one transaction; on failure keep them all and say why.

        Only `_lock`'s short sections touch the pending list, so readers never wait for SQLite."""
        with self._write_lock:
            with self._lock:
                batch = list(self._pending)
            if not batch and self.failure is None:  # a failed claim leaves nothing pending: try the file
                return True
            try:
                if self.fault_hook is not None:
                    self.fault_hook()
                self._db.execute("BEGIN IMMEDIATE")
                try:
                    renumbered, next_seq = self._event_seqs(batch)
                    for write in batch:
                        params = write.params
                        if write.event is not None and write.event["seq"] in renumbered:
                            params = (renumbered[write.event["seq"]], *params[1:])
                        self._db.execute(write.sql, params)
                    self._db.execute("COMMIT")
                except BaseException:
                    if self._db.in_transaction:  # SQLITE_FULL has already rolled it back
                        self._db.execute("ROLLBACK")
                    raise
            except sqlite3.IntegrityError:
                raise
            except sqlite3.DatabaseError as exc:  # disk full, locked, I/O error, read-only, corrupt
                self._failed(exc)
                return False
            with self._lock:
                del self._pending[: len(batch)]
                for write in batch:
                    if write.job is not None and self._jobs.get(write.job["id"]) is write.job:
                        del self._jobs[write.job["id"]]
                    if write.cell is not None and self._cell.get(write.cell[0], "") == write.cell[1]:
                        self._cell.pop(write.cell[0], None)
                self.failure = None
                self._next_event_seq = max(self._next_event_seq, next_seq)
            written = [w.event["seq"] for w in batch if w.event is not None]
            if written and self.on_events_written is not None:
                self.on_events_written(max(written), renumbered)
            return True

    def _event_seqs(self, batch: list[_Write]) -> tuple[dict[int, int], int]:
        """The batch's events' seqs in the file, allocated here, inside the write transaction.

        Another process on the same file (a `weigh` beside the daemon) may have written events
        since this store numbered its own: they then follow the file's last event, in the order
        they were emitted. Returns {provisional seq: seq in the file} for those that moved, and
        the seq after the last."""
        events = [w.event["seq"] for w in batch if w.event is not None]
        if not events:
            return {}, 0
        top = int(self._db.execute("SELECT COALESCE(MAX(seq), 0) FROM events").fetchone()[0])
        renumbered = {seq: top + 1 + i for i, seq in enumerate(events) if seq != top + 1 + i}
        return renumbered, top + 1 + len(events)

    def _failed(self, exc: Exception) -> None:
        with self._lock:
            first = self.failure is None
            self.failure = f"the job store {self.path} cannot be written ({exc})"
        if first and self.on_failure is not None:
            self.on_failure(self.failure)

    def _connect_writer(self) -> sqlite3.Connection:
        db = sqlite3.connect(str(self.path), isolation_level=None, check_same_thread=False, timeout=self._timeout_s)
        db.row_factory = sqlite3.Row
        db.text_factory = _text
        db.execute("PRAGMA journal_mode=WAL")
        db.execute(f"PRAGMA synchronous={self._synchronous}")
        return db

    def retry(self) -> bool:
        """Write what is pending now (after space was freed); True when nothing is left pending.

        After a read-only failure the write connection is opened again first: one opened on a
        read-only file stays read-only after the file is made writable."""
        if self.failure is not None and "readonly" in self.failure and str(self.path) != ":memory:":
            with self._write_lock:
                try:
                    fresh = self._connect_writer()
                except sqlite3.DatabaseError as exc:
                    self._failed(exc)
                    return False
                old, self._db = self._db, fresh
                if self._read is not old:
                    old.close()
        ok = self._flush()
        self._retry.set()
        return ok

    def drain(self, timeout_s: float = 10.0) -> bool:
        """Wait (wall time) until the background writer has written everything; False if it could not."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                if not self._pending:
                    return True
                if self._writer is not None and self.failure is None:
                    self._wake.notify()
            if self._writer is None or self.failure is not None:
                return self._flush()
            time.sleep(0.005)
        return not self._pending

    @property
    def pending(self) -> int:
        """Writes held in memory, not yet in the file."""
        return len(self._pending)

    def close(self, locked_wait_s: float = CLOSE_LOCKED_WAIT_S) -> None:
        """Write what is pending, stop the writer, close the file.

        A file another process holds locked is retried for up to `locked_wait_s` (wall time) before
        what is pending is given up; any other failure gives up at once."""
        with self._lock:
            self._closing = True
            self._wake.notify_all()
        self._retry.set()
        if self._writer is not None:
            self._writer.join(timeout=10.0)
        deadline = time.monotonic() + locked_wait_s
        while not self._flush() and "locked" in (self.failure or "") and time.monotonic() < deadline:
            time.sleep(0.05)
        if self._read is not self._db:
            self._read.close()
        self._db.close()

    def _write_job(self, row: _Row) -> None:
        params = tuple(
            _dumps(row[c]) if c in ("request", "result", "sim") and row[c] is not None else row[c] for c in _JOB_COLUMNS
        )
        self._enqueue(_Write(_UPSERT_JOB, params, job=row))

    # --- jobs ----------------------------------------------------------------------------------
    def add(self, request: JobRequest, status: str = "queued") -> None:
        """A new job row; ValueError if a job with that id exists."""
        with self._lock:
            if self.get(request.id) is not None:
                raise ValueError(f"a job with id {request.id!r} already exists")
            row: _Row = {
                "seq": self._next_job_seq,
                "id": request.id,
                "request": json_safe(asdict(request)),
                "status": status,
                "created_at": time.time(),
                "started_at": None,
                "finished_at": None,
                "outcome": None,
                "result": None,
                "note": None,
                "sim": None,
            }
            self._next_job_seq += 1
            self._write_job(row)

    def _row(self, job_id: str) -> _Row | None:
        """The job row with its submission `seq` (pending state first)."""
        with self._lock:
            if job_id in self._jobs:
                return dict(self._jobs[job_id])
        rows = self._query_jobs("SELECT * FROM jobs WHERE id=?", (job_id,))
        return rows[0] if rows else None

    def _update(self, job_id: str, **changes: Any) -> None:
        with self._lock:
            row = self._row(job_id)
            if row is None:
                return
            row.update(changes)
            self._write_job(row)

    def set_status(self, job_id: str, status: str, note: str | None = None) -> None:
        if status not in STATUSES:
            raise ValueError(f"unknown job status {status!r}")
        with self._lock:
            row = self._row(job_id)
            if row is None:
                return
            changes: dict[str, Any] = {"status": status, "note": row["note"] if note is None else note}
            if status == "running":
                changes["started_at"] = time.time()
            elif status != "queued":
                changes["finished_at"] = row["finished_at"] or time.time()
            self._update(job_id, **changes)

    def claim(self, job_id: str) -> bool:
        """Queued → running, atomically in the file: False if the job is no longer queued (cancelled
        meanwhile, claimed by another connection) or if the store cannot write now."""
        if not self._flush():
            return False
        with self._write_lock:
            try:
                cursor = self._db.execute(
                    "UPDATE jobs SET status='running', started_at=? WHERE id=? AND status='queued'",
                    (time.time(), job_id),
                )
            except sqlite3.DatabaseError as exc:
                self._failed(exc)
                return False
            return cursor.rowcount == 1

    def record_sim(self, job_id: str, sim: dict[str, Any]) -> None:
        """The simulated world a job ran in (its seed, the container it started with): to replay it."""
        self._update(job_id, sim=json_safe(sim))

    def count(self) -> int:
        """Jobs ever stored (a restarted daemon's seed stream continues after them)."""
        with self._lock:
            pending = list(self._jobs)
        with self._read_lock:
            in_file = int(self._read.execute("SELECT COUNT(*) FROM jobs").fetchone()[0])
            marks = ",".join("?" for _ in pending)
            known = (
                int(self._read.execute(f"SELECT COUNT(*) FROM jobs WHERE id IN ({marks})", pending).fetchone()[0])
                if pending
                else 0
            )
        return in_file + len(pending) - known

    def record_result(self, result: JobResult, status: str) -> None:
        self._update(
            result.job_id,
            status=status,
            finished_at=time.time(),
            outcome=result.outcome.value,
            result=json_safe(result.to_dict()),
        )

    def _query_jobs(self, query: str, params: tuple[Any, ...] = ()) -> list[_Row]:
        with self._read_lock:
            return [_job_row(r) for r in self._read.execute(query, params).fetchall()]

    def _merged(
        self, query: str, params: tuple[Any, ...], keep: Callable[[_Row], bool], limit: int | None = None
    ) -> list[_Row]:
        """The file's rows for `query` overlaid with the pending ones (those replace or join them),
        in submission order. With `limit`, `query` ends in LIMIT ?, which is given `limit` plus the
        number of pending rows: a pending row may replace a file row that no longer matches.

        The pending rows are read first: a row the writer commits between the two reads is then
        in one or the other (both, at worst). Read the other way round, a job written in between
        is in neither, and the queue runner would not see a job that is waiting."""
        with self._lock:
            pending = {k: dict(v) for k, v in self._jobs.items()}
        if limit is not None:
            params = (*params, limit + len(pending))
        rows = self._query_jobs(query, params)
        by_id = {r["id"]: r for r in rows if r["id"] not in pending}
        by_id.update({k: v for k, v in pending.items() if keep(v)})
        return sorted(by_id.values(), key=lambda r: r["seq"])

    def get(self, job_id: str) -> Job | None:
        row = self._row(job_id)
        return None if row is None else _public(row)

    def recent(self, limit: int = 200) -> list[Job]:
        if limit <= 0:
            return []
        rows = self._merged("SELECT * FROM jobs ORDER BY seq DESC LIMIT ?", (limit,), lambda r: True)
        return [_public(r) for r in rows[-limit:]]

    def with_status(self, status: str) -> list[Job]:
        query = "SELECT * FROM jobs WHERE status=? ORDER BY seq"
        return [_public(r) for r in self._merged(query, (status,), lambda r: r["status"] == status)]

    def next_queued(self) -> Job | None:
        queued = self.with_status("queued")
        return queued[0] if queued else None

    # --- the cell ------------------------------------------------------------------------------
    def set_hold(self, reason: str | None) -> None:
        """Persist the cell's hold (`reason`), or that it is not held (None): a restart honours it."""
        self._enqueue(
            _Write(
                "INSERT OR REPLACE INTO cell (key, value) VALUES ('held_reason', ?)",
                (reason,),
                cell=("held_reason", reason),
            )
        )

    def held_reason(self) -> str | None:
        """The persisted hold's reason, or None when the cell was not held."""
        with self._lock:
            if "held_reason" in self._cell:
                return self._cell["held_reason"]
        with self._read_lock:
            row = self._read.execute("SELECT value FROM cell WHERE key='held_reason'").fetchone()
        return None if row is None else row["value"]

    # --- events --------------------------------------------------------------------------------
    def append_event(self, job_id: str | None, kind: str, data: dict[str, Any]) -> int:
        """Store an event and return its sequence number (written now, or by the background writer).

        The number is the file's next unless another process writes events to the same file
        meanwhile; the write then gives the event the next free number (`on_events_written`)."""
        with self._lock:
            seq, self._next_event_seq = self._next_event_seq, self._next_event_seq + 1
            at = time.time()
            text = _dumps(data)
            event = {"seq": seq, "at": at, "kind": kind, "job_id": job_id, "data": json.loads(text)}
            self._enqueue(
                _Write(
                    "INSERT INTO events (seq, job_id, at, kind, data) VALUES (?, ?, ?, ?, ?)",
                    (seq, job_id, at, kind, text),
                    event=event,
                )
            )
            return seq

    def events(self, job_id: str, after_seq: int = 0, limit: int | None = None) -> list[Event]:
        """The job's events after `after_seq`, oldest first; at most `limit` of them (None: all)."""
        rows = self.events_after(after_seq, job_id, limit=-1 if limit is None else limit)  # -1: no limit
        return [{"seq": e["seq"], "at": e["at"], "kind": e["kind"], "data": e["data"]} for e in rows]

    def events_after(self, after_seq: int, job_id: str | None = None, limit: int = 1000) -> list[Event]:
        """Stored events after `after_seq` (one job's when `job_id` is given), oldest first, in the
        shape the SSE stream sends: {seq, at, kind, job_id, data}."""
        with self._lock:
            pending: list[Event] = [
                _event(w.event)
                for w in self._pending
                if w.event is not None
                and w.event["seq"] > after_seq
                and (job_id is None or w.event["job_id"] == job_id)
            ]
        params: tuple[object, ...] = (after_seq, limit)
        query = "SELECT * FROM events WHERE seq>? ORDER BY seq LIMIT ?"
        if job_id is not None:
            query, params = "SELECT * FROM events WHERE job_id=? AND seq>? ORDER BY seq LIMIT ?", (job_id, *params)
        with self._read_lock:
            stored: list[Event] = [
                {
                    "seq": r["seq"],
                    "at": r["at"],
                    "kind": r["kind"],
                    "job_id": r["job_id"],
                    "data": json.loads(r["data"]),
                }
                for r in self._read.execute(query, params).fetchall()
            ]
        seen = {e["seq"] for e in stored}
        merged = sorted(stored + [e for e in pending if e["seq"] not in seen], key=lambda e: e["seq"])
        return merged if limit < 0 else merged[:limit]

    # --- the HTTP API's queries (cursor pages, Idempotency-Key) ----------------------------------
    def page(
        self, *, status: str | None = None, after_seq: int | None = None, limit: int = 200, descending: bool = False
    ) -> list[tuple[int, Job]]:
        """(seq, job) pairs in submission order (newest first if `descending`), strictly past
        `after_seq` in that order, at most `limit`: what GET /jobs's cursor pages read."""
        where: list[str] = []
        params: list[Any] = []
        if status is not None:
            where.append("status=?")
            params.append(status)
        if after_seq is not None:
            where.append("seq<?" if descending else "seq>?")
            params.append(after_seq)
        query = "SELECT * FROM jobs" + (" WHERE " + " AND ".join(where) if where else "")
        query += f" ORDER BY seq {'DESC' if descending else 'ASC'} LIMIT ?"

        def keep(row: _Row) -> bool:
            past = after_seq is None or (row["seq"] < after_seq if descending else row["seq"] > after_seq)
            return past and (status is None or row["status"] == status)

        rows = self._merged(query, tuple(params), keep, limit)
        if descending:
            rows.reverse()
        return [(int(r["seq"]), _public(r)) for r in rows[:limit]]

    def set_idempotency(self, job_id: str, key: str, digest: str) -> None:
        """Remember the Idempotency-Key a job was submitted with and its request's digest (first wins)."""
        self._enqueue(_Write(_IDEMPOTENCY_INSERT, (key, job_id, digest)))

    def by_idempotency_key(self, key: str) -> tuple[Job, str] | None:
        """The job submitted with `key` and its request's digest, or None."""
        with self._lock:
            pending = [w.params for w in self._pending if w.sql == _IDEMPOTENCY_INSERT and w.params[0] == key]
        if pending:
            job_id, digest = str(pending[0][1]), str(pending[0][2])
        else:
            with self._read_lock:
                row = self._read.execute("SELECT job_id, digest FROM idempotency WHERE key=?", (key,)).fetchone()
            if row is None:
                return None
            job_id, digest = str(row["job_id"]), str(row["digest"])
        job = self.get(job_id)
        return None if job is None else (job, digest)


def _public(row: _Row) -> Job:
    """The row as the daemon, the API and the clients see it (without its `seq`), in the stored order."""
    return {
        "id": row["id"],
        "request": row["request"],
        "status": row["status"],
        "created_at": row["created_at"],
        "started_at": row["started_at"],
        "finished_at": row["finished_at"],
        "outcome": row["outcome"],
        "result": row["result"],
        "note": row["note"],
        "sim": row["sim"],
    }


def _event(event: dict[str, Any]) -> Event:
    """A pending event as the stream sends it (a copy: the pending write keeps its own)."""
    return {
        "seq": event["seq"],
        "at": event["at"],
        "kind": event["kind"],
        "job_id": event["job_id"],
        "data": event["data"],
    }


def _text(raw: bytes) -> str:
    """TEXT as SQLite holds it: bytes that are not UTF-8 (a damaged file) read, not raise."""
    return raw.decode("utf-8", "replace")


def _request(text: str) -> wire.JobRequest:
    """A stored request; one that is not a JSON object (a damaged row) says so instead of raising.

    Not checked field by field: a damaged row reaches the daemon, which fails that job by name."""
    value: object
    try:
        value = json.loads(text)
    except ValueError:
        value = None
    if not isinstance(value, dict):
        value = {"unreadable": text[:200]}  # not a JobRequest: the daemon fails the job, naming why
    return cast(wire.JobRequest, value)  # taken as the store wrote it: not checked on every read


def _job_row(row: sqlite3.Row) -> _Row:
    return {
        "seq": row["seq"],
        "id": row["id"],
        "request": _request(row["request"]),
        "status": row["status"],
        "created_at": row["created_at"],
        "started_at": row["started_at"],
        "finished_at": row["finished_at"],
        "outcome": row["outcome"],
        "result": json.loads(row["result"]) if row["result"] else None,
        "note": row["note"],
        "sim": json.loads(row["sim"]) if row["sim"] else None,
    }
