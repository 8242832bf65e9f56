"""`powderbot sila` over a real daemon: the sila2 client against the server on loopback.

Both run as subprocesses (the daemon on the simulated lab at a high speedup, so a job takes a few
seconds of wall time); the server uses its generated self-signed certificate, whose CA it writes
for the client, and discovery is off so the tests do not announce themselves on the network.
"""

from __future__ import annotations

import json
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any, cast

import pytest
from sila2.client import SilaClient
from sila2.framework import DefinedExecutionError

from powderbot.controller.service.integrations.daemon_jobs import DISPENSE_SPAN, Progress, _Tracker
from powderbot.drivers.lab.materials import builtin_library
from tests.lab_processes import daemon, free_port, powderbot_process

WAIT_S = 60.0


class Cell:
    """The daemon's URL and a sila2 client connected to the SiLA server in front of it."""

    def __init__(self, url: str, client: SilaClient, log: Path | None = None) -> None:
        self.url = url
        self.client = client
        self.dosing: Any = cast(Any, client).PowderDosing  # sila2 adds a feature's client at run time
        self.log = log  # the SiLA server's stderr
        self._log_seen = 0

    def new_log_lines(self) -> list[str]:
        """What the SiLA server logged since the last call."""
        assert self.log is not None
        text = self.log.read_text()
        new, self._log_seen = text[self._log_seen:], len(text)
        return new.splitlines()

    def job(self, job_id: str) -> dict[str, Any]:
        with urllib.request.urlopen(f"{self.url}/jobs/{job_id}", timeout=10) as resp:
            job: dict[str, Any] = json.loads(resp.read())
            return job

    def events(self, job_id: str) -> list[dict[str, Any]]:
        with urllib.request.urlopen(f"{self.url}/jobs/{job_id}/events", timeout=10) as resp:
            return list(json.loads(resp.read())["events"])


def sila_args(daemon_url: str, port: int, *extra: str) -> list[str]:
    return ["sila", "--url", daemon_url, "--port", str(port), "--no-discovery", *extra]


@pytest.fixture(scope="module")
def cell(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Cell]:
    tmp = tmp_path_factory.mktemp("sila")
    # Speedup 25, not the fixture's 100: robot-time watchdogs run on the scaled wall clock, and on
    # a loaded machine a scoop loop's CPU time at 100x passed the 900 s scoop watchdog.
    with daemon(tmp, speedup=25.0) as url:
        ca = tmp / "ca.pem"
        with powderbot_process(  # --port 0: the readiness line names the port it bound
            sila_args(url, 0, "--ca-file", str(ca), "--seed", "1"), tmp / "sila.txt", "sila listening"
        ) as (_, line):
            port = int(line.split(" on ", 1)[1].split()[0].rsplit(":", 1)[1])
            assert port > 0, line
            client = SilaClient("127.0.0.1", port, root_certs=ca.read_bytes())
            try:
                yield Cell(url, client, tmp / "sila.txt")
            finally:
                client.__exit__(None, None, None)


def run_dispense(
    cell: Cell, material: str, target: float, tolerance: float, during: Any = None, progress: list[Any] | None = None
) -> tuple[Any, list[Any]]:
    """Run DispensePowder to its end; returns (responses, intermediate responses seen).

    `progress` collects the execution info's progress as the client receives it (the sila2
    client has no callback for it: its update method is wrapped)."""
    instance = cell.dosing.DispensePowder(material, target, tolerance)
    if progress is not None:
        update = instance._update

        def record(info: Any) -> None:
            if info.progress is not None:
                progress.append(info.progress)
            update(info)

        instance._update = record
    seen: list[Any] = []
    subscription = instance.subscribe_to_intermediate_responses()
    subscription.add_callback(seen.append)
    if during is not None:
        during(instance, seen)
    deadline = time.monotonic() + WAIT_S
    while not instance.done:
        assert time.monotonic() < deadline, "DispensePowder did not finish"
        time.sleep(0.1)
    subscription.cancel()
    return instance.get_responses(), seen


def error_id(excinfo: pytest.ExceptionInfo[DefinedExecutionError]) -> str:
    return excinfo.value.identifier


