"""The simulated lab's view of the bed: depth rendered from the world's carved bed, then the real
depth → height-map conversion (`drivers/realsense/heightmap.py`), so the planner sees the rim's
shadow, the masked wall band and the quantisation a depth camera gives, not the hidden field.

The sim camera's colour frames still show a level bed at the bed's mean height; this depth view
sees the carved field (`PowderWorld.use_bed`). Without a carved bed it renders the level bed.
"""

from __future__ import annotations

from powderbot.drivers.lab.heightgrid import CameraPose, ContainerGrid, PinholeIntrinsics
from powderbot.drivers.protocols import Clock
from powderbot.drivers.realsense.heightmap import HeightMap, height_map_from_depth
from powderbot.drivers.sim.bed import Bed, render_depth_mm
from powderbot.drivers.sim.world import PowderWorld

# A D405-like view straight down the container's axis: 0.4 mm per pixel on the bed at 10 cm.
DEPTH_INTRINSICS = PinholeIntrinsics(240, 240, 300.0, 300.0, 119.5, 119.5)
CAMERA_HEIGHT_MM = 140.0  # above the inside floor
CAPTURE_S = 1.0 / 30.0  # one depth frame of robot time


class SimBedSurface:
    name = "sim depth (bed)"

    def __init__(self, world: PowderWorld, clock: Clock) -> None:
        self.world = world
        self.clock = clock
        c = world.lab.container
        self.grid = ContainerGrid(c.inner_radius_mm, c.depth_mm)
        self.intrinsics = DEPTH_INTRINSICS
        self.pose = CameraPose.looking_down(CAMERA_HEIGHT_MM)

    async def height_map(self, timeout_s: float = 2.0) -> HeightMap:
        await self.clock.sleep(CAPTURE_S)
        bed = self.world.bed or Bed.flat(self.grid, self.world.surface_height_mm())
        depth = render_depth_mm(bed, self.intrinsics, self.pose)
        return height_map_from_depth(depth, self.intrinsics, self.pose, self.grid)
