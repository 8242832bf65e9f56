"""Assemble the simulated lab from a lab file: one world, four devices, one clock."""

from __future__ import annotations

from dataclasses import dataclass

from powderbot.drivers.clock import LoopClock
from powderbot.drivers.lab.geometry import LabLayout
from powderbot.drivers.lab.materials import Material
from powderbot.drivers.protocols import Clock
from powderbot.drivers.settings import SimCameraSettings, SimScaleSettings
from powderbot.drivers.sim.arm import SimArm
from powderbot.drivers.sim.camera import SimCamera
from powderbot.drivers.sim.gripper import SimGripper
from powderbot.drivers.sim.scale import SimScale
from powderbot.drivers.sim.world import PowderWorld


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
