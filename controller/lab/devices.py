"""Build the lab's devices from its file: the simulated lab, real drivers, or a mix of both."""

from __future__ import annotations

from typing import TypeVar

import structlog

from powderbot.controller.lab.config import LabConfig
from powderbot.drivers.devices import Devices
from powderbot.drivers.faults import FaultsConfig, PlausibleScale, inject_faults
from powderbot.drivers.lab.materials import Material
from powderbot.drivers.protocols import Arm, Camera, Clock, Gripper, Microphone, Scale
from powderbot.drivers.settings import (
    FrankyArmSettings,
    MtSicsSettings,
    RealSenseSettings,
    RobotiqRtuSettings,
    SimMicrophoneSettings,
)
from powderbot.drivers.sim import physics
from powderbot.drivers.sim.lab import SimLab, SimStock, build_sim_lab

__all__ = ["SimStock", "build_devices"]  # SimStock: the daemon's simulated lab across jobs

log = structlog.get_logger("powderbot.devices")
S = TypeVar("S")


def build_devices(
    lab: LabConfig,
    material: Material,
    clock: Clock,
    *,
    seed: int | None = None,
    fill_height_mm: float | None = None,
    container_mass_g: float | None = None,
    lux: float | None = None,
    faults: FaultsConfig | None = None,
    physics_params: physics.DispenseParams = physics.DEFAULT_DISPENSE_PARAMS,
) -> Devices:
    """Devices per `[devices]`; any `sim` device shares one simulated world of `material`.

    `container_mass_g` starts the simulated container there (a `SimStock`'s, across jobs).
    `faults` (default: the lab file's `[faults]`) wraps the devices to fail at its rates, seeded
    by the job's seed; every scale reading passes the plausibility guard (`PlausibleScale`).
    `physics_params`: the simulated world's uncertain constants (nominal, or a held-out world).
    The caller picks the clock: `LoopClock` on a `FastForwardLoop` for a simulated lab in tests
    and the CLI, a real-time clock whenever a real device is configured.
    """
    sim = build_sim_lab(
        lab,
        material,
        seed=seed,
        clock=clock,
        fill_height_mm=fill_height_mm,
        container_mass_g=container_mass_g,
        lux=lux,
        physics_params=physics_params,
    )
    d = lab.devices
    arm: Arm = sim.arm if d.arm.driver == "sim" else _real_arm(lab, clock)
    gripper: Gripper = sim.gripper if d.gripper.driver == "sim" else _real_gripper(lab, clock)
    scale: Scale = sim.scale if d.scale.driver == "sim" else _real_scale(lab, clock)
    camera: Camera = sim.camera if d.camera.driver == "sim" else _real_camera(lab, clock)
    microphone = _sim_microphone(lab, sim, material) if d.microphone.driver == "sim" else _real_microphone(lab, clock)
    devices = Devices(arm, gripper, scale, camera, clock, sim, microphone=microphone)
    faults = lab.faults if faults is None else faults
    if faults.active:
        devices, injected = inject_faults(devices, faults, lab.sim.seed if seed is None else seed)
        devices.injected_faults = injected
        devices.microphone = microphone  # faults are injected into the four; the microphone is heard as it is
    negative_mg = max(5.0, 20.0 * devices.scale.readability_mg)
    devices.scale = PlausibleScale(devices.scale, lab.dispense.spoon_capacity_mg, negative_mg)
    return devices


def _real_arm(lab: LabConfig, clock: Clock) -> Arm:
    from powderbot.drivers.franka.arm import FrankaArm

    return FrankaArm(_settings(lab.devices.arm, FrankyArmSettings), lab.safe_zone)


def _real_gripper(lab: LabConfig, clock: Clock) -> Gripper:
    from powderbot.drivers.robotiq.gripper import RobotiqGripper

    return RobotiqGripper(_settings(lab.devices.gripper, RobotiqRtuSettings))


def _real_scale(lab: LabConfig, clock: Clock) -> Scale:
    settings = lab.devices.scale
    if settings.driver == "sartorius-sbi":
        from powderbot.drivers.balances.sartorius import SartoriusScale

        return SartoriusScale(settings, clock)
    if settings.driver == "fisherbrand":
        from powderbot.drivers.balances.fisherbrand import FisherbrandScale

        return FisherbrandScale(settings, clock)
    from powderbot.drivers.balances.mettler import MettlerScale

    return MettlerScale(_settings(settings, MtSicsSettings), clock)


def _real_camera(lab: LabConfig, clock: Clock) -> Camera:
    from powderbot.drivers.realsense.camera import RealSenseCamera

    return RealSenseCamera(_settings(lab.devices.camera, RealSenseSettings))


def _sim_microphone(lab: LabConfig, sim: SimLab, material: Material) -> Microphone:
    """The simulated contact microphone, told of every release by the simulated world."""
    from powderbot.drivers.sim.microphone import SimMicrophone

    settings = _settings(lab.devices.microphone, SimMicrophoneSettings)
    microphone = SimMicrophone(sim.clock, material, settings)
    sim.world.release_listeners.append(microphone.on_world_release)
    return microphone


def _real_microphone(lab: LabConfig, clock: Clock) -> Microphone:
    from powderbot.drivers.microphone.sounddevice_mic import SoundDeviceMicrophone
    from powderbot.drivers.settings import SoundDeviceMicrophoneSettings

    return SoundDeviceMicrophone(_settings(lab.devices.microphone, SoundDeviceMicrophoneSettings), clock)


def _settings(settings: object, kind: type[S]) -> S:
    """The device's settings as the driver's own type (the lab file's `driver` key chose it)."""
    if not isinstance(settings, kind):
        raise TypeError(f"expected {kind.__name__} for this driver, got {type(settings).__name__}")
    return settings
