"""The powder bed's surface as a height map, whichever device sees it (issue 16's scoop planner).

A `BedSurface` answers one question: what does the bed in the container at the scoop station look
like now, as heights on the container's grid (`drivers/lab/heightgrid.py`). On the real cell that
is the D405's aligned depth deprojected into the container frame (`DepthCameraSurface`, over any
`Camera` whose frames carry depth); the simulated lab renders depth from its carved bed
(`drivers/sim/surface.py`). Both end in `realsense.heightmap.height_map_from_depth`.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from powderbot.drivers.errors import DeviceFault
from powderbot.drivers.lab.heightgrid import CameraPose, ContainerGrid, PinholeIntrinsics
from powderbot.drivers.protocols import Camera
from powderbot.drivers.realsense.heightmap import HeightMap, height_map_from_depth

__all__ = ["BedSurface", "DepthCameraSurface", "HeightMap"]


@runtime_checkable
class BedSurface(Protocol):
    name: str

    async def height_map(self, timeout_s: float = 2.0) -> HeightMap:
        """The bed now; raise a DeviceFault (or DeviceTimeout) when no usable depth comes."""
        ...


class DepthCameraSurface:
    """Height maps from a depth camera registered over the container (intrinsics, pose in the container frame)."""

    def __init__(
        self,
        camera: Camera,
        intrinsics: PinholeIntrinsics,
        pose: CameraPose,
        grid: ContainerGrid,
        depth_scale_mm: float = 1.0,
    ) -> None:
        self.camera = camera
        self.intrinsics = intrinsics
        self.pose = pose
        self.grid = grid
        self.depth_scale_mm = depth_scale_mm  # mm per z16 unit, for frames that carry raw `depth`
        self.name = f"{camera.name} (depth → height map)"

    async def height_map(self, timeout_s: float = 2.0) -> HeightMap:
        frame = await self.camera.frame(timeout_s)
        if frame.depth_mm is not None:
            depth = np.asarray(frame.depth_mm, dtype=float)
        elif frame.depth is not None:
            depth = np.asarray(frame.depth, dtype=float) * self.depth_scale_mm
        else:
            raise DeviceFault(self.camera.name, f"frame {frame.index} carries no depth: cannot see the bed's surface")
        hm = height_map_from_depth(depth, self.intrinsics, self.pose, self.grid)
        if not hm.valid.any():
            raise DeviceFault(self.camera.name, f"frame {frame.index}: no depth return inside the container")
        return hm
