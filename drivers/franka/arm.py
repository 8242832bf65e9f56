"""Franka FR3 over franky: Cartesian waypoint paths of the spatula TCP, checked before they move.

franky's calls block (and a real robot needs them off the event loop), so every one of them runs on
ONE dedicated worker thread. A motion is started asynchronously and then joined in short slices, so
`stop()` can reach the robot between slices instead of queueing behind a long join.

Frames: franky reports and commands O_T_EE, the end-effector frame configured on the robot
(F_T_EE, read at connect). The driver converts to and from the spatula TCP of `Fr3Kinematics`
(flange → TCP from the settings), so `ToolPose`s mean the same here as in the simulated arm.
"""

from __future__ import annotations

import asyncio
import gc
import math
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any, TypeVar

import numpy as np
import structlog

from powderbot.drivers.errors import (
    DeviceError,
    DeviceFault,
    DeviceNotConnected,
    DeviceTimeout,
    SafetyViolation,
)
from powderbot.drivers.kinematics import Fr3Kinematics, matrix_to_pose, pose_to_matrix, tool_transform
from powderbot.drivers.lab.geometry import SafeZone
from powderbot.drivers.protocols import ArmState, DynamicsFactor, ToolPose, Waypoint
from powderbot.drivers.safety import check_path
from powderbot.drivers.settings import FrankyArmSettings

log = structlog.get_logger(__name__)

T = TypeVar("T")

JOIN_SLICE_S = 0.05
STANDSTILL_RAD_S = 0.2  # franky-sim reports up to ~0.1 rad/s at rest
DEFAULT_STIFFNESS = (3000.0, 3000.0, 3000.0, 300.0, 300.0, 300.0)  # libfranka's default K_x


def _franky() -> Any:
    """Imported lazily: franky is the optional `franka` extra."""
    import franky

    return franky


