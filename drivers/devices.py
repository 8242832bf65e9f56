"""The lab's four devices and its clock as one bundle, connected and closed together."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import structlog

from powderbot.drivers.protocols import Arm, Camera, Clock, Gripper, Scale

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

    def all(self) -> list[Arm | Gripper | Scale | Camera]:
        return [self.arm, self.gripper, self.scale, self.camera]

    async def connect(self) -> None:
        for device in self.all():
            await device.connect()

    async def close(self) -> None:
        for device in reversed(self.all()):
            try:
                await device.close()
            except Exception as exc:  # best effort: one stuck port must not keep the others open
                log.warning("device_close_failed", device=device.name, error=f"{type(exc).__name__}: {exc}")
