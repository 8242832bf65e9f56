"""Simulated Robotiq gripper: activation, open, close; reports an object when it closes on one."""

from __future__ import annotations

from powderbot.drivers.errors import DeviceFault
from powderbot.drivers.protocols import Clock, GripperObject, GripperStatus
from powderbot.drivers.sim.world import PowderWorld

ACTIVATION_S = 1.5
STROKE_S = 0.6


class SimGripper:
    name = "sim gripper"

    def __init__(self, world: PowderWorld, clock: Clock) -> None:
        self.world = world
        self.clock = clock
        self._activated = False
        self._object = GripperObject.AT_TARGET
        self._position = 0

    async def connect(self) -> None:
        return None

    async def close(self) -> None:
        return None

    async def activate(self) -> GripperStatus:
        await self.clock.sleep(ACTIVATION_S)
        self._activated = True
        self._position = 0
        return await self.status()

    def _require(self) -> None:
        if not self._activated:
            raise DeviceFault(self.name, "not activated (fault gFLT=0x05: action delayed, activate first)")

    async def open(self, speed: int = 255, force: int = 128) -> GripperStatus:
        self._require()
        await self.clock.sleep(STROKE_S)
        self.world.on_gripper_open()
        self._object, self._position = GripperObject.AT_TARGET, 0
        return await self.status()

    async def grip(self, speed: int = 255, force: int = 128) -> GripperStatus:
        self._require()
        await self.clock.sleep(STROKE_S)
        if self.world.on_gripper_close():
            self._object, self._position = GripperObject.CONTACT_CLOSING, 180
        else:
            self._object, self._position = GripperObject.AT_TARGET, 255
        return await self.status()

    async def status(self) -> GripperStatus:
        return GripperStatus(self._activated, self._object, self._position, 0)