class FrankaArm:
    """The `Arm` protocol on a Franka FR3 (or franky-sim) through franky."""

    def __init__(
        self,
        settings: FrankyArmSettings,
        safe_zone: SafeZone,
        name: str = "fr3",
        kinematics: Fr3Kinematics | None = None,
    ) -> None:
        self.name = name
        self.settings = settings
        self.safe_zone = safe_zone
        self.kinematics = kinematics or Fr3Kinematics(
            tcp=tool_transform(settings.tcp_offset_m, settings.tcp_flange_yaw_deg)
        )
        self._executor: ThreadPoolExecutor | None = None
        self._robot: Any = None
        self._ee_to_tcp = np.eye(4)  # inv(F_T_EE) · F_T_TCP, set at connect
        self._label = f"{name} at {settings.hostname}"

    # -- plumbing ------------------------------------------------------------------------------

    async def _call(self, fn: Callable[[], T], what: str, timeout_s: float | None = None) -> T:
        """Run a blocking franky call on the worker thread; franky errors become typed ones."""
        if self._executor is None:
            raise DeviceNotConnected(self._label, f"{what}: not connected")
        future = asyncio.get_running_loop().run_in_executor(self._executor, fn)
        try:
            if timeout_s is None:
                return await future
            return await asyncio.wait_for(future, timeout_s)
        except TimeoutError:
            raise DeviceTimeout(self._label, f"{what}: no answer within {timeout_s} s") from None
        except DeviceError:
            raise
        except Exception as exc:  # franky raises franky.Exception subclasses and plain RuntimeErrors
            raise self._translate(exc, what) from exc

    def _translate(self, exc: Exception, what: str) -> DeviceError:
        franky = _franky()
        if isinstance(exc, franky.NetworkException):
            return DeviceTimeout(self._label, f"{what}: network: {exc}")
        return DeviceFault(self._label, f"{what}: {type(exc).__name__}: {exc}")

    def _robot_or_raise(self) -> Any:
        if self._robot is None:
            raise DeviceNotConnected(self._label, "not connected")
        return self._robot

    # -- lifecycle -----------------------------------------------------------------------------

    async def connect(self) -> None:
        franky = _franky()
        log.warning(
            "franka_driver_untested_on_hardware",
            device=self.name,
            hostname=self.settings.hostname,
            detail="FrankaArm was only tested against franky-sim; check TCP offset, safe zone and "
            "stiffness on the real FR3 at low speed first",
        )
        if self._executor is None:
            self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"franky-{self.name}")
        mode = (
            franky.ControllerMode.CartesianImpedance
            if self.settings.controller_mode == "cartesian_impedance"
            else franky.ControllerMode.JointImpedance
        )
        realtime = franky.RealtimeConfig.Enforce if self.settings.realtime else franky.RealtimeConfig.Ignore

        def open_robot() -> tuple[Any, np.ndarray]:
            robot = franky.Robot(self.settings.hostname, realtime_config=realtime, controller_mode=mode)
            f_t_ee = np.array(robot.state.F_T_EE.matrix, dtype=float)
            return robot, f_t_ee

        try:
            robot, f_t_ee = await self._call(open_robot, "connect", self.settings.connect_timeout_s)
        except DeviceError:
            await self.close()
            raise
        self._robot = robot
        self._ee_to_tcp = np.linalg.inv(f_t_ee) @ self.kinematics.tcp
        log.info("arm_connected", device=self.name, hostname=self.settings.hostname)

    async def close(self) -> None:
        if self._executor is None:
            return
        if self._robot is not None:
            try:
                await self._call(self._robot.stop, "stop on close", self.settings.connect_timeout_s)
            except DeviceError as exc:
                log.warning("arm_stop_on_close_failed", device=self.name, error=str(exc))
        self._robot = None
        self._executor.shutdown(wait=False)
        self._executor = None
        # franky gives the FCI connection back only when its Robot is freed, and a failed call's
        # traceback (frame -> closure -> robot) is a reference cycle: collect it now, or the next
        # connect (the daemon builds the arm afresh per job) times out while the old Robot lives.
        gc.collect()

    # -- state ---------------------------------------------------------------------------------

    def _tcp_from_ee(self, o_t_ee: np.ndarray) -> np.ndarray:
        out: np.ndarray = o_t_ee @ self._ee_to_tcp
        return out

    def _ee_from_tcp(self, o_t_tcp: np.ndarray) -> np.ndarray:
        out: np.ndarray = o_t_tcp @ np.linalg.inv(self._ee_to_tcp)
        return out

    async def state(self) -> ArmState:
        robot = self._robot_or_raise()

        def read() -> tuple[np.ndarray, tuple[float, ...], bool]:
            ee = np.array(robot.current_cartesian_state.pose.end_effector_pose.matrix, dtype=float)
            q = tuple(float(v) for v in robot.current_joint_state.position)
            return ee, q, bool(robot.has_errors)

        ee, q, errors = await self._call(read, "read state", self.settings.connect_timeout_s)
        return ArmState(pose=matrix_to_pose(self._tcp_from_ee(ee)), joint_positions_rad=q, has_errors=errors)

    # -- motion --------------------------------------------------------------------------------

    async def move_path(
        self,
        waypoints: list[Waypoint],
        dynamics: DynamicsFactor,
        stiffness: tuple[float, ...] | None = None,
    ) -> ArmState:
        """Check the whole path (safe zone, reach, joint limits), then run it to its end."""
        if stiffness is not None and len(stiffness) != 6:
            raise ValueError(f"stiffness needs 6 values (x, y, z, roll, pitch, yaw), got {len(stiffness)}")
        start = await self.state()
        check_path(waypoints, self.safe_zone, self.kinematics, start.joint_positions_rad, device=self._label)
        return await self._run_path(waypoints, dynamics, stiffness)

    async def _run_path(
        self, waypoints: list[Waypoint], dynamics: DynamicsFactor, stiffness: tuple[float, ...] | None
    ) -> ArmState:
        franky = _franky()
        robot = self._robot_or_raise()
        targets = [self._ee_from_tcp(pose_to_matrix(w.pose)) for w in waypoints]

        def start_motion() -> None:
            if stiffness is not None:
                robot.set_cartesian_impedance(list(stiffness))
            motion = franky.CartesianWaypointMotion(
                [
                    franky.CartesianWaypoint(
                        franky.Affine(target),
                        franky.ReferenceType.Absolute,
                        franky.RelativeDynamicsFactor(w.speed_scale, w.speed_scale, w.speed_scale),
                    )
                    for w, target in zip(waypoints, targets, strict=True)
                ],
                relative_dynamics_factor=franky.RelativeDynamicsFactor(
                    dynamics.velocity, dynamics.acceleration, dynamics.jerk
                ),
            )
            robot.move(motion, asynchronous=True)

        log.info("arm_path_start", device=self.name, waypoints=len(waypoints), stiffness=stiffness)
        try:
            await self._run_motion(robot, start_motion, "start path")
        finally:
            if stiffness is not None:
                await self._restore_stiffness(robot)
        end = await self.state()
        self._check_arrival(end.pose, waypoints[-1].pose)
        return end

    async def _run_motion(self, robot: Any, start_motion: Callable[[], None], what: str) -> None:
        """Start a motion on the worker thread and join it; if this ends early, stop the robot first.

        Cancelling the awaiting task (abort, fault, watchdog) or any error while the motion may be
        running must not leave the arm moving: the stop is queued on the worker thread (behind a
        `start_motion` or join slice still running there, so it lands after the motion started),
        shielded from a second cancellation, and the original exception is re-raised.
        """
        try:
            await self._call(start_motion, what, self.settings.connect_timeout_s)
            await self._join(robot)
        except BaseException as exc:
            await self._stop_after(robot, type(exc).__name__)
            raise

    async def _stop_after(self, robot: Any, cause: str) -> None:
        def stop_and_join() -> None:
            robot.stop()
            try:  # collect the stopped motion's error ("preempted") so the next motion does not get it
                robot.join_motion(self.settings.connect_timeout_s)
            except Exception as err:
                log.debug("arm_stopped_motion_error", device=self.name, error=str(err))

        stop = asyncio.ensure_future(
            self._call(stop_and_join, "stop after interrupted motion", 2 * self.settings.connect_timeout_s)
        )
        stop.add_done_callback(lambda f: f.cancelled() or f.exception())  # retrieved even if we stop waiting
        try:
            await asyncio.shield(stop)
        except DeviceError as err:
            log.warning("arm_stop_after_motion_failed", device=self.name, error=str(err), cause=cause)
        else:
            log.info("arm_stopped_after_motion", device=self.name, cause=cause)

    async def _join(self, robot: Any) -> None:
        """Join the running motion in slices until done or `motion_timeout_s`, then stop it."""
        deadline = time.monotonic() + self.settings.motion_timeout_s
        while True:
            done = await self._call(lambda: robot.join_motion(JOIN_SLICE_S), "motion", None)
            if done:
                return
            if time.monotonic() > deadline:
                await self._call(robot.stop, "stop after timeout", self.settings.connect_timeout_s)
                raise DeviceTimeout(self._label, f"motion did not finish within {self.settings.motion_timeout_s} s")

    async def _restore_stiffness(self, robot: Any) -> None:
        try:
            await self._call(
                lambda: robot.set_cartesian_impedance(list(DEFAULT_STIFFNESS)),
                "restore stiffness",
                self.settings.connect_timeout_s,
            )
        except DeviceError as exc:
            log.warning("arm_restore_stiffness_failed", device=self.name, error=str(exc))

    def _check_arrival(self, got: ToolPose, wanted: ToolPose) -> None:
        """A finished motion must end at its target; franky-sim, for one, silently stops elsewhere."""
        miss = math.dist(got.position(), wanted.position())
        if miss > self.settings.arrival_tolerance_m:
            raise DeviceFault(
                self._label,
                f"motion ended {miss * 1e3:.1f} mm from its last waypoint "
                f"(at {got.position()}, target {wanted.position()})",
            )

    async def shake(self, amplitude_m: float, dynamics: DynamicsFactor, cycles: int = 1) -> ArmState:
        """Back and forth along the TCP's x axis (the spatula's length), ending where it started."""
        if amplitude_m <= 0 or cycles < 1:
            raise ValueError(f"shake needs amplitude_m > 0 and cycles >= 1, got {amplitude_m}, {cycles}")
        start = (await self.state()).pose
        t = pose_to_matrix(start)
        axis = t[:3, 0] * amplitude_m
        p0 = np.array(start.position())
        path = []
        for _ in range(cycles):
            for sign in (1.0, -1.0):
                x, y, z = (p0 + sign * axis).tolist()
                path.append(Waypoint(start.with_position(x, y, z)))
        path.append(Waypoint(start))
        return await self.move_path(path, dynamics)

    async def stop(self) -> None:
        robot = self._robot_or_raise()
        await self._call(robot.stop, "stop", self.settings.connect_timeout_s)
        log.info("arm_stopped", device=self.name)

    async def recover(self) -> None:
        """Clear the robot's errors, then wait until it stands still so the next motion can plan."""
        robot = self._robot_or_raise()
        await self._call(robot.recover_from_errors, "recover from errors", self.settings.connect_timeout_s)
        deadline = time.monotonic() + self.settings.motion_timeout_s
        while True:
            speed = await self._call(
                lambda: float(np.max(np.abs(robot.current_joint_state.velocity))),
                "read joint velocity",
                self.settings.connect_timeout_s,
            )
            if speed < STANDSTILL_RAD_S:
                break
            if time.monotonic() > deadline:
                raise DeviceTimeout(self._label, f"still moving ({speed:.2f} rad/s) after recovery")
            await asyncio.sleep(JOIN_SLICE_S)
        log.info("arm_recovered", device=self.name)

    async def move_joints(self, q_rad: Sequence[float], dynamics: DynamicsFactor) -> ArmState:
        """Joint-space move (e.g. back to a known configuration after a fault); joint limits only.

        Not part of the `Arm` protocol: the straight Cartesian path is not checked against the
        safe zone here, so use it only for retreats the operator has cleared.
        """
        franky = _franky()
        robot = self._robot_or_raise()
        q = [float(v) for v in q_rad]
        if len(q) != 7 or not self.kinematics.within_limits(q):
            raise SafetyViolation(self._label, f"joint target {q} outside the joint limits")

        def start_motion() -> None:
            rdf = franky.RelativeDynamicsFactor(dynamics.velocity, dynamics.acceleration, dynamics.jerk)
            robot.move(franky.JointMotion(np.array(q), relative_dynamics_factor=rdf), asynchronous=True)

        await self._run_motion(robot, start_motion, "start joint motion")
        return await self.state()
