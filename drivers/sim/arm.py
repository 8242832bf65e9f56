"""Simulated FR3: executes Cartesian waypoint paths with FR3 kinematics, limits and timing."""

from __future__ import annotations

import asyncio
import math
from functools import partial

import numpy as np

from powderbot.drivers.clock import FastForwardLoop
from powderbot.drivers.errors import DeviceNotConnected
from powderbot.drivers.kinematics import DQ_MAX_RAD_S, READY_Q, Fr3Kinematics
from powderbot.drivers.lab.geometry import SafeZone
from powderbot.drivers.protocols import ArmState, Clock, DynamicsFactor, ToolPose, Waypoint
from powderbot.drivers.safety import PathViolation, check_path, zone_violation
from powderbot.drivers.sim.world import PowderWorld

# Cartesian speed of the TCP at a velocity factor of 1 (FR3 allows 3 m/s; the authors' paths are
# scaled by 0.25–0.4 of a far lower planner speed), and rotation speed at factor 1.
MAX_SPEED_M_S = 0.5
MAX_ROTATION_DEG_S = 90.0
SETTLE_OVERHEAD_S = 0.15  # acceleration, deceleration and the controller's motion start-up
REACH_CHECK_EVERY = 10


class SimArm:
    """An FR3 that refuses unsafe paths before moving and takes realistic robot time to move."""

    name = "sim arm"

    def __init__(self, world: PowderWorld, clock: Clock, safe_zone: SafeZone) -> None:
        self.world = world
        self.clock = clock
        self.safe_zone = safe_zone
        self.kinematics = Fr3Kinematics()
        self._connected = False
        self._q = READY_Q.copy()
        self.path_log: list[list[ToolPose]] = []

    async def connect(self) -> None:
        home = self.world.tcp
        q = self.kinematics.inverse(home, READY_Q)
        if q is None:
            raise ValueError(f"the lab's home pose {home} is out of the FR3's reach")
        self._q = q
        self._connected = True

    async def close(self) -> None:
        self._connected = False

    def _require(self) -> None:
        if not self._connected:
            raise DeviceNotConnected(self.name, "connect() first")

    async def state(self) -> ArmState:
        self._require()
        return ArmState(self.world.tcp, tuple(float(v) for v in self._q), False)

    async def move_path(
        self,
        waypoints: list[Waypoint],
        dynamics: DynamicsFactor,
        stiffness: tuple[float, ...] | None = None,
    ) -> ArmState:
        self._require()
        poses = [w.pose for w in waypoints]
        self.world.check_path(poses)
        motions_zone_check(poses, self.safe_zone, self.name)
        # Reach is solved on every REACH_CHECK_EVERY-th waypoint (and the last): dense paths such as
        # the 100-point scoop are a fraction of a millimetre apart, and check_path itself subdivides
        # any longer step, so this is as safe and keeps the event loop responsive.
        checked = [i for i in range(len(waypoints)) if i % REACH_CHECK_EVERY == 0 or i == len(waypoints) - 1]
        solved = await self._solve([waypoints[i] for i in checked])
        joints = _fill_joints(checked, solved, len(waypoints))
        durations = _segment_durations(self.world.tcp, waypoints, dynamics.velocity)
        durations = _joint_limited(durations, checked, solved, self._q, dynamics.velocity)
        done = 0
        try:
            for pose_index, duration in enumerate(durations):
                await self.clock.sleep(duration)
                done = pose_index + 1
        finally:
            # A cancelled motion stops where it got to, with the consequences of the part it ran.
            if done:
                self.world.on_path(poses[:done], dynamics.velocity, self.clock.now())
                self._q = joints[done - 1]
                self.path_log.append(poses[:done])
        return await self.state()

    async def _solve(self, waypoints: list[Waypoint]) -> list[np.ndarray]:
        """Reach and joint limits of `waypoints` from the current joints (raises PathViolation).

        On simulated time the loop must stay single-threaded (a thread's work would take no robot
        time); on a real-time loop (the daemon) the IK runs in a worker so the API stays responsive.
        """
        solve = partial(check_path, waypoints, self.safe_zone, self.kinematics, self._q, device=self.name)
        if isinstance(asyncio.get_running_loop(), FastForwardLoop):
            return solve()
        return await asyncio.to_thread(solve)

    async def shake(self, amplitude_m: float, dynamics: DynamicsFactor, cycles: int = 1) -> ArmState:
        self._require()
        tcp = self.world.tcp
        yaw = math.radians(tcp.yaw_deg)
        dx, dy = amplitude_m * math.cos(yaw), amplitude_m * math.sin(yaw)
        out = tcp.with_position(tcp.x_m + dx, tcp.y_m + dy, tcp.z_m)
        await self._solve([Waypoint(out), Waypoint(tcp)])
        speed = MAX_SPEED_M_S * dynamics.velocity
        await self.clock.sleep(cycles * (2 * amplitude_m / speed + 2 * SETTLE_OVERHEAD_S))
        for _ in range(cycles):
            self.world.on_shake(amplitude_m, dynamics.velocity, self.clock.now())
        return await self.state()

    async def stop(self) -> None:
        """Nothing to do: cancelling `move_path` already stops the arm where it got to."""

    async def recover(self) -> None:
        """Nothing to recover: the simulated arm never faults on its own."""


