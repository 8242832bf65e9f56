"""Fake devices for testing code that drives a cell, as `ophyd_async.testing` ships ophyd's.

A `FakeBench` is a cell of scripted devices that share one state: the bench itself is the arm (it
goes where it is sent and logs every move), and the gripper, balance and camera made on it read and
change that state. What each scoop puts on the blade and what each shake pours are set by the test,
so a test pins what the code under test decides (the order of device calls, outcomes, readings)
without the simulated physics. Every call is appended to `bench.calls` as a tuple whose first item
names it (`"move"`, `"shake"`, `"scale.tare"`, `"gripper.grip"` …).

    bench = FakeBench(home_pose, pour_mg=2.0)
    devices = bench.devices(LoopClock())
    await devices.connect()              # logs arm.connect, gripper.connect, scale.connect, camera.connect
    ...
    assert [c[0] for c in bench.calls if c[0] == "shake"]

The fakes wait as real devices would (a move 0.5 s, a tare 2 s, a stable reading 0.1 s) on the
running loop's clock, so a test on a simulated-time loop (`powderbot.drivers.clock.FastForwardLoop`)
costs no wall time. Nothing here is used by the controller itself.
"""

from __future__ import annotations

import asyncio
from collections.abc import Sequence
from typing import Any

from powderbot.drivers.devices import Devices
from powderbot.drivers.errors import DeviceFault
from powderbot.drivers.protocols import (
    ArmState,
    Clock,
    DynamicsFactor,
    Frame,
    GripperObject,
    GripperStatus,
    ScaleReading,
    ToolPose,
    Waypoint,
)

__all__ = ["FakeBench", "FakeCamera", "FakeGripper", "FakeScale"]


class FakeBench:
    """The cell's shared state and its arm (an `Arm`): a pan that gets what each shake pours from a blade
    that a stroke fills.

    A move sets the pose to the path's last waypoint; a path of more than three waypoints under a
    stiffness (a scooping stroke) loads `scoop_mg` on the blade. Each shake pours the next of `pour_mg`
    (a list: one per shake, then its last again), never more than is on the blade. Faults to raise
    and the grips that close on nothing are attributes a test sets before or during a run.
    """

    def __init__(self, home: ToolPose, pour_mg: float | list[float] = 5.0, scoop_mg: float = 1000.0) -> None:
        self.name = "fake arm"
        self.calls: list[tuple[Any, ...]] = []  # every device call in order, named by its first item
        self.pose = home
        self.pan_mg = 0.0  # what lies on the balance's pan
        self.offset_mg = 0.0  # the pan's mass at the last tare
        self.pour = pour_mg
        self.scoop_mg = scoop_mg
        self.spoon_mg = 0.0  # what is on the blade now
        self.shakes = 0
        self.readings: list[float] = []  # offsets added to the next stable readings, in order
        self.scale_fault: DeviceFault | None = None  # raised by every stable reading while set
        self.tare_fault: DeviceFault | None = None  # raised by every tare while set
        self.open_fault: DeviceFault | None = None  # raised by every gripper open while set
        self.grip_misses: set[int] = set()  # the n-th grips (1-based) that close on nothing
        self.grips = 0

    def devices(self, clock: Clock) -> Devices:
        """The bench as a lab's device bundle: itself as the arm, and a gripper, balance and camera on it."""
        return Devices(self, FakeGripper(self), FakeScale(self), FakeCamera(self), clock)

    def moves(self) -> list[ToolPose]:
        """The pose each move ended at, in order."""
        return [c[1] for c in self.calls if c[0] == "move"]

    # The arm ------------------------------------------------------------------------------------
    async def connect(self) -> None:
        self.calls.append(("arm.connect",))

    async def close(self) -> None:
        self.calls.append(("arm.close",))

    async def state(self) -> ArmState:
        return ArmState(self.pose, ())

    async def move_path(
        self, waypoints: list[Waypoint], dynamics: DynamicsFactor, stiffness: tuple[float, ...] | None = None
    ) -> ArmState:
        await asyncio.sleep(0.5)
        self.pose = waypoints[-1].pose
        self.calls.append(("move", self.pose, dynamics, stiffness is not None, [w.pose for w in waypoints]))
        if stiffness is not None and len(waypoints) > 3:  # the stroke itself
            self.spoon_mg = self.scoop_mg
        return ArmState(self.pose, ())

    async def shake(self, amplitude_m: float, dynamics: DynamicsFactor, cycles: int = 1) -> ArmState:
        await asyncio.sleep(0.5)
        pours = self.pour if isinstance(self.pour, list) else [self.pour]
        mg = min(pours[min(self.shakes, len(pours) - 1)], self.spoon_mg)
        self.shakes += 1
        self.spoon_mg -= mg
        self.pan_mg += mg
        self.calls.append(("shake", amplitude_m, dynamics))
        return ArmState(self.pose, ())

    async def stop(self) -> None:
        self.calls.append(("arm.stop",))

    async def recover(self) -> None:
        self.calls.append(("arm.recover",))


