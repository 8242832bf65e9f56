"""FrankaArm against franky-sim (MuJoCo, libfranka protocol on 127.0.0.1)."""

from __future__ import annotations

import asyncio
import math
from collections.abc import AsyncIterator, Iterator

import pytest
from franky_sim import SimulationServer
from franky_sim.mujoco_simulator import MujocoSimulator

from powderbot.drivers.errors import DeviceFault, SafetyViolation
from powderbot.drivers.franka import arm as franka_module
from powderbot.drivers.franka.arm import FrankaArm
from powderbot.drivers.lab.geometry import SafeZone
from powderbot.drivers.protocols import Arm, DynamicsFactor, ToolPose, Waypoint
from powderbot.drivers.settings import FrankyArmSettings

ZONE = SafeZone(x_min_m=0.2, x_max_m=0.8, y_min_m=-0.4, y_max_m=0.4, z_min_m=0.05, z_max_m=0.8)
FAST = DynamicsFactor(0.6, 0.4, 0.4)
ABOVE = ToolPose(0.5, 0.0, 0.35)
START_Q = (0.0, 0.0, 0.0, -1.57, 0.0, 1.57, 0.785)  # where franky-sim starts


@pytest.fixture(scope="module")
def sim_hostname() -> Iterator[str]:
    with MujocoSimulator() as sim:
        robot = sim.add_robot()
        with SimulationServer(sim) as server:
            server.run_async()
            yield robot.hostname


@pytest.fixture
async def arm(sim_hostname: str) -> AsyncIterator[FrankaArm]:
    # franky-sim steps MuJoCo on the wall clock: on a busy machine a motion takes longer, so the
    # driver's motion timeout is only a hang guard here, far above any loaded machine's motion time.
    settings = FrankyArmSettings(driver="franky", hostname=sim_hostname, realtime=False, motion_timeout_s=300)
    arm = FrankaArm(settings, ZONE)
    await arm.connect()
    try:
        await arm.recover()
        await arm.move_joints(START_Q, FAST)
        await arm.move_path([Waypoint(ABOVE)], FAST)
        yield arm
    finally:
        await arm.close()


def assert_near(got: ToolPose, want: ToolPose, tol_m: float = 0.002, tol_deg: float = 1.0) -> None:
    assert math.dist(got.position(), want.position()) < tol_m, (got, want)
    for a, b in ((got.roll_deg, want.roll_deg), (got.pitch_deg, want.pitch_deg), (got.yaw_deg, want.yaw_deg)):
        assert abs((a - b + 180) % 360 - 180) < tol_deg, (got, want)


async def test_franka_arm_satisfies_the_arm_protocol(arm: FrankaArm) -> None:
    assert isinstance(arm, Arm)
    state = await arm.state()
    assert len(state.joint_positions_rad) == 7
    assert_near(state.pose, ABOVE)


async def test_scoop_like_path_ends_at_its_last_waypoint(arm: FrankaArm) -> None:
    tilted = ToolPose(0.5, 0.0, 0.30, pitch_deg=40.0)
    path = [
        Waypoint(tilted),
        Waypoint(tilted.with_position(0.525, 0.0, 0.29)),
        Waypoint(tilted.with_position(0.525, 0.0, 0.33), speed_scale=0.5),
    ]
    end = await arm.move_path(path, FAST, stiffness=(600, 600, 600, 40, 40, 40))
    assert_near(end.pose, path[-1].pose)
    assert_near((await arm.state()).pose, path[-1].pose)


async def test_transfer_reads_the_pose_back(arm: FrankaArm) -> None:
    path = [Waypoint(ToolPose(0.45, 0.2, 0.4, yaw_deg=20.0)), Waypoint(ToolPose(0.55, -0.15, 0.4))]
    await arm.move_path(path, FAST)
    assert_near((await arm.state()).pose, path[-1].pose)


async def test_shake_returns_to_its_start(arm: FrankaArm) -> None:
    end = await arm.shake(0.01, FAST, cycles=2)
    assert_near(end.pose, ABOVE)


async def test_path_outside_the_safe_zone_is_refused_before_moving(arm: FrankaArm) -> None:
    before = (await arm.state()).pose
    with pytest.raises(SafetyViolation, match="waypoint 1 .*z_min_m"):
        await arm.move_path([Waypoint(ABOVE), Waypoint(ABOVE.with_position(0.5, 0.0, 0.01))], FAST)
    assert_near((await arm.state()).pose, before, tol_m=1e-4)


async def test_unreachable_target_past_the_check_faults_and_recovers(
    arm: FrankaArm, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(franka_module, "check_path", lambda *args, **kwargs: [])
    with pytest.raises(DeviceFault, match="fr3 at 127.0.0.1: motion ended .* from its last waypoint"):
        await arm.move_path([Waypoint(ToolPose(1.2, 0.0, 0.35))], FAST)
    monkeypatch.undo()
    await arm.recover()  # franky-sim lets the arm fall; recover waits until it rests
    assert not (await arm.state()).has_errors
    await arm.move_joints(START_Q, FAST)
    await arm.move_path([Waypoint(ABOVE)], FAST)
    assert_near((await arm.state()).pose, ABOVE)


async def test_stop_mid_motion_fails_the_awaiting_path(arm: FrankaArm) -> None:
    slow = DynamicsFactor(0.1, 0.1, 0.1)
    motion = asyncio.create_task(arm.move_path([Waypoint(ToolPose(0.5, 0.25, 0.35))], slow))
    await asyncio.sleep(0.2)  # let the motion get under way; the stop is what is under test
    await arm.stop()
    with pytest.raises(DeviceFault, match="fr3 at 127.0.0.1"):
        await motion
    await arm.recover()
    await arm.move_path([Waypoint(ABOVE)], FAST)
    assert_near((await arm.state()).pose, ABOVE)


async def test_cancelled_motion_stops_the_arm(arm: FrankaArm) -> None:
    slow = DynamicsFactor(0.1, 0.1, 0.1)
    motion = asyncio.create_task(arm.move_path([Waypoint(ToolPose(0.5, 0.25, 0.35))], slow))
    await asyncio.sleep(0.3)  # under way: an abort, fault or watchdog cancels the awaiting task here
    motion.cancel()
    with pytest.raises(asyncio.CancelledError):
        await motion
    stopped_at = (await arm.state()).pose
    assert 0.0 < stopped_at.y_m < 0.2, stopped_at  # it had moved, and not to the end
    await asyncio.sleep(0.5)
    assert_near((await arm.state()).pose, stopped_at, tol_m=0.003)
    await arm.recover()
    await arm.move_path([Waypoint(ABOVE)], FAST)
    assert_near((await arm.state()).pose, ABOVE)