def _segment_durations(start: ToolPose, waypoints: list[Waypoint], velocity: float) -> list[float]:
    """Robot time to reach each waypoint from the previous one at the path's dynamics."""
    durations = []
    previous = start
    for i, waypoint in enumerate(waypoints):
        pose = waypoint.pose
        distance = math.dist(previous.position(), pose.position())
        rotation = max(
            abs(pose.roll_deg - previous.roll_deg),
            abs(pose.pitch_deg - previous.pitch_deg),
            abs(pose.yaw_deg - previous.yaw_deg),
        )
        scale = velocity * max(waypoint.speed_scale, 0.05)
        t = max(distance / (MAX_SPEED_M_S * scale), rotation / (MAX_ROTATION_DEG_S * scale))
        if i == 0 or i == len(waypoints) - 1:
            t += SETTLE_OVERHEAD_S / 2
        durations.append(t)
        previous = pose
    return durations


def _joint_limited(
    durations: list[float], checked: list[int], solved: list[np.ndarray], q0: np.ndarray, velocity: float
) -> list[float]:
    """Stretch each run of segments between solved waypoints so no joint exceeds DQ_MAX × velocity.

    The velocity factor scales the FR3's joint speed limits as franky's relative dynamics do, so a
    fast Cartesian profile that would need a joint to turn faster than allowed takes longer instead.
    """
    out = list(durations)
    limit = DQ_MAX_RAD_S * max(min(velocity, 1.0), 1e-3)
    previous_q, start = q0, 0
    for index, q in zip(checked, solved, strict=True):
        run = range(start, index + 1)
        needed = float(np.max(np.abs(q - previous_q) / limit))
        planned = sum(out[i] for i in run)
        if needed > planned > 0.0:
            for i in run:
                out[i] *= needed / planned
        elif needed > planned:
            out[index] = needed
        previous_q, start = q, index + 1
    return out


def joint_speeds_rad_s(
    durations: list[float], checked: list[int], solved: list[np.ndarray], q0: np.ndarray
) -> np.ndarray:
    """Peak mean speed of each joint over the runs between solved waypoints (tests read it)."""
    peak = np.zeros(len(q0))
    previous_q, start = q0, 0
    for index, q in zip(checked, solved, strict=True):
        planned = sum(durations[start : index + 1])
        if planned > 0.0:
            peak = np.maximum(peak, np.abs(q - previous_q) / planned)
        previous_q, start = q, index + 1
    return peak


def motions_zone_check(poses: list[ToolPose], zone: SafeZone, device: str) -> None:
    """Every waypoint inside the safe-zone box, before any reach computation."""
    for i, pose in enumerate(poses):
        reason = zone_violation(pose, zone)
        if reason is not None:
            raise PathViolation(device, i, pose, reason)


def _fill_joints(checked: list[int], solved: list[np.ndarray], n: int) -> list[np.ndarray]:
    """Joint vectors for every waypoint: each unchecked one takes the next checked solution."""
    out: list[np.ndarray] = []
    k = 0
    for i in range(n):
        while checked[k] < i:
            k += 1
        out.append(solved[k])
    return out
