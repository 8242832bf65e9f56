"""The bed's surface for issue 16's scoop planner, built from the lab file beside its devices.

On the simulated lab the world's bed becomes a height field the strokes carve (`PowderWorld.use_bed`)
and is seen through rendered depth (`drivers/sim/surface.py`). On a real cell it would be the D405's
aligned depth in the container frame (`drivers/surface.DepthCameraSurface`), but the lab file has no
registered camera pose over the container yet, so a real camera is refused with that reason.
"""

from __future__ import annotations

from powderbot.controller.lab.config import LabConfig
from powderbot.drivers.devices import Devices
from powderbot.drivers.errors import ConfigError
from powderbot.drivers.surface import BedSurface


def carve_sim_bed(devices: Devices) -> None:
    """Keep the simulated bed as a carved height field (Algorithm 2 on the planner's bed, to compare)."""
    if devices.sim is not None:
        devices.sim.world.use_bed()


def bed_surface(lab: LabConfig, devices: Devices) -> BedSurface:
    """The height-map source the planner plans on; raises ConfigError when the lab cannot give one."""
    if devices.sim is None or lab.devices.camera.driver != "sim":
        raise ConfigError(
            "the scoop planner needs the bed's height map: on a real cell that is the D405's depth in the "
            "container frame, and the lab file has no camera pose over the container yet (docs/scoopmodel.md)"
        )
    from powderbot.drivers.sim.surface import SimBedSurface

    world = devices.sim.world
    world.use_bed()
    return SimBedSurface(world, devices.clock)
