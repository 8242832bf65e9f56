"""powderbot.drivers.testing: the shipped fake devices are the protocols' devices and do what they say."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from powderbot.drivers.clock import LoopClock
from powderbot.drivers.errors import DeviceFault
from powderbot.drivers.protocols import Arm, Camera, DynamicsFactor, Frame, Gripper, Scale, ToolPose, Waypoint
from powderbot.drivers.testing import FakeBench, FakeCamera, FakeGripper, FakeScale

pytestmark = pytest.mark.simtime

HOME = ToolPose(0.4, 0.0, 0.3)
SLOW = DynamicsFactor(0.1, 0.1, 0.1)


def _path(*xs: float) -> list[Waypoint]:
    return [Waypoint(HOME.with_position(x, 0.0, 0.2)) for x in xs]


def test_the_fakes_are_the_protocols_devices() -> None:
    bench = FakeBench(HOME)
    arm: Arm = bench
    gripper: Gripper = FakeGripper(bench)
    scale: Scale = FakeScale(bench)
    camera: Camera = FakeCamera(bench)
    for device, protocol in ((arm, Arm), (gripper, Gripper), (scale, Scale), (camera, Camera)):
        assert isinstance(device, protocol), device


async def test_a_bench_bundle_connects_and_closes_every_device_in_order() -> None:
    bench = FakeBench(HOME)
    devices = bench.devices(LoopClock())
    assert devices.arm is bench
    await devices.connect()
    await devices.close()
    assert [c[0] for c in bench.calls] == [
        *("arm.connect", "gripper.connect", "scale.connect", "camera.connect"),
        *("camera.close", "scale.close", "gripper.close", "arm.close"),
    ]


async def test_moves_end_at_the_paths_last_waypoint_and_take_robot_time() -> None:
    bench = FakeBench(HOME)
    loop = asyncio.get_running_loop()
    start = loop.time()
    state = await bench.move_path(_path(0.1, 0.2), SLOW)
    assert loop.time() - start == pytest.approx(0.5)
    assert state.pose == HOME.with_position(0.2, 0.0, 0.2) == (await bench.state()).pose
    assert bench.moves() == [state.pose]


async def test_only_a_stiff_stroke_loads_the_blade_and_shakes_pour_what_is_on_it() -> None:
    bench = FakeBench(HOME, pour_mg=[3.0, 4.0], scoop_mg=10.0)
    await bench.move_path(_path(0.1, 0.2, 0.3, 0.4), SLOW)  # no stiffness: a transfer, not a stroke
    await bench.shake(0.002, SLOW)
    assert bench.pan_mg == 0.0
    await bench.move_path(_path(0.1, 0.2, 0.3, 0.4), SLOW, stiffness=(1.0,) * 6)
    assert bench.spoon_mg == 10.0
    for _ in range(3):
        await bench.shake(0.002, SLOW)
    # 3, then 4, then the last (4) again but only the 3 left on the blade
    assert (bench.pan_mg, bench.spoon_mg, bench.shakes) == (10.0, 0.0, 4)


async def test_the_scale_reads_the_pan_less_its_tare_plus_the_scripted_offsets() -> None:
    bench = FakeBench(HOME)
    scale = FakeScale(bench)
    bench.pan_mg = 7.0
    assert (await scale.tare()).mass_mg == 0.0
    bench.pan_mg = 9.5
    bench.readings = [0.3]
    first, second = await scale.read_stable(), await scale.read_stable()
    assert first.mass_mg == pytest.approx(2.8) and first.stable
    assert second.mass_mg == pytest.approx(2.5)
    assert (await scale.read()).stable is False
    assert ("scale.tared",) in bench.calls


async def test_scripted_faults_are_raised_by_the_calls_they_name() -> None:
    bench = FakeBench(HOME)
    scale, gripper = FakeScale(bench), FakeGripper(bench)
    bench.scale_fault = DeviceFault("fake scale", "unplugged")
    bench.tare_fault = DeviceFault("fake scale", "overload")
    bench.open_fault = DeviceFault("fake gripper", "jammed")
    with pytest.raises(DeviceFault, match="unplugged"):
        await scale.read_stable()
    with pytest.raises(DeviceFault, match="overload"):
        await scale.zero()
    with pytest.raises(DeviceFault, match="jammed"):
        await gripper.open()


async def test_the_gripper_closes_on_nothing_for_the_scripted_misses() -> None:
    bench = FakeBench(HOME)
    gripper = FakeGripper(bench)
    bench.grip_misses = {2}
    assert [(await gripper.grip()).holding for _ in range(3)] == [True, False, True]
    assert (await gripper.activate()).activated


async def test_the_camera_serves_its_frames_then_the_last_again_and_none_without_frames() -> None:
    frames = [Frame(i, 0.0, np.full((2, 2, 3), i, np.uint8)) for i in range(2)]
    camera = FakeCamera(frames=frames)
    assert [(await camera.frame()).index for _ in range(3)] == [0, 1, 1]
    with pytest.raises(AssertionError, match="no frames"):
        await FakeCamera(FakeBench(HOME)).frame()
