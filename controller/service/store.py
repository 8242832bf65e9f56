"""The job store: every job, its status, its events and its result in one SQLite file per lab.

Written as things happen, in WAL mode, so a crash loses at most the event in flight. The default
is synchronous=FULL (an fsync per commit: survives a power cut too); the daemon opens it with
synchronous=NORMAL, which still survives a killed process (what crash recovery needs) without an
fsync per event, each of which would cost the event loop ~5 ms on an ordinary disk. The daemon
keeps its queue here too; `powderbot weigh` records its single job the same way.
"""

from __future__ import annotations

import json
import sqlite3
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from powderbot.controller.results import JobRequest, JobResult

JobRow = dict[str, Any]

STATUSES = ("queued", "running", "done", "failed", "aborted", "cancelled", "interrupted")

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
"""


class JobStore:
    def __init__(self, path: Path | str, *, synchronous: str = "FULL") -> None:
        """`synchronous="NORMAL"` (WAL) survives a killed process but not a power cut; FULL survives both."""
        if synchronous not in ("FULL", "NORMAL"):
            raise ValueError(f"synchronous must be FULL or NORMAL, got {synchronous!r}")
        self.path = Path(path)
        if str(path) != ":memory:":
            self.path.parent.mkdir(parents=True, exist_ok=True)
        self._db = sqlite3.connect(str(path), isolation_level=None, check_same_thread=False)
        self._db.row_factory = sqlite3.Row
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute(f"PRAGMA synchronous={synchronous}")
        self._db.executescript(_SCHEMA)
        columns = {row["name"] for row in self._db.execute("PRAGMA table_info(jobs)")}
        if "sim" not in columns:  # a store from before the simulated lab's record (seed, container)
            self._db.execute("ALTER TABLE jobs ADD COLUMN sim TEXT")

    def close(self) -> None:
        self._db.close()

    # --- jobs ----------------------------------------------------------------------------------
    def add(self, request: JobRequest, status: str = "queued") -> None:
        self._db.execute(
            "INSERT INTO jobs (id, request, status, created_at) VALUES (?, ?, ?, ?)",
            (request.id, json.dumps(asdict(request)), status, time.time()),
        )

    def set_status(self, job_id: str, status: str, note: str | None = None) -> None:
        if status not in STATUSES:
            raise ValueError(f"unknown job status {status!r}")
        now = time.time()
        if status == "running":
            self._db.execute(
                "UPDATE jobs SET status=?, started_at=?, note=COALESCE(?, note) WHERE id=?",
                (status, now, note, job_id),
            )
        else:
            finished = now if status not in ("queued",) else None
            self._db.execute(
                "UPDATE jobs SET status=?, finished_at=COALESCE(?, finished_at), note=COALESCE(?, note) WHERE id=?",
                (status, finished, note, job_id),
            )

    def claim(self, job_id: str) -> bool:
        """Queued → running, atomically: False if the job is no longer queued (cancelled meanwhile)."""
        cursor = self._db.execute(
            "UPDATE jobs SET status='running', started_at=? WHERE id=? AND status='queued'", (time.time(), job_id)
        )
        return cursor.rowcount == 1

    def record_sim(self, job_id: str, sim: dict[str, Any]) -> None:
        """The simulated world a job ran in (its seed, the container it started with): to replay it."""
        self._db.execute("UPDATE jobs SET sim=? WHERE id=?", (json.dumps(sim), job_id))

    def count(self) -> int:
        """Jobs ever stored (a restarted daemon's seed stream continues after them)."""
        return int(self._db.execute("SELECT COUNT(*) FROM jobs").fetchone()[0])

    def record_result(self, result: JobResult, status: str) -> None:
        self._db.execute(
            "UPDATE jobs SET status=?, finished_at=?, outcome=?, result=? WHERE id=?",
            (status, time.time(), result.outcome.value, json.dumps(result.to_dict()), result.job_id),
        )

    def get(self, job_id: str) -> JobRow | None:
        row = self._db.execute("SELECT * FROM jobs WHERE id=?", (job_id,)).fetchone()
        return None if row is None else _job_row(row)

    def recent(self, limit: int = 200) -> list[JobRow]:
        rows = self._db.execute("SELECT * FROM jobs ORDER BY seq DESC LIMIT ?", (limit,)).fetchall()
        return [_job_row(r) for r in reversed(rows)]

    def with_status(self, status: str) -> list[JobRow]:
        rows = self._db.execute("SELECT * FROM jobs WHERE status=? ORDER BY seq", (status,)).fetchall()
        return [_job_row(r) for r in rows]

    def next_queued(self) -> JobRow | None:
        row = self._db.execute("SELECT * FROM jobs WHERE status='queued' ORDER BY seq LIMIT 1").fetchone()
        return None if row is None else _job_row(row)

    # --- events --------------------------------------------------------------------------------
    def append_event(self, job_id: str | None, kind: str, data: dict[str, Any]) -> int:
        cursor = self._db.execute(
            "INSERT INTO events (job_id, at, kind, data) VALUES (?, ?, ?, ?)",
            (job_id, time.time(), kind, json.dumps(data, default=str)),
        )
        return int(cursor.lastrowid or 0)

    def events(self, job_id: str, after_seq: int = 0, limit: int | None = None) -> list[JobRow]:
        """The job's events after `after_seq`, oldest first; at most `limit` of them (None: all)."""
        rows = self.events_after(after_seq, job_id, limit=-1 if limit is None else limit)  # -1: no limit
        return [{k: v for k, v in row.items() if k != "job_id"} for row in rows]

    def events_after(self, after_seq: int, job_id: str | None = None, limit: int = 1000) -> list[JobRow]:
        """Stored events after `after_seq` (one job's when `job_id` is given), oldest first, in the
        shape the SSE stream sends: {seq, at, kind, job_id, data}."""
        params: tuple[object, ...] = (after_seq, limit)
        query = "SELECT * FROM events WHERE seq>? ORDER BY seq LIMIT ?"
        if job_id is not None:
            query, params = "SELECT * FROM events WHERE job_id=? AND seq>? ORDER BY seq LIMIT ?", (job_id, *params)
        return [
            {"seq": r["seq"], "at": r["at"], "kind": r["kind"], "job_id": r["job_id"], "data": json.loads(r["data"])}
            for r in self._db.execute(query, params).fetchall()
        ]


def _job_row(row: sqlite3.Row) -> dict[str, Any]:
    return {
        "id": row["id"],
        "request": json.loads(row["request"]),
        "status": row["status"],
        "created_at": row["created_at"],
        "started_at": row["started_at"],
        "finished_at": row["finished_at"],
        "outcome": row["outcome"],
        "result": json.loads(row["result"]) if row["result"] else None,
        "note": row["note"],
        "sim": json.loads(row["sim"]) if row["sim"] else None,
    }
