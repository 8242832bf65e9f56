"""PyLabRobot's own `PowderDispenser` frontend driving the powderbot backend against a real daemon.

The daemon is a subprocess on the simulated lab (high speedup: a dose takes a few seconds of wall
time). Every dose is checked against what the daemon stored for that job.
"""

from __future__ import annotations

import asyncio
import json
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from pylabrobot.machines.backend import MachineBackend  # type: ignore[import-untyped]
from pylabrobot.powder_dispensing import PowderDispenser  # type: ignore[import-untyped]
from pylabrobot.resources import Powder, cor_96_wellplate_360uL_Fb  # type: ignore[import-untyped]

from powderbot.controller.service.client import DaemonUnavailable
from powderbot.controller.service.integrations.daemon_jobs import JobRefused
from powderbot.controller.service.integrations.pylabrobot_backend import DispenseFailed, PowderbotDispenserBackend
from tests.lab_processes import daemon, free_port

WAIT_S = 60.0
SEED = 1  # the simulated world of every job: reproducible doses


@pytest.fixture(scope="module")
def daemon_url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    with daemon(tmp_path_factory.mktemp("plr")) as url:
        yield url


def http(url: str, method: str = "GET") -> dict[str, Any]:
    request = urllib.request.Request(url, method=method, data=b"{}" if method == "POST" else None)
    request.add_header("Content-Type", "application/json")
    with urllib.request.urlopen(request, timeout=10) as resp:
        body: dict[str, Any] = json.loads(resp.read())
        return body


def wait_for_running_job(url: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while not http(f"{url}/state")["current_job"]:
        assert time.monotonic() < deadline, "no job started"
        time.sleep(0.05)


async def test_frontend_doses_each_well_through_the_daemon(daemon_url: str) -> None:
    plate = cor_96_wellplate_360uL_Fb(name="plate")
    async with PowderDispenser(backend=PowderbotDispenserBackend(daemon_url, seed=SEED)) as dispenser:
        results = await asyncio.wait_for(
            dispenser.dispense(
                [plate["A1"][0], plate["A2"][0]], [Powder("flour"), Powder("NaCl")], [10.0, 20.0], tolerance_mg=1.5
            ),
            WAIT_S,
        )
    assert len(results) == 2
    for result, (material, target, well) in zip(results, [("flour", 10.0, "A1"), ("NaCl", 20.0, "A2")], strict=True):
        job = http(f"{daemon_url}/jobs/{result['job_id']}")
        assert job["status"] == "done" and job["request"]["material"] == material
        assert job["request"]["target_mg"] == target and job["request"]["tolerance_mg"] == 1.5
        assert job["request"]["label"] == f"pylabrobot:plate_well_{well}"
        assert result["actual_amount"] == pytest.approx(job["result"]["final_mg"])
        assert result["outcome"] == job["outcome"] and result["outcome"] in ("ok", "out_of_tolerance")
        assert result["error_mg"] == pytest.approx(result["actual_amount"] - target)
        if result["outcome"] == "ok":
            assert abs(result["actual_amount"] - target) <= 1.5
    assert results[0]["job_id"] != results[1]["job_id"]


async def test_unknown_powder_is_refused_before_anything_moves(daemon_url: str) -> None:
    plate = cor_96_wellplate_360uL_Fb(name="plate")
    before = len(http(f"{daemon_url}/jobs")["jobs"])
    async with PowderDispenser(backend=PowderbotDispenserBackend(daemon_url, seed=SEED)) as dispenser:
        with pytest.raises(JobRefused) as excinfo:
            await dispenser.dispense(plate["A1"][0], Powder("unobtainium"), 10.0)
    assert excinfo.value.field == "material" and "flour" in str(excinfo.value)
    assert len(http(f"{daemon_url}/jobs")["jobs"]) == before


async def test_an_aborted_dose_raises_with_the_completed_ones(daemon_url: str) -> None:
    plate = cor_96_wellplate_360uL_Fb(name="plate")
    async with PowderDispenser(backend=PowderbotDispenserBackend(daemon_url, tolerance_mg=2.0, seed=SEED)) as dispenser:
        task = asyncio.ensure_future(dispenser.dispense(plate["B1"][0], Powder("flour"), 40.0))
        await asyncio.to_thread(wait_for_running_job, daemon_url)
        await asyncio.to_thread(http, f"{daemon_url}/abort", "POST")
        with pytest.raises(DispenseFailed) as excinfo:
            await asyncio.wait_for(task, WAIT_S)
    assert excinfo.value.end.outcome == "aborted" and excinfo.value.results == []
    assert http(f"{daemon_url}/jobs/{excinfo.value.end.job_id}")["status"] == "aborted"
    http(f"{daemon_url}/resume", "POST")


async def test_setup_fails_when_the_daemon_is_unreachable() -> None:
    dispenser = PowderDispenser(backend=PowderbotDispenserBackend(f"http://127.0.0.1:{free_port()}"))
    with pytest.raises(DaemonUnavailable):
        await dispenser.setup()
    assert not dispenser.setup_finished


def test_backend_serializes_without_its_token(tmp_path: Path) -> None:
    backend = PowderbotDispenserBackend("http://127.0.0.1:9999", token="secret-token-0123456789", tolerance_mg=0.5)
    data = backend.serialize()
    assert "secret" not in json.dumps(data)
    again = MachineBackend.deserialize(data)
    assert isinstance(again, PowderbotDispenserBackend)
    assert again.url == "http://127.0.0.1:9999" and again.tolerance_mg == 0.5
