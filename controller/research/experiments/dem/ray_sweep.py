"""The DEM sweep on Ray: a local Ray on this machine's cores by default, a cluster when given its address.

Why Ray and not the thread pool of `sweep.run_sweep`: a cluster a lab already has can take the
CPU-hours of a resolved grid, and Ray re-executes a task whose worker process died (killed, out of
memory, a lost node) up to `max_retries` times. Resumability is the same as the local sweep's: the
driver writes one JSON line per finished run as it arrives, and a run whose key and input hash are
already in the file is skipped. Ray is an optional extra (`pip install 'powderbot[ray]'`).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from powderbot.controller.research.experiments.dem import runner, sweep

MAX_RETRIES = 2  # a killed worker's run is tried this many more times before it is recorded as failed


def _ray() -> Any:
    try:
        import ray
    except ImportError:
        raise SystemExit("powderbot sim dem sweep --ray needs Ray: pip install 'powderbot[ray]'") from None
    return ray


def _one(job: sweep.Job, run: sweep.Runner, timeout_s: float) -> dict[str, object]:
    return run(job, timeout_s)


def run_sweep_ray(jobs: Iterable[sweep.Job], out: Path, run: sweep.Runner = sweep.liggghts_runner,
                  address: str | None = None, num_cpus: int | None = None, timeout_s: float = 600.0,
                  max_retries: int = MAX_RETRIES, version: str | None = None,
                  on_record: Callable[[dict[str, object]], None] | None = None) -> list[dict[str, object]]:
    """Run what is not yet in `out` as Ray tasks (one CPU each), appending each record as it finishes.

    `address` None starts a local Ray with `num_cpus` (default: all of this machine's cores) and stops
    it afterwards; an address ("auto", "ray://host:10001") joins that cluster. A Ray that is already
    running in this process is used as it is.
    """
    ray = _ray()
    todo = sweep.pending_jobs(jobs, out)
    if not todo:
        return []
    version = version if version is not None else runner.liggghts_version()
    started_here = not ray.is_initialized()
    if started_here:
        if address:
            ray.init(address=address, log_to_driver=False)
        else:
            ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False)
    records: list[dict[str, object]] = []
    try:
        task = ray.remote(num_cpus=1, max_retries=max_retries)(_one)
        refs = {task.remote(job, run, timeout_s): job for job in todo}
        while refs:
            done, _ = ray.wait(list(refs), num_returns=1)
            for ref in done:
                job = refs.pop(ref)
                try:
                    outcome = ray.get(ref)
                except ray.exceptions.RayError as exc:  # the task failed, or its worker died past its retries
                    first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
                    outcome = {"ok": False, "error": f"ray: {type(exc).__name__}: {first}"[:300], "wall_s": None,
                               "result": {}}
                rec = sweep.make_record(job, outcome, version)
                with out.open("a") as fh:
                    fh.write(json.dumps(rec, sort_keys=True) + "\n")
                records.append(rec)
                if on_record is not None:
                    on_record(rec)
    finally:
        if started_here:
            ray.shutdown()
    return records
