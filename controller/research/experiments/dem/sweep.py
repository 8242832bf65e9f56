"""Resumable DEM sweep: one LIGGGHTS rank per job, at most two at a time, one JSON line per run.

Why resumable: a full grid is CPU-hours on this machine and spans sessions. A run is identified by
its key and the sha256 of its generated inputs; a line with both already in the output file is
skipped, so changing a parameter reruns exactly the runs it affects.
"""

from __future__ import annotations

import json
import subprocess
import threading
import time
from collections.abc import Callable, Iterable
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tqdm import tqdm

from powderbot.controller.research.experiments.dem import runner, templates

MAX_WORKERS = 2  # the machine has two cores, shared
# A finished run's working directory → the numbers its record keeps.
Reducer = Callable[[Path], dict[str, object]]
# One JSON line of a sweep's output, as read back: the job's key, settings, DEM parameters and
# result, whose nested shapes differ by kind (heap, bed, scoop) and are read by name.
Record = dict[str, Any]


@dataclass
class Job:
    """A run to do: `build` returns the input files and the reducer of its working directory."""

    key: str
    kind: str
    powder: str
    seed: int
    params: templates.DemParams
    settings: dict[str, object]
    build: Callable[[], tuple[runner.JobFiles, Reducer]]
    _files: runner.JobFiles | None = field(default=None, repr=False)
    _reduce: Reducer | None = field(default=None, repr=False)

    def prepared(self) -> tuple[runner.JobFiles, Reducer]:
        if self._files is None:
            self._files, self._reduce = self.build()
        assert self._reduce is not None
        return self._files, self._reduce

    def sha256(self) -> str:
        return self.prepared()[0].sha256()


Runner = Callable[[Job, float], dict[str, object]]


def liggghts_runner(job: Job, timeout_s: float) -> dict[str, object]:
    """The real thing: run in a temporary directory and reduce (the fake in tests has this shape)."""
    files, reduce = job.prepared()
    res, out = runner.with_job_dir(files, timeout_s, reduce)
    return {"ok": res.ok, "error": res.error, "wall_s": round(res.wall_s, 2), "result": out}


def done_keys(path: Path) -> set[tuple[str, str]]:
    """(key, input sha256) of the successful runs in the file (failed ones are retried on resume);
    torn lines are ignored."""
    keys: set[tuple[str, str]] = set()
    if not path.exists():
        return keys
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        if rec.get("ok"):
            keys.add((rec.get("key", ""), rec.get("input_sha256", "")))
    return keys


def read_records(path: Path) -> list[Record]:
    out: list[Record] = []
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return out


def pending_jobs(jobs: Iterable[Job], out: Path) -> list[Job]:
    """The jobs whose key and input hash have no successful line in `out` yet (a torn last line is closed)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.exists() and out.stat().st_size and not out.read_bytes().endswith(b"\n"):
        with out.open("a") as fh:  # close a line torn by an interrupted write
            fh.write("\n")
    have = done_keys(out)
    return [j for j in jobs if (j.key, j.sha256()) not in have]


def make_record(job: Job, outcome: dict[str, object], version: str) -> dict[str, object]:
    return {
        "key": job.key, "kind": job.kind, "powder": job.powder, "seed": job.seed, "settings": job.settings,
        "ok": outcome.get("ok", False), "error": outcome.get("error", ""), "wall_s": outcome.get("wall_s"),
        "result": outcome.get("result", {}), "dem": job.params.to_dict(), "liggghts_version": version,
        "input_sha256": job.sha256(), "finished_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def run_sweep(jobs: Iterable[Job], out: Path, run: Runner = liggghts_runner, workers: int = MAX_WORKERS,
              timeout_s: float = 600.0, version: str | None = None, progress: bool = True,
              on_record: Callable[[dict[str, object]], None] | None = None) -> list[dict[str, object]]:
    """Run what is not yet in `out`, appending one line per finished run (flushed at once)."""
    workers = max(1, min(workers, MAX_WORKERS))
    todo = pending_jobs(jobs, out)
    version = version if version is not None else runner.liggghts_version()
    lock = threading.Lock()
    records: list[dict[str, object]] = []
    bar = tqdm(total=len(todo), desc=out.name, disable=not progress, unit="run")

    def one(j: Job) -> tuple[Job, dict[str, object]]:
        return j, run(j, timeout_s)

    with ThreadPoolExecutor(max_workers=workers) as pool:
        pending: set[Future[tuple[Job, dict[str, object]]]] = set()
        queue = list(todo)
        while queue or pending:
            while queue and len(pending) < workers:
                job = queue.pop(0)
                pending.add(pool.submit(one, job))
            finished, pending = wait(pending, return_when=FIRST_COMPLETED)
            for fut in finished:
                job, outcome = fut.result()
                rec = make_record(job, outcome, version)
                with lock, out.open("a") as fh:
                    fh.write(json.dumps(rec, sort_keys=True) + "\n")
                records.append(rec)
                if on_record is not None:
                    on_record(rec)
                bar.update(1)
                bar.set_postfix_str(f"{job.key} {outcome.get('wall_s')} s")
    bar.close()
    return records


class GitCommitter:
    """Commit only the given paths, at most every `every_s` seconds (the sweep runs unattended)."""

    def __init__(self, repo: Path, paths: list[str], every_s: float, message: str) -> None:
        self.repo, self.paths, self.every_s, self.message = repo, paths, every_s, message
        self.last = time.monotonic()

    def maybe(self, force: bool = False) -> None:
        if not force and time.monotonic() - self.last < self.every_s:
            return
        self.last = time.monotonic()
        for _ in range(10):
            if (self.repo / ".git" / "index.lock").exists():
                time.sleep(3)
                continue
            add = subprocess.run(["git", "add", *self.paths], cwd=self.repo, capture_output=True)
            if add.returncode != 0:
                time.sleep(3)
                continue
            subprocess.run(["git", "commit", "-q", "-m", self.message, "--", *self.paths], cwd=self.repo,
                           capture_output=True)
            return