def test_feature_and_properties(cell: Cell) -> None:
    assert "PowderDosing" in cell.client._features
    feature = cell.client._features["PowderDosing"]
    assert feature._originator == "org.powderbot" and feature._category == "dispensing"
    assert cell.dosing.Materials.get() == builtin_library().names()
    state = cell.dosing.CellState.get()
    assert state.State == "idle" and state.Held is False and state.CurrentJob == ""


def test_dispense_reports_progress_and_the_stored_result(cell: Cell) -> None:
    progress: list[float] = []
    responses, seen = run_dispense(cell, "flour", 15.0, 1.5, progress=progress)
    job = cell.job(responses.JobId)
    assert job["status"] == "done" and job["request"]["material"] == "flour"
    assert job["request"]["tolerance_mg"] == 1.5 and job["request"]["label"].startswith("sila:")
    assert responses.Outcome == job["outcome"]
    assert responses.FinalMass == pytest.approx(job["result"]["final_mg"])
    assert responses.Error == pytest.approx(job["result"]["final_mg"] - 15.0)
    if responses.Outcome == "ok":
        assert abs(responses.Error) <= 1.5 and responses.Reason == ""
    stages = [r.Stage for r in seen]
    assert any(s.startswith("execute_dispense") for s in stages), stages
    masses = [r.CurrentMass for r in seen if r.Stage.startswith("execute_dispense")]
    assert max(masses) > 5.0, masses  # the balance readings came through while it poured
    # Progress only goes forward, ends at 1, and while it pours it is where the dispensed mass is.
    assert progress == sorted(progress) and progress[-1] == 1.0, progress
    assert any(0.0 < p < 1.0 for p in progress), progress
    steps = [e["data"]["reading_mg"] for e in cell.events(responses.JobId) if e["kind"] == "dispense_step"]
    lo, hi = DISPENSE_SPAN
    assert any(p == pytest.approx(lo + (hi - lo) * min(1.0, max(0.0, m / 15.0))) for m in steps for p in progress), (
        steps,
        progress,
    )


def test_unknown_material_is_a_defined_error(cell: Cell) -> None:
    with pytest.raises(DefinedExecutionError) as excinfo:
        run_dispense(cell, "unobtainium", 10.0, 1.0)
    assert error_id(excinfo) == "UnknownMaterial" and "flour" in excinfo.value.message


@pytest.mark.parametrize(("target", "tolerance"), [(1e5, 1.0), (10.0, 20.0)])
def test_impossible_target_is_a_defined_error(cell: Cell, target: float, tolerance: float) -> None:
    with pytest.raises(DefinedExecutionError) as excinfo:
        run_dispense(cell, "flour", target, tolerance)
    assert error_id(excinfo) == "ImpossibleTarget"


def test_hold_and_resume(cell: Cell) -> None:
    cell.dosing.Hold("refilling the flour")
    state = cell.dosing.CellState.get()
    assert state.Held is True and state.HeldReason == "refilling the flour" and state.State == "held"
    cell.dosing.Resume()
    assert cell.dosing.CellState.get().Held is False


def test_defined_errors_are_logged_one_line_each(cell: Cell) -> None:
    cell.new_log_lines()
    raised = []
    for call in (
        lambda: run_dispense(cell, "unobtainium", 10.0, 1.0),
        lambda: run_dispense(cell, "flour", 1e5, 1.0),
        lambda: cell.dosing.Abort(),
    ):
        with pytest.raises(DefinedExecutionError) as excinfo:
            call()
        raised.append(error_id(excinfo))
    assert raised == ["UnknownMaterial", "ImpossibleTarget", "RequestRefused"]
    log = cell.new_log_lines()
    lines = [line for line in log if "defined execution error" in line]
    assert len(lines) == 3, "\n".join(log)  # one line each: no traceback, no frame locals
    for line, identifier in zip(lines, raised, strict=True):
        assert f"defined execution error {identifier}: " in line and "warning" in line, line
    assert not any(marker in line for line in log for marker in ("Caught exception", "Command finished", "locals"))


