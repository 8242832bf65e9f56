"""Where the scoop planner's height map comes from (issue 16): a depth camera's frames through the
container-frame conversion, and the simulated lab's carved bed seen the same way."""

from __future__ import annotations

import numpy as np
import pytest

from powderbot.drivers.errors import DeviceFault
from powderbot.drivers.lab.heightgrid import CameraPose, ContainerGrid, PinholeIntrinsics
from powderbot.drivers.protocols import Frame
from powderbot.drivers.sim.bed import Bed, render_depth_mm
from powderbot.drivers.surface import BedSurface, DepthCameraSurface
from powderbot.drivers.testing import FakeCamera

GRID = ContainerGrid()
K = PinholeIntrinsics(240, 240, 300.0, 300.0, 119.5, 119.5)
POSE = CameraPose.looking_down(140.0)


def _depth_camera(depth_mm: np.ndarray | None) -> FakeCamera:
    """A camera whose every frame carries this depth image (None: a camera without depth)."""
    frame = Frame(1, 0.0, np.zeros((K.height_px, K.width_px, 3), np.uint8), depth_mm=depth_mm)
    return FakeCamera(frames=[frame], name="test depth camera")


async def test_a_depth_frame_becomes_the_beds_height_map_crater_included() -> None:
    bed = Bed.flat(GRID, 17.0)
    bed.crater(-6.0, 4.0, 6.0, 5.0, 35.0)
    surface = DepthCameraSurface(_depth_camera(render_depth_mm(bed, K, POSE)), K, POSE, GRID)
    assert isinstance(surface, BedSurface)
    hm = await surface.height_map()
    seen = hm.valid
    assert seen.sum() > 0.8 * GRID.inside_mask().sum()
    assert np.abs(hm.height_mm[seen] - bed.height_mm[seen]).mean() < 0.2
    iy, ix = (int(round(float(v))) for v in GRID.index_of(-6.0, 4.0))
    assert hm.height_mm[iy, ix] < 17.0 - 2.0  # the crater's floor, not the level bed


async def test_a_frame_without_depth_is_a_device_fault_naming_the_camera() -> None:
    surface = DepthCameraSurface(_depth_camera(None), K, POSE, GRID)
    with pytest.raises(DeviceFault, match="test depth camera.*no depth"):
        await surface.height_map()
