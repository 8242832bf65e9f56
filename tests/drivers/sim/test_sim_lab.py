"""The simulated lab's devices: outcomes come from executed motion; unsafe paths are refused first."""

from __future__ import annotations

import json
from typing import Any

import pytest

from powderbot.controller import motions
from powderbot.controller.cli.main import main
from powderbot.controller.lab.config import load_lab
from powderbot.drivers.errors import SafetyViolation
from powderbot.drivers.lab.materials import builtin_library
from powderbot.drivers.protocols import DynamicsFactor, Waypoint
from powderbot.drivers.sim import physics
from powderbot.drivers.sim.lab import SimLab, build_sim_lab
from powderbot.drivers.sim.world import Place

pytestmark = pytest.mark.simtime
LAB = load_lab()
DYN = DynamicsFactor()


async def _ready(material: str = "sugar", **kwargs: Any) -> SimLab:
    sim = build_sim_lab(LAB, builtin_library().get(material), **kwargs)
    await sim.arm.connect()
    sim.world.container_place, sim.world.tool_place = Place.STATION, Place.GRIPPER
    return sim


async def _scoop(sim: SimLab, pitch: float = 40.0, depth: float = 15.0, length: float = 25.0) -> float:
    start = LAB.locations.scoop_start.pose()
    path = motions.scoop_path(start, pitch, depth, length, 100)
    for segment in (motions.scoop_approach(start, pitch), path, motions.scoop_lift(path[-1].pose, 40.0)):
        await sim.arm.move_path(segment, DYN)
    return sim.world.spoon.mass_mg(sim.world.material)


async def test_scoop_outcome_comes_from_the_executed_path_and_depletes_the_container() -> None:
    sim = await _ready("semolina")  # below its heap angle at 40°: the bowl and a heap stay on
    before = sim.world.container_mass_mg
    mass = await _scoop(sim)
    assert 10.0 < mass < 200.0
    assert sim.world.container_mass_mg == pytest.approx(before - mass)
    event = [e for e in sim.world.events if e.kind == "scoop"][-1]
    assert event.detail["pitch_deg"] == 40.0
    assert event.detail["penetration_mm"] == pytest.approx(12.0, abs=0.2)  # D minus A's 3 mm clearance


async def test_a_stroke_above_the_powder_scoops_nothing() -> None:
    sim = await _ready(fill_height_mm=2.0)
    assert await _scoop(sim) == 0.0


async def test_path_into_the_container_wall_is_refused_before_moving() -> None:
    sim = await _ready()
    start = LAB.locations.scoop_start.pose()
    path = motions.scoop_path(start, 40.0, 15.0, 45.0, 50)  # 45 mm stroke in a 40 mm wide container
    pose_before = sim.world.tcp
    with pytest.raises(SafetyViolation, match="container wall"):
        await sim.arm.move_path(path, DYN)
    assert sim.world.tcp == pose_before and sim.arm.path_log == []


async def test_target_outside_the_safe_zone_is_refused_before_moving() -> None:
    sim = await _ready()
    outside = LAB.locations.home.pose().with_position(0.9, 0.0, 0.3)
    with pytest.raises(SafetyViolation, match="waypoint 1.*safe zone"):
        await sim.arm.move_path([Waypoint(LAB.locations.home.pose()), Waypoint(outside)], DYN)
    assert sim.arm.path_log == []


async def test_tilting_over_the_vial_fills_it_and_the_scale_settles() -> None:
    sim = await _ready("SiO2")
    await _scoop(sim, pitch=20.0)  # below sand's heap angle, so the spoon carries a heap to pour
    vial = LAB.locations.vial.pose()
    await sim.arm.move_path([Waypoint(vial.with_position(vial.x_m, vial.y_m, 0.3)), Waypoint(vial)], DYN)
    tare = await sim.scale.tare()
    assert tare.mass_mg == pytest.approx(0.0, abs=0.3)
    await sim.arm.move_path([Waypoint(vial.with_pitch(45.0))], DYN)
    await sim.clock.sleep(0.3)  # the load cell takes a few samples to register the step
    unstable = await sim.scale.read()
    settled = await sim.scale.read_stable()
    assert not unstable.stable and settled.stable
    assert settled.mass_mg == pytest.approx(sim.world.vial_mg, abs=0.3)
    assert sim.world.vial_mg > 5.0


def test_camera_shows_more_powder_for_a_fuller_spoon() -> None:
    assert physics.fill_fraction_percent(0.0) == 0.0
    assert (
        physics.fill_fraction_percent(30.0) < physics.fill_fraction_percent(60.0) <= physics.FILL_MAX_PERCENT
    )


def test_sim_scoop_cli_prints_json_masses(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", "scoop", "--material", "flour", "--trials", "3", "--json", "--seed", "4"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert len(out["masses_mg"]) == 3 and all(m > 0 for m in out["masses_mg"])
    assert len(out["fill_percent"]) == 3


def test_sim_pour_cli_reports_each_step(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", "pour", "--material", "sugar", "--actions", "3,5;3,10;3,15", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert len(out["steps"]) == 3 and out["poured_mg"] == out["steps"][-1]["poured_mg"]


@pytest.mark.parametrize(
    "argv",
    [
        ["sim", "scoop", "--material", "unobtainium"],
        ["sim", "scoop", "--material", "flour", "--trials", "0"],
        ["sim", "pour", "--material", "flour", "--actions", "three"],
        ["sim", "scoop", "--material", "flour", "--depth-mm", "40"],
    ],
)
def test_bad_sim_input_is_a_clear_usage_error(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    assert main(argv) in (2, 3)
    err = capsys.readouterr().err
    assert "error" in err
