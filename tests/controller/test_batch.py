"""Batch jobs: one powder into several vials of the rack in one trip (issue 18)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import cast

import pytest

from powderbot.controller.controller import WeighingController
from powderbot.controller.events import EventBus
from powderbot.controller.lab.config import load_lab
from powderbot.controller.lab.devices import build_devices
from powderbot.controller.policies import load_policy
from powderbot.controller.results import JobRejected, JobRequest
from powderbot.drivers.clock import LoopClock
from powderbot.drivers.lab.materials import builtin_library
from powderbot.drivers.sim.arm import SimArm

LAB = load_lab()


def _controller(material: str, seed: int = 5, container_mass_g: float | None = None) -> WeighingController:
    devices = build_devices(
        LAB, builtin_library().get(material), LoopClock(), seed=seed, container_mass_g=container_mass_g
    )
    return WeighingController(LAB, devices, load_policy(LAB.dispense.policy_model), EventBus(log_events=False))


@pytest.mark.simtime
async def test_a_batch_doses_each_vial_of_the_rack_in_one_trip() -> None:
    controller = _controller("NaCl")
    targets = [15.0, 20.0, 15.0]
    batch = await controller.run_batch([JobRequest("NaCl", t) for t in targets])
    world = cast(SimArm, controller.devices.arm).world  # the simulated lab's arm
    assert [r.target_mg for r in batch.results] == targets and batch.queued == []
    for i, result in enumerate(batch.results):
        # Each result is its own vial's dose, weighed against that vial's tare.
        assert result.final_mg == pytest.approx(world.vial_masses_mg[i], abs=0.6)
        assert result.outcome.value in ("ok", "out_of_tolerance")
    assert all(r.final_mg is not None and r.final_mg > 0.0 for r in batch.results)  # every vial got powder
    traces = [r.state_trace for r in batch.results]
    # Container and spatula come out once and go back once.
    assert "execute_loadContainer" in traces[0] and all("execute_loadContainer" not in t for t in traces[1:])
    assert "execute_unload" in traces[-1] and all("execute_unload" not in t for t in traces[:-1])
    assert all(t[-1] == "execute_nextVial" for t in traces[:-1])
    assert world.container_place.value == "holder" and world.tool_place.value == "holder"
    # Nothing fell beside the vials while dosing (what is left on the parked spatula is counted apart).
    fell_beside = sum(float(e.detail["released_mg"]) for e in world.events if e.detail.get("into") == "spilled")
    assert fell_beside < 0.1 * sum(world.vial_masses_mg.values()), fell_beside
    # Cheaper than three single jobs, which each pay the load → unload trip.
    single = await _controller("NaCl").run_job(JobRequest("NaCl", 15.0))
    assert sum(r.total_s for r in batch.results) < len(targets) * single.total_s


@pytest.mark.simtime
async def test_a_batch_that_runs_the_source_dry_keeps_the_vials_done_and_queues_the_rest() -> None:
    controller = _controller("NaCl", container_mass_g=0.09)  # enough for a few doses, not eight
    requests = [JobRequest("NaCl", 15.0) for _ in range(8)]
    batch = await controller.run_batch(requests)
    outcomes = [r.outcome.value for r in batch.results]
    assert outcomes[-1] == "depleted"
    assert all(o in ("ok", "out_of_tolerance") for o in outcomes[:-1])
    assert len(batch.results) + len(batch.queued) == 8
    assert batch.queued and [q.id for q in batch.queued] == [r.id for r in requests[len(batch.results) :]]
    assert controller.state == "held"


def test_a_batch_larger_than_the_rack_or_of_two_powders_is_refused() -> None:
    controller = _controller("NaCl")
    with pytest.raises(JobRejected, match="vials"):
        controller.validate_batch([JobRequest("NaCl", 15.0) for _ in range(len(LAB.locations.vials) + 1)])
    with pytest.raises(JobRejected, match="one powder"):
        controller.validate_batch([JobRequest("NaCl", 15.0), JobRequest("flour", 15.0)])


def test_the_lab_file_lists_the_rack_and_vial_defaults_to_it() -> None:
    assert LAB.locations.vials[0] == LAB.locations.vial and len(LAB.locations.vials) == 8
    data = LAB.model_dump()
    data["locations"].pop("vials")
    assert type(LAB).model_validate(data).locations.vials == [LAB.locations.vial]


def test_weigh_vials_prints_one_result_per_vial(tmp_path: Path) -> None:
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "powderbot.controller.cli.main",
            "weigh",
            "--material",
            "NaCl",
            "--target-mg",
            "15",
            "--vials",
            "2",
            "--seed",
            "3",
            "--json",
            "--quiet",
            "--db",
            str(tmp_path / "r.sqlite"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    lines = [json.loads(line) for line in out.stdout.splitlines() if line.strip()]
    assert len(lines) == 2 and {r["material"] for r in lines} == {"NaCl"}
    assert out.returncode in (0, 1)
