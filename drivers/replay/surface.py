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
        out: ArmState = await self._call("state", {})
        return out

    async def move_path(
        self,
        waypoints: list[Waypoint],
        dynamics: DynamicsFactor,
        stiffness: tuple[float, ...] | None = None,
    ) -> ArmState:
        out: ArmState = await self._call(
            "move_path", {"waypoints": list(waypoints), "dynamics": dynamics, "stiffness": stiffness}
        )
        return out

    async def shake(self, amplitude_m: float, dynamics: DynamicsFactor, cycles: int = 1) -> ArmState:
        out: ArmState = await self._call("shake", {"amplitude_m": amplitude_m, "dynamics": dynamics, "cycles": cycles})
        return out

    async def stop(self) -> None:
        await self._call("stop", {})

    async def recover(self) -> None:
        await self._call("recover", {})


class GripperCalls(_Calls):
    async def activate(self) -> GripperStatus:
        out: GripperStatus = await self._call("activate", {})
        return out

    async def open(self, speed: int = 255, force: int = 128) -> GripperStatus:
        out: GripperStatus = await self._call("open", {"speed": speed, "force": force})
        return out

    async def grip(self, speed: int = 255, force: int = 128) -> GripperStatus:
        out: GripperStatus = await self._call("grip", {"speed": speed, "force": force})
        return out

    async def status(self) -> GripperStatus:
        out: GripperStatus = await self._call("status", {})
        return out


class ScaleCalls(_Calls):
    readability_mg: float

    async def read(self) -> ScaleReading:
        out: ScaleReading = await self._call("read", {})
        return out

    async def read_stable(self, timeout_s: float = 10.0) -> ScaleReading:
        out: ScaleReading = await self._call("read_stable", {"timeout_s": timeout_s})
        return out

    async def tare(self, timeout_s: float = 10.0) -> ScaleReading:
        out: ScaleReading = await self._call("tare", {"timeout_s": timeout_s})
        return out

    async def zero(self, timeout_s: float = 10.0) -> ScaleReading:
        out: ScaleReading = await self._call("zero", {"timeout_s": timeout_s})
        return out


class CameraCalls(_Calls):
    async def frame(self, timeout_s: float = 1.0) -> Frame:
        out: Frame = await self._call("frame", {"timeout_s": timeout_s})
        return out


class MicrophoneCalls(_Calls):
    sample_rate_hz: int

    async def read(self, duration_s: float, timeout_s: float = 1.0) -> AudioBlock:
        out: AudioBlock = await self._call("read", {"duration_s": duration_s, "timeout_s": timeout_s})
        return out

    async def flush(self) -> None:
        await self._call("flush", {})


SURFACES: dict[str, type[_Calls]] = {
    "arm": ArmCalls,
    "gripper": GripperCalls,
    "scale": ScaleCalls,
    "camera": CameraCalls,
    "microphone": MicrophoneCalls,
}
