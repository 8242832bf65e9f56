"""The protocols' methods, each turned into one `_call(method, args)` with its arguments by name.

Recording and replay drivers share these mixins, so both see the same normalised calls: defaults
filled in, positional and keyword calls alike (`open()` and `open(255, 128)` are one command).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from powderbot.drivers.protocols import (
    ArmState,
    AudioBlock,
    DynamicsFactor,
    Frame,
    GripperStatus,
    ScaleReading,
    Waypoint,
)


class _Calls:
    name: str
    if TYPE_CHECKING:  # provided by the recording or replay base class

        async def _call(self, method: str, args: dict[str, Any]) -> Any: ...

    async def connect(self) -> None:
        await self._call("connect", {})

    async def close(self) -> None:
        await self._call("close", {})


class ArmCalls(_Calls):
    async def state(self) -> ArmState:
        return await self._call("state", {})

    async def move_path(
        self,
        waypoints: list[Waypoint],
        dynamics: DynamicsFactor,
        stiffness: tuple[float, ...] | None = None,
    ) -> ArmState:
        return await self._call(
            "move_path", {"waypoints": list(waypoints), "dynamics": dynamics, "stiffness": stiffness}
        )

    async def shake(self, amplitude_m: float, dynamics: DynamicsFactor, cycles: int = 1) -> ArmState:
        return await self._call("shake", {"amplitude_m": amplitude_m, "dynamics": dynamics, "cycles": cycles})

    async def stop(self) -> None:
        await self._call("stop", {})

    async def recover(self) -> None:
        await self._call("recover", {})


class GripperCalls(_Calls):
    async def activate(self) -> GripperStatus:
        return await self._call("activate", {})

    async def open(self, speed: int = 255, force: int = 128) -> GripperStatus:
        return await self._call("open", {"speed": speed, "force": force})

    async def grip(self, speed: int = 255, force: int = 128) -> GripperStatus:
        return await self._call("grip", {"speed": speed, "force": force})

    async def status(self) -> GripperStatus:
        return await self._call("status", {})


class ScaleCalls(_Calls):
    readability_mg: float

    async def read(self) -> ScaleReading:
        return await self._call("read", {})

    async def read_stable(self, timeout_s: float = 10.0) -> ScaleReading:
        return await self._call("read_stable", {"timeout_s": timeout_s})

    async def tare(self, timeout_s: float = 10.0) -> ScaleReading:
        return await self._call("tare", {"timeout_s": timeout_s})

    async def zero(self, timeout_s: float = 10.0) -> ScaleReading:
        return await self._call("zero", {"timeout_s": timeout_s})


class CameraCalls(_Calls):
    async def frame(self, timeout_s: float = 1.0) -> Frame:
        return await self._call("frame", {"timeout_s": timeout_s})


class MicrophoneCalls(_Calls):
    sample_rate_hz: int

    async def read(self, duration_s: float, timeout_s: float = 1.0) -> AudioBlock:
        return await self._call("read", {"duration_s": duration_s, "timeout_s": timeout_s})

    async def flush(self) -> None:
        await self._call("flush", {})


SURFACES: dict[str, type[_Calls]] = {
    "arm": ArmCalls,
    "gripper": GripperCalls,
    "scale": ScaleCalls,
    "camera": CameraCalls,
    "microphone": MicrophoneCalls,
}
