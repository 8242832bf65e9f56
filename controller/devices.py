"""Build the lab's devices from its file: the simulated lab, real drivers, or a mix of both."""

from __future__ import annotations

from dataclasses import dataclass

import structlog

from powderbot.controller.config import LabConfig
from powderbot.controller.materials import Material
from powderbot.drivers.protocols import Arm, Camera, Clock, Gripper, Scale
from powderbot.drivers.sim.lab import SimLab, build_sim_lab

log = structlog.get_logger("powderbot.devices")


@dataclass
class Devices:
    arm: Arm
    gripper: Gripper
    scale: Scale
    camera: Camera
    clock: Clock
    sim: SimLab | None = None  # the simulated lab behind any `sim` devices (tests inspect it)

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


def build_devices(
    lab: LabConfig,
    material: Material,
    clock: Clock,
    *,
    seed: int | None = None,
    fill_height_mm: float | None = None,
    lux: float | None = None,
) -> Devices:
    """Devices per `[devices]`; any `sim` device shares one simulated world of `material`.

    The caller picks the clock: `LoopClock` on a `FastForwardLoop` for a simulated lab in tests
    and the CLI, a real-time clock whenever a real device is configured.
    """
    sim = build_sim_lab(lab, material, seed=seed, clock=clock, fill_height_mm=fill_height_mm, lux=lux)
    d = lab.devices
    arm: Arm = sim.arm if d.arm.driver == "sim" else _real_arm(lab, clock)
    gripper: Gripper = sim.gripper if d.gripper.driver == "sim" else _real_gripper(lab, clock)
    scale: Scale = sim.scale if d.scale.driver == "sim" else _real_scale(lab, clock)
    camera: Camera = sim.camera if d.camera.driver == "sim" else _real_camera(lab, clock)
    return Devices(arm, gripper, scale, camera, clock, sim)


def _real_arm(lab: LabConfig, clock: Clock) -> Arm:
    from powderbot.drivers.franka import FrankaArm

    return FrankaArm(lab.devices.arm, lab.safe_zone)


def _real_gripper(lab: LabConfig, clock: Clock) -> Gripper:
    from powderbot.drivers.robotiq import RobotiqGripper

    return RobotiqGripper(lab.devices.gripper)


def _real_scale(lab: LabConfig, clock: Clock) -> Scale:
    settings = lab.devices.scale
    if settings.driver == "sartorius-sbi":
        from powderbot.drivers.sartorius import SartoriusScale

        return SartoriusScale(settings, clock)
    if settings.driver == "fisherbrand":
        from powderbot.drivers.fisherbrand import FisherbrandScale

        return FisherbrandScale(settings, clock)
    from powderbot.drivers.mettler import MettlerScale

    return MettlerScale(settings, clock)


def _real_camera(lab: LabConfig, clock: Clock) -> Camera:
    from powderbot.drivers.realsense import RealSenseCamera

    return RealSenseCamera(lab.devices.camera)
