"""The daemon's simulated jobs run on robot time that the machine's load cannot touch (ADR 0014).

Each verdict compares what two runs recorded (events, numbers, outcome), never how long anything
took: the same seeded job gives the same record with a CPU-burning neighbour thread and process
beside it as on its own, at any pace, and the same numbers as `powderbot weigh` on that seed.
"""

from __future__ import annotations

import asyncio
import json
import multiprocessing
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

from powderbot.controller.cli.main import main as cli_main
from powderbot.controller.lab.config import load_lab
from powderbot.controller.policies import load_policy
from powderbot.controller.results import JobRequest, JobResult, Outcome
from powderbot.controller.service.daemon import Daemon
from powderbot.controller.service.store import JobStore
from powderbot.drivers.clock import FastForwardLoop, SimulatedTime, run_fast
from powderbot.drivers.errors import ConfigError
from powderbot.drivers.lab.materials import builtin_library
from powderbot.drivers.sim.camera import SimCamera
from tests.controller.service.bay import job_status

LAB = load_lab()
LIBRARY = builtin_library()
POLICY = load_policy(LAB.dispense.policy_model)
FINISHED = {"done", "failed", "aborted", "cancelled", "interrupted"}
HANG_S = 900.0  # only a hung job ends a test here: no verdict depends on how long a job took


def _spin(stop: Any) -> None:
    while not stop.is_set():
        sum(i * i for i in range(2000))


@contextmanager
def _busy_neighbours() -> Iterator[None]:
    """A thread that competes for the interpreter and a process that competes for the CPU."""
    stop_thread = threading.Event()
    stop_process = multiprocessing.get_context("spawn").Event()
    thread = threading.Thread(target=_spin, args=(stop_thread,), daemon=True)
    process = multiprocessing.get_context("spawn").Process(target=_spin, args=(stop_process,), daemon=True)
    thread.start()
    process.start()
    try:
        yield
    finally:
        stop_thread.set()
        stop_process.set()
        thread.join()
        process.join(30)
        if process.is_alive():
            process.kill()


def _record(store: JobStore, job_id: str) -> tuple[list[tuple[str, Any]], dict[str, Any]]:
    """What a job left in the store, without the wall-clock stamps: its events and its result
    (with the simulated world it ran in)."""
    events = [(e["kind"], e["data"]) for e in store.events(job_id)]
    job = store.get(job_id)
    assert job is not None and job["result"] is not None
    return events, {**job["result"], "sim": job["sim"]}


async def _daemon_job(speedup: float, seed: int) -> tuple[list[tuple[str, Any]], dict[str, Any]]:
    store = JobStore(":memory:")
    daemon = Daemon(LAB, store, LIBRARY, POLICY, SimulatedTime(speedup))
    await daemon.start()
    try:
        job_id = daemon.submit(JobRequest("sugar", 15.0, seed=seed, id=f"seed-{seed}"))["id"]
        async with asyncio.timeout(HANG_S):
            while True:
                if job_status(store, job_id) in FINISHED:
                    break
                await asyncio.sleep(0.05)
        return _record(store, job_id)
    finally:
        await daemon.stop()
        store.close()


def test_a_simulated_job_records_the_same_events_and_numbers_beside_busy_neighbours() -> None:
    alone = asyncio.run(_daemon_job(10_000.0, seed=3))
    with _busy_neighbours():
        loaded = asyncio.run(_daemon_job(10_000.0, seed=3))
    assert alone[1]["outcome"] in ("ok", "out_of_tolerance")  # a weighing, not a watchdog's fault
    assert loaded[1] == alone[1]
    assert loaded[0] == alone[0]


def test_the_pace_changes_no_event_of_a_simulated_job() -> None:
    fast = asyncio.run(_daemon_job(10_000.0, seed=5))
    paced = asyncio.run(_daemon_job(400.0, seed=5))
    assert paced == fast


