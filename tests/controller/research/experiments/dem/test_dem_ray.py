"""The DEM sweep on Ray (optional extra): records as they arrive, resumable, a killed worker's run retried.

Runs a local Ray of two CPUs with a fake runner (no LIGGGHTS); skipped where Ray is not installed.
"""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

ray = pytest.importorskip("ray")

from powderbot.controller.research.experiments.dem import ray_sweep, runner, sweep, templates  # noqa: E402


def _job(key: str) -> sweep.Job:
    def build() -> tuple[runner.JobFiles, object]:
        return runner.JobFiles(f"# {key}\n"), lambda d: {}

    return sweep.Job(key, "scoop", "SiO2", 0, templates.DemParams(2000.0), {"key": key}, build)  # type: ignore[arg-type]


def fake_runner(job: sweep.Job, timeout_s: float) -> dict[str, object]:
    return {"ok": True, "error": "", "wall_s": 0.01, "result": {"scooped_mg": float(len(job.key))}}


def dies_once_runner(job: sweep.Job, timeout_s: float) -> dict[str, object]:
    """Kills its own worker process the first time it sees a job (a marker file remembers)."""
    marker = Path(str(job.settings["marker_dir"])) / job.key
    if not marker.exists():
        marker.write_text("died")
        os._exit(1)
    return fake_runner(job, timeout_s)


@pytest.fixture(scope="module")
def local_ray() -> Iterator[None]:
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    yield
    ray.shutdown()


def test_records_arrive_once_each_and_a_resumed_sweep_runs_nothing(local_ray: None, tmp_path: Path) -> None:
    out = tmp_path / "scoop.jsonl"
    seen: list[str] = []
    jobs = [_job(f"scoop|SiO2|p{p}|d15|l25|s0") for p in (20, 30, 40)]
    recs = ray_sweep.run_sweep_ray(jobs, out, run=fake_runner, version="fake",
                                   on_record=lambda r: seen.append(str(r["key"])))
    assert sorted(seen) == sorted(j.key for j in jobs) and len(recs) == 3
    lines = [json.loads(x) for x in out.read_text().splitlines()]
    assert sorted(x["key"] for x in lines) == sorted(j.key for j in jobs) and all(x["ok"] for x in lines)
    assert ray_sweep.run_sweep_ray(jobs, out, run=fake_runner, version="fake") == []
    assert len(out.read_text().splitlines()) == 3


def test_a_killed_workers_run_is_retried_and_recorded_once(local_ray: None, tmp_path: Path) -> None:
    out = tmp_path / "scoop.jsonl"
    job = _job("scoop|SiO2|p40|d15|l25|s1")
    job.settings["marker_dir"] = str(tmp_path)
    (rec,) = ray_sweep.run_sweep_ray([job], out, run=dies_once_runner, version="fake", max_retries=1)
    assert rec["ok"] is True and (tmp_path / job.key).read_text() == "died"
    assert len(out.read_text().splitlines()) == 1


def test_a_worker_that_keeps_dying_is_recorded_as_failed_and_retried_on_resume(local_ray: None, tmp_path: Path) -> None:
    out = tmp_path / "scoop.jsonl"
    job = _job("scoop|SiO2|p50|d15|l25|s0")
    job.settings["marker_dir"] = str(tmp_path)
    (record,) = ray_sweep.run_sweep_ray([job], out, run=dies_once_runner, version="fake", max_retries=0)
    rec: dict[str, Any] = record  # a JSON record
    assert rec["ok"] is False and rec["error"].startswith("ray: ")
    (again,) = ray_sweep.run_sweep_ray([job], out, run=dies_once_runner, version="fake", max_retries=0)
    assert again["ok"] is True  # the failed line does not count as done; the marker lets it live now


def test_the_sweep_command_takes_ray_alone_or_with_an_address() -> None:
    import argparse

    from powderbot.controller.research.experiments.dem import cli

    parser = argparse.ArgumentParser()
    cli.register_dem_commands(parser.add_subparsers(dest="command"))
    assert parser.parse_args(["dem", "sweep"]).ray is None
    assert parser.parse_args(["dem", "sweep", "--ray"]).ray == ""
    args = parser.parse_args(["dem", "sweep", "--ray", "ray://head:10001", "--retries", "3"])
    assert (args.ray, args.retries) == ("ray://head:10001", 3)
    for bad in (["--workers", "0"], ["--retries", "-1"], ["--retries", "x"]):
        with pytest.raises(SystemExit) as exc:
            parser.parse_args(["dem", "sweep", *bad])
        assert exc.value.code == 2
