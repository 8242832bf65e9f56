"""The lab's devices (arm, gripper, scale, camera, a microphone if any) and its clock, connected and closed together."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import structlog

from powderbot.drivers.protocols import Arm, Camera, Clock, Gripper, Microphone, Scale

if TYPE_CHECKING:  # a bundle of real drivers needs no simulator loaded
    from powderbot.drivers.sim.lab import SimLab

log = structlog.get_logger("powderbot.devices")


@dataclass
class Devices:
    arm: Arm
    gripper: Gripper
    scale: Scale
    camera: Camera
    clock: Clock
    sim: SimLab | None = None  # the simulated lab behind any `sim` devices (tests inspect it)
    injected_faults: list[str] = field(default_factory=list)  # faults drivers/faults.py injected so far
    # The contact microphone (issue 17): optional, the procedure weighs without it. A bundle that
    # wraps another (fault injection, recording, replay) without naming one has none.
    microphone: Microphone | None = field(default=None, kw_only=True)

    def all(self) -> list[Arm | Gripper | Scale | Camera]:
        """The four devices every lab has (the microphone is apart: `connected`)."""
        return [self.arm, self.gripper, self.scale, self.camera]

    def connected(self) -> list[Arm | Gripper | Scale | Camera | Microphone]:
        """Every device `connect` connects: the four, then the microphone if there is one."""
        devices: list[Arm | Gripper | Scale | Camera | Microphone] = [*self.all()]
        return devices if self.microphone is None else [*devices, self.microphone]

    async def connect(self) -> None:
        for device in self.connected():
            await device.connect()

    async def close(self) -> None:
        for device in reversed(self.connected()):
            try:
                await device.close()
            except Exception as exc:  # best effort: one stuck port must not keep the others open
                log.warning("device_close_failed", device=device.name, error=f"{type(exc).__name__}: {exc}")
