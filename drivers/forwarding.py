"""Typed forwarding bases: an Arm, Gripper, Scale or Camera that passes every protocol call on to
the device it wraps (`inner`).

The fault injectors, the plausibility guard, the motion audit and the like wrap a device to change
one or two calls; these bases forward the rest with the protocol's own signatures, so the type
checker sees a wrapper as exactly the protocol it implements, never `__getattr__ -> Any`.

A wrapped driver's extras (the simulated arm's `path_log`, its `world`) stay reachable through a
wrapper at run time, for tests and tools; they are not part of its type, and package code that
needs one says so with `innermost(device)`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Generic, TypeVar

from powderbot.drivers.protocols import (
    Arm,
    ArmState,
    Camera,
    DynamicsFactor,
    Frame,
    Gripper,
    GripperStatus,
    Scale,
    ScaleReading,
    Waypoint,
)

D = TypeVar("D", Arm, Gripper, Scale, Camera)


class _Forwarding(Generic[D]):
    def __init__(self, inner: D) -> None:
        self.inner: D = inner
        self.name: str = inner.name

    async def connect(self) -> None:
        await self.inner.connect()

    async def close(self) -> None:
        await self.inner.close()

    if not TYPE_CHECKING:  # run-time reach to the wrapped driver's extras; not part of the type

        def __getattr__(self, name: str) -> Any:
            if name == "inner":  # not set yet (a copy under construction): no recursion
                raise AttributeError(name)
            return getattr(self.inner, name)


def innermost(device: object) -> object:
    """The driver under every forwarding wrapper around `device`."""
    while isinstance(device, _Forwarding):
        device = device.inner
    return device


class ForwardingArm(_Forwarding[Arm]):
    async def state(self) -> ArmState:
        return await self.inner.state()

    async def move_path(
        self, waypoints: list[Waypoint], dynamics: DynamicsFactor, stiffness: tuple[float, ...] | None = None
    ) -> ArmState:
        return await self.inner.move_path(waypoints, dynamics, stiffness)

    async def shake(self, amplitude_m: float, dynamics: DynamicsFactor, cycles: int = 1) -> ArmState:
        return await self.inner.shake(amplitude_m, dynamics, cycles)

    async def stop(self) -> None:
        await self.inner.stop()

    async def recover(self) -> None:
        await self.inner.recover()


class ForwardingGripper(_Forwarding[Gripper]):
    async def activate(self) -> GripperStatus:
        return await self.inner.activate()

    async def open(self, speed: int = 255, force: int = 128) -> GripperStatus:
        return await self.inner.open(speed, force)

    async def grip(self, speed: int = 255, force: int = 128) -> GripperStatus:
        return await self.inner.grip(speed, force)

    async def status(self) -> GripperStatus:
        return await self.inner.status()


class ForwardingScale(_Forwarding[Scale]):
    def __init__(self, inner: Scale) -> None:
        super().__init__(inner)
        self.readability_mg: float = inner.readability_mg

    async def read(self) -> ScaleReading:
        return await self.inner.read()

    async def read_stable(self, timeout_s: float = 10.0) -> ScaleReading:
        return await self.inner.read_stable(timeout_s)

    async def tare(self, timeout_s: float = 10.0) -> ScaleReading:
        return await self.inner.tare(timeout_s)

    async def zero(self, timeout_s: float = 10.0) -> ScaleReading:
        return await self.inner.zero(timeout_s)


class ForwardingCamera(_Forwarding[Camera]):
    async def frame(self, timeout_s: float = 1.0) -> Frame:
        return await self.inner.frame(timeout_s)
