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
from typing import Any

import pytest
from lab_processes import daemon, free_port, powderbot_process
from sila2.client import SilaClient
from sila2.framework import DefinedExecutionError

from powderbot.drivers.lab.materials import builtin_library

WAIT_S = 60.0


class Cell:
    """The daemon's URL and a sila2 client connected to the SiLA server in front of it."""

    def __init__(self, url: str, client: SilaClient) -> None:
        self.url = url
        self.client = client
        self.dosing: Any = client.PowderDosing

    def job(self, job_id: str) -> dict[str, Any]:
        with urllib.request.urlopen(f"{self.url}/jobs/{job_id}", timeout=10) as resp:
            return json.loads(resp.read())


def sila_args(daemon_url: str, port: int, *extra: str) -> list[str]:
    return ["sila", "--url", daemon_url, "--port", str(port), "--no-discovery", *extra]


@pytest.fixture(scope="module")
def cell(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Cell]:
    tmp = tmp_path_factory.mktemp("sila")
    with daemon(tmp) as url:
        port, ca = free_port(), tmp / "ca.pem"
        with powderbot_process(
            sila_args(url, port, "--ca-file", str(ca), "--seed", "1"), tmp / "sila.txt", "sila listening"
        ):
            client = SilaClient("127.0.0.1", port, root_certs=ca.read_bytes())
            try:
                yield Cell(url, client)
            finally:
                client.__exit__(None, None, None)


def run_dispense(cell: Cell, material: str, target: float, tolerance: float, during: Any = None) -> tuple[Any, list]:
    """Run DispensePowder to its end; returns (responses, intermediate responses seen)."""
    instance = cell.dosing.DispensePowder(material, target, tolerance)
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
    responses, seen = run_dispense(cell, "flour", 15.0, 1.5)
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


def test_abort_while_idle_is_refused(cell: Cell) -> None:
    with pytest.raises(DefinedExecutionError) as excinfo:
        cell.dosing.Abort()
    assert error_id(excinfo) == "RequestRefused"


def test_abort_ends_the_running_dispense(cell: Cell) -> None:
    def abort_once_running(instance: Any, seen: list) -> None:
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
                client.PowderDosing.CellState.get()
            assert error_id(excinfo) == "DaemonUnreachable" and dead in excinfo.value.message
            with pytest.raises(DefinedExecutionError) as excinfo:
                run_dispense(Cell(dead, client), "flour", 10.0, 1.0)
            assert error_id(excinfo) == "DaemonUnreachable"
        finally:
            client.__exit__(None, None, None)