def test_a_job_reads_as_finished_only_once_its_record_is_complete(monkeypatch: pytest.MonkeyPatch) -> None:
    """The job's thread may stall at its very end (descheduled on a loaded machine), after its
    result is stored and before the daemon has written the job's last events. A reader that finds
    the job finished must find its whole record, or the record would depend on when it looked.

    The stall is a gate, not a duration: the job's thread waits in its devices' close until the
    reader has looked at the store once while the thread was stalled."""
    stalled, looked = threading.Event(), threading.Event()
    close = SimCamera.close

    async def stalling_close(camera: SimCamera) -> None:
        stalled.set()
        looked.wait(HANG_S)  # the job's thread, past its result, held until a reader has looked
        await close(camera)

    monkeypatch.setattr(SimCamera, "close", stalling_close)

    async def run() -> tuple[Any, Any]:
        store = JobStore(":memory:")
        daemon = Daemon(LAB, store, LIBRARY, POLICY, SimulatedTime(400.0))
        await daemon.start()
        try:
            job_id = daemon.submit(JobRequest("sugar", 15.0, seed=5, id="seed-5"))["id"]
            async with asyncio.timeout(HANG_S):
                while True:
                    was_stalled = stalled.is_set()  # before the read: the read then saw the stall
                    stored = store.get(job_id)
                    if stored is not None and stored["status"] in FINISHED:
                        break
                    if was_stalled:
                        looked.set()
                    await asyncio.sleep(0.05)
            seen = _record(store, job_id)
        finally:
            looked.set()
            await daemon.stop()
        try:
            return seen, _record(store, job_id)
        finally:
            store.close()

    seen, final = asyncio.run(run())
    assert stalled.is_set() and looked.is_set()
    assert seen == final
    assert seen[0][-1] == ("job_status", {"status": "done", "note": None})


def test_a_result_stored_before_a_crash_gives_the_job_its_status_on_restart() -> None:
    """The daemon stores a job's result while the job still reads `running`, and writes its status
    after the job's last events: a crash in between restarts with the job finished as its result
    says (not interrupted, and the cell not held for it)."""
    request = JobRequest("sugar", 15.0, seed=5, id="a")
    store = JobStore(":memory:")
    store.add(request, status="running")
    store.record_result(JobResult("a", "sugar", 15.0, 2.0, request.mode, Outcome.OUT_OF_TOLERANCE, ""), "running")

    async def restart() -> str:
        daemon = Daemon(LAB, store, LIBRARY, POLICY, SimulatedTime(10_000.0))
        await daemon.start(take_jobs=False)
        try:
            return daemon.cell.state
        finally:
            await daemon.stop()

    try:
        assert asyncio.run(restart()) == "idle"
        job = store.get("a")
        assert job is not None and job["result"] is not None
        assert (job["status"], job["outcome"], job["result"]["outcome"]) == (
            "done",
            "out_of_tolerance",
            "out_of_tolerance",
        )
        assert [(e["kind"], e["data"]) for e in store.events("a")] == [("job_status", {"status": "done"})]
    finally:
        store.close()


def test_a_daemon_job_and_weigh_on_the_same_seed_and_container_agree(tmp_path: Path, capsys: Any) -> None:
    _, daemon_result = asyncio.run(_daemon_job(10_000.0, seed=11))
    assert daemon_result["sim"]["seed"] == 11
    code = cli_main(
        [
            "weigh",
            "--material",
            "sugar",
            "--target-mg",
            "15",
            "--seed",
            "11",
            "--container-mass-g",
            repr(daemon_result["sim"]["container_mass_g"]),
            "--db",
            str(tmp_path / "weigh.sqlite"),
            "--json",
            "--quiet",
        ]
    )
    weighed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert code == 0 and daemon_result["outcome"] == "ok"
    assert weighed["scoop_attempts"] == daemon_result["scoop_attempts"]
    assert weighed["dispense_steps"] == daemon_result["dispense_steps"]
    assert weighed["final_mg"] == daemon_result["final_mg"]
    assert weighed["outcome"] == daemon_result["outcome"]
    assert weighed["total_s"] == daemon_result["total_s"]


def test_a_paced_loop_moves_robot_time_only_from_timer_to_timer() -> None:
    """Computing between two sleeps takes no robot time, paced or not."""

    async def job() -> list[float]:
        loop = asyncio.get_running_loop()
        stamps = []
        for _ in range(5):
            sum(i * i for i in range(200_000))  # the simulator's computing
            stamps.append(loop.time())
            await asyncio.sleep(0.25)
        return stamps

    expected = [0.0, 0.25, 0.5, 0.75, 1.0]
    assert run_fast(job()) == pytest.approx(expected, abs=1e-12)
    assert run_fast(job(), pace=50.0) == pytest.approx(expected, abs=1e-12)


def test_simulated_time_wants_a_positive_pace_and_a_simulated_lab() -> None:
    for bad in (0.0, -1.0, float("inf"), float("nan")):
        with pytest.raises(ValueError, match="positive"):
            SimulatedTime(bad)
        with pytest.raises(ValueError, match="positive"):
            FastForwardLoop(bad)
    real = LAB.model_copy(
        update={
            "devices": LAB.devices.model_copy(update={"arm": LAB.devices.arm.model_copy(update={"driver": "franky"})})
        }
    )
    with pytest.raises(ConfigError, match="^simulated time needs a fully simulated lab"):
        Daemon(real, JobStore(":memory:"), LIBRARY, POLICY, SimulatedTime(10.0))
