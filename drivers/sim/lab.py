"""Assemble the simulated lab from a lab file: one world, four devices, one clock."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from powderbot.drivers.clock import LoopClock
from powderbot.drivers.lab.geometry import LabLayout
from powderbot.drivers.lab.materials import Material
from powderbot.drivers.protocols import Clock
from powderbot.drivers.settings import SimCameraSettings, SimScaleSettings
from powderbot.drivers.sim import physics
from powderbot.drivers.sim.arm import SimArm
from powderbot.drivers.sim.camera import SimCamera
from powderbot.drivers.sim.gripper import SimGripper
from powderbot.drivers.sim.scale import SimScale
from powderbot.drivers.sim.world import PowderWorld, full_container_mass_g


@dataclass
class SimLab:
    world: PowderWorld
    clock: Clock
    arm: SimArm
    gripper: SimGripper
    scale: SimScale
    camera: SimCamera


def build_sim_lab(
    lab: LabLayout,
    material: Material,
    *,
    seed: int | None = None,
    clock: Clock | None = None,
    lux: float | None = None,
    fill_height_mm: float | None = None,
    container_mass_g: float | None = None,
    physics_params: physics.DispenseParams = physics.DEFAULT_DISPENSE_PARAMS,
) -> SimLab:
    """The simulated lab for one source container of `material`; devices not yet connected.

    The default clock is the event loop's: run it on a `FastForwardLoop` for simulated time.
    """
    world = PowderWorld(
        lab,
        material,
        lab.sim.seed if seed is None else seed,
        fill_height_mm=fill_height_mm,
        container_mass_g=container_mass_g,
        physics_params=physics_params,
    )
    clock = clock or LoopClock()
    scale_settings = (
        lab.devices.scale if isinstance(lab.devices.scale, SimScaleSettings) else SimScaleSettings()
    )
    camera_settings = (
        lab.devices.camera if isinstance(lab.devices.camera, SimCameraSettings) else SimCameraSettings()
    )
    if lux is not None:
        camera_settings = camera_settings.model_copy(update={"lux": lux})
    return SimLab(
        world=world,
        clock=clock,
        arm=SimArm(world, clock, lab.safe_zone),
        gripper=SimGripper(world, clock),
        scale=SimScale(world, clock, scale_settings),
        camera=SimCamera(world, clock, lab.camera, camera_settings),
    )


class SimStock:
    """The simulated lab's state that outlives a job: each material's container, and the seed stream.

    A daemon (or any run of several jobs) keeps one: every job gets a fresh world and vial, but the
    container starts where the last job of that material left it, and each job draws the next seed
    so that identical jobs no longer end identically. Refilling is the operator's.
    """

    def __init__(self, lab: LabLayout, *, seed: int | None = None, jobs_seeded: int = 0) -> None:
        self.lab = lab
        self.base_seed = lab.sim.seed if seed is None else seed
        self.jobs_seeded = jobs_seeded  # seeds drawn so far (a restarted daemon passes its job count)
        self.containers_mg: dict[str, float] = {}

    def next_seed(self) -> int:
        """The next job's seed: the `jobs_seeded`-th child of the lab's seed, as a 32-bit integer."""
        sequence = np.random.SeedSequence(self.base_seed, spawn_key=(self.jobs_seeded,))
        self.jobs_seeded += 1
        return int(sequence.generate_state(1)[0])

    def container_mass_g(self, material: Material) -> float:
        """What the container of `material` holds now (full until a job has used it)."""
        if material.name not in self.containers_mg:
            return full_container_mass_g(self.lab, material)
        return self.containers_mg[material.name] / 1000.0

    def keep(self, world: PowderWorld) -> None:
        """After a job: its container's mass is the stock's (what was taken out stays out)."""
        self.containers_mg[world.material.name] = world.container_mass_mg

    def refill(self, material: Material, mass_g: float | None = None) -> float:
        """The operator fills the container (to the lab's fill, or to `mass_g`); returns grams now held."""
        grams = full_container_mass_g(self.lab, material) if mass_g is None else mass_g
        if grams <= 0.0:
            raise ValueError(f"a refill must leave powder in the container, got {grams} g")
        self.containers_mg[material.name] = grams * 1000.0
        return grams

    def snapshot(self) -> dict[str, float]:
        """Grams in each container a job has used, by material."""
        return {name: mg / 1000.0 for name, mg in sorted(self.containers_mg.items())}