def test_a_hold_asked_for_mid_job_shows_as_pending_in_cell_state(cell: Cell) -> None:
    pending: list[Any] = []

    def hold_once_running(instance: Any, seen: list[Any]) -> None:
        deadline = time.monotonic() + WAIT_S
        while not any(r.Stage.startswith("execute_") for r in seen):
            assert time.monotonic() < deadline and not instance.done, seen
            time.sleep(0.02)
        cell.dosing.Hold("after this job")
        pending.append(cell.dosing.CellState.get())

    responses, _ = run_dispense(cell, "flour", 15.0, 1.5, during=hold_once_running)
    assert pending[0].HoldPending is True and pending[0].Held is False and pending[0].CurrentJob == responses.JobId
    state = cell.dosing.CellState.get()  # the job ended: the hold took effect
    assert state.Held is True and state.HoldPending is False and state.HeldReason == "after this job"
    cell.dosing.Resume()
    state = cell.dosing.CellState.get()
    assert state.Held is False and state.HoldPending is False


def test_progress_follows_the_stages_then_the_dispensed_mass_and_never_goes_back() -> None:
    seen: list[Progress] = []
    tracker = _Tracker(seen.append, target_mg=20.0)
    stream: list[tuple[str, dict[str, Any]]] = [
        ("job_status", {"status": "running"}),
        ("transition", {"state": "execute_loadContainer"}),
        ("transition", {"state": "execute_scoopLoop_scoop"}),
        ("transition", {"state": "execute_dispense_prepare"}),
        ("scale_reading", {"mass_mg": 0.0}),
        ("dispense_step", {"reading_mg": 5.0, "error_mg": -15.0}),
        ("dispense_step", {"reading_mg": 4.0, "error_mg": -16.0}),  # a reading that dips
        ("dispense_step", {"reading_mg": 19.5, "error_mg": -0.5}),
        ("transition", {"state": "execute_unload"}),
        ("transition", {"state": "complete"}),
    ]
    for kind, data in stream:
        tracker.update(kind, data)
    overall = [p.overall for p in seen]
    lo, hi = DISPENSE_SPAN
    assert overall == sorted(overall) and overall[-1] == 1.0
    assert overall[5] == pytest.approx(lo + (hi - lo) * 0.25) and overall[6] == overall[5]
    assert overall[7] == pytest.approx(lo + (hi - lo) * 19.5 / 20.0) and seen[6].fraction == pytest.approx(0.2)
    assert 0.0 < overall[1] < overall[2] < overall[3] == lo


def test_abort_while_idle_is_refused(cell: Cell) -> None:
    with pytest.raises(DefinedExecutionError) as excinfo:
        cell.dosing.Abort()
    assert error_id(excinfo) == "RequestRefused"


def test_abort_ends_the_running_dispense(cell: Cell) -> None:
    def abort_once_running(instance: Any, seen: list[Any]) -> None:
        deadline = time.monotonic() + WAIT_S
        while not any(r.Stage.startswith("execute_") for r in seen):
            assert time.monotonic() < deadline and not instance.done, seen
            time.sleep(0.02)
        assert cell.dosing.CellState.get().CurrentJob != ""
        cell.dosing.Abort()

    responses, _ = run_dispense(cell, "flour", 40.0, 1.0, during=abort_once_running)
    assert responses.Outcome == "aborted"
    assert cell.job(responses.JobId)["status"] == "aborted"
    cell.dosing.Resume()  # whatever the abort left, the next test starts from idle


def test_unreachable_daemon_is_a_defined_error(tmp_path: Path) -> None:
    dead = f"http://127.0.0.1:{free_port()}"
    port = free_port()
    with powderbot_process(sila_args(dead, port, "--insecure"), tmp_path / "sila.txt", "sila listening"):
        client = SilaClient("127.0.0.1", port, insecure=True)
        try:
            with pytest.raises(DefinedExecutionError) as excinfo:
                cast(Any, client).PowderDosing.CellState.get()
            assert error_id(excinfo) == "DaemonUnreachable" and dead in excinfo.value.message
            with pytest.raises(DefinedExecutionError) as excinfo:
                run_dispense(Cell(dead, client), "flour", 10.0, 1.0)
            assert error_id(excinfo) == "DaemonUnreachable"
        finally:
            client.__exit__(None, None, None)