class FakeGripper:
    """A `Gripper` that closes on whatever is there (on nothing for the bench's `grip_misses`)."""

    name = "fake gripper"

    def __init__(self, bench: FakeBench) -> None:
        self.bench = bench

    def _status(self, holding: bool) -> GripperStatus:
        return GripperStatus(True, GripperObject.CONTACT_CLOSING if holding else GripperObject.AT_TARGET, 200)

    async def connect(self) -> None:
        self.bench.calls.append(("gripper.connect",))

    async def close(self) -> None:
        self.bench.calls.append(("gripper.close",))

    async def activate(self) -> GripperStatus:
        await asyncio.sleep(1.0)
        self.bench.calls.append(("gripper.activate",))
        return self._status(False)

    async def open(self, speed: int = 255, force: int = 128) -> GripperStatus:
        if self.bench.open_fault is not None:
            raise self.bench.open_fault
        self.bench.calls.append(("gripper.open", self.bench.pose.position()))
        return self._status(False)

    async def grip(self, speed: int = 255, force: int = 128) -> GripperStatus:
        self.bench.grips += 1
        self.bench.calls.append(("gripper.grip", self.bench.pose.position()))
        return self._status(self.bench.grips not in self.bench.grip_misses)

    async def status(self) -> GripperStatus:
        return self._status(False)


class FakeScale:
    """A `Scale` (0.1 mg readability) reading the bench's pan less its tare, plus any scripted `readings`."""

    name = "fake scale"
    readability_mg = 0.1

    def __init__(self, bench: FakeBench) -> None:
        self.bench = bench

    async def connect(self) -> None:
        self.bench.calls.append(("scale.connect",))

    async def close(self) -> None:
        self.bench.calls.append(("scale.close",))

    async def read(self) -> ScaleReading:
        return ScaleReading(self.bench.pan_mg - self.bench.offset_mg, False, 0.0)

    async def read_stable(self, timeout_s: float = 10.0) -> ScaleReading:
        await asyncio.sleep(0.1)
        if self.bench.scale_fault is not None:
            raise self.bench.scale_fault
        extra = self.bench.readings.pop(0) if self.bench.readings else 0.0
        self.bench.calls.append(("scale.read_stable", timeout_s))
        return ScaleReading(self.bench.pan_mg - self.bench.offset_mg + extra, True, 0.0)

    async def tare(self, timeout_s: float = 10.0) -> ScaleReading:
        self.bench.calls.append(("scale.tare", timeout_s))
        if self.bench.tare_fault is not None:
            await asyncio.sleep(0.1)
            raise self.bench.tare_fault
        await asyncio.sleep(2.0)
        self.bench.offset_mg = self.bench.pan_mg
        self.bench.calls.append(("scale.tared",))
        return ScaleReading(0.0, True, 0.0)

    async def zero(self, timeout_s: float = 10.0) -> ScaleReading:
        return await self.tare(timeout_s)


class FakeCamera:
    """A `Camera` serving `frames` in order, then its last frame again (its calls logged on `bench`, if any).

    With no frames, reading one is an error: code whose fill readings a test scripts (or that should
    never look) must not read a frame unnoticed.
    """

    def __init__(
        self, bench: FakeBench | None = None, frames: Sequence[Frame] = (), name: str = "fake camera"
    ) -> None:
        self.name = name  # what errors about it say
        self.bench = bench
        self.frames = list(frames)
        self.served = 0

    def _log(self, call: str) -> None:
        if self.bench is not None:
            self.bench.calls.append((call,))

    async def connect(self) -> None:
        self._log("camera.connect")

    async def close(self) -> None:
        self._log("camera.close")

    async def frame(self, timeout_s: float = 1.0) -> Frame:
        if not self.frames:
            raise AssertionError("FakeCamera has no frames to serve (give it frames=...)")
        frame = self.frames[min(self.served, len(self.frames) - 1)]
        self.served += 1
        return frame
