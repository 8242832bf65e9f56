"""Scoops through the simulated lab's world follow the physics' stated laws on the Fig. 3 grid.

The grid is the paper's method (Section 3.2); its results are not a target here: what Fig. 3 shows
beside the simulated lab is a report (docs/results.md), never a test. Scoops are driven straight
through the world along the eqn (1) paths the rig and the controller
execute (approach, stroke, lift); only the arm's per-waypoint IK check is skipped, which changes no
outcome and would cost 50 ms a scoop. Every level of a powder shares one seed, as the grid search does.
"""

from __future__ import annotations

import numpy as np
import pytest

from powderbot.controller import motions
from powderbot.controller.lab.config import LabConfig
from powderbot.controller.research.experiments.grid import CENTRE, SWEEPS, lab_for_length
from powderbot.drivers.lab.materials import Material, library_with
from powderbot.drivers.sim import physics
from powderbot.drivers.sim.world import Place, PowderWorld

N = 30
LIBRARY = library_with(None)
POWDERS = [m.name for m in LIBRARY.materials]
COHESIVE = ("pectin", "flour")
FREE_FLOWING = ("SiO2", "sugar", "NaCl")


def scoops(
    lab: LabConfig, material: Material, pitch: float, depth: float, length: float, n: int = N, seed: int = 11
) -> list[tuple[float, float, int]]:
    """(mass mg, visible fill %, lumps) of n scoops from one container."""
    lab = lab_for_length(lab, length)
    world = PowderWorld(lab, material, seed)
    world.container_place, world.tool_place = Place.STATION, Place.GRIPPER
    start = lab.locations.scoop_start.pose()
    path = motions.scoop_path(start, pitch, depth, length, lab.scoop.waypoints)
    poses = [
        w.pose
        for w in (
            *motions.scoop_approach(start, pitch),
            *path,
            *motions.scoop_lift(path[-1].pose, lab.scoop.lift_mm),
        )
    ]
    out = []
    for _ in range(n):
        world.on_path(poses, 0.25, 0.0)
        fill = physics.fill_fraction_percent(world.spoon_volume_mm3())
        out.append((world.spoon.mass_mg(material), fill, len(world.spoon.lumps_mg)))
    return out


def sweep_means(lab: LabConfig, powder: str, parameter: str) -> list[float]:
    material = LIBRARY.get(powder)
    means = []
    for value in SWEEPS[parameter]:
        point = dict(CENTRE, **{parameter: value})
        masses = [m for m, _, _ in scoops(lab, material, point["pitch_deg"], point["depth_mm"], point["length_mm"])]
        means.append(float(np.mean(masses)))
    return means


@pytest.mark.parametrize("powder", POWDERS)
def test_scooped_mass_falls_with_pitch(lab: LabConfig, powder: str) -> None:
    # The DEM-fitted pitch shedding (σ > 0 below an AoR of 70°) through the executed paths.
    means = sweep_means(lab, powder, "pitch_deg")
    assert all(b < a for a, b in zip(means, means[1:], strict=False)), means


@pytest.mark.parametrize("powder", POWDERS)
def test_no_world_scoop_exceeds_the_cavity_plus_a_full_heap(lab: LabConfig, powder: str) -> None:
    # Geometry (docs/simulation.md, the bound): the grid's fullest stroke (θ 20°, D 17 mm), lumps included.
    material = LIBRARY.get(powder)
    bound_mg = physics.carry_bound_mm3(material) * material.density_mg_per_mm3
    pitch, depth = min(SWEEPS["pitch_deg"]), max(SWEEPS["depth_mm"])
    masses = [m for m, _, _ in scoops(lab, material, pitch, depth, CENTRE["length_mm"], n=10)]
    assert max(masses) <= bound_mg * (1.0 + 1e-9), (max(masses), bound_mg)


def _share_with_lumps(lab: LabConfig, powder: str) -> float:
    centre = scoops(lab, LIBRARY.get(powder), CENTRE["pitch_deg"], CENTRE["depth_mm"], CENTRE["length_mm"])
    return float(np.mean([lumps > 0 for _, _, lumps in centre]))


def test_cohesive_powders_take_clumps_and_free_flowing_ones_do_not(lab: LabConfig) -> None:
    # The lump rate 3·max(0, c − 0.45) of drivers/lab/materials.py: zero for free-flowing powders.
    worst_free = max(_share_with_lumps(lab, p) for p in FREE_FLOWING)
    for powder in COHESIVE:
        assert _share_with_lumps(lab, powder) > worst_free, powder
