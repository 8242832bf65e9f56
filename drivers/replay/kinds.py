"""The device kinds a session file may name, and the error classes it may name.

A session file is data: its manifest says which kind of device played each role (`sim-arm`,
`robotiq-gripper`, `plausible-scale`, …) and an error record says which exception a driver raised.
Both are looked up here by name, never imported from a module the file names, so a session cannot
make a replay load code. The registry holds class paths as strings: recording or replaying needs
none of the drivers' own libraries (franky, pyrealsense2) loaded.
"""

from __future__ import annotations

import builtins
import importlib

DEVICE_KINDS: dict[str, str] = {  # kind -> the driver class that records as that kind
    "sim-arm": "powderbot.drivers.sim.arm.SimArm",
    "sim-gripper": "powderbot.drivers.sim.gripper.SimGripper",
    "sim-scale": "powderbot.drivers.sim.scale.SimScale",
    "sim-camera": "powderbot.drivers.sim.camera.SimCamera",
    "sim-microphone": "powderbot.drivers.sim.microphone.SimMicrophone",
    "franka-arm": "powderbot.drivers.franka.arm.FrankaArm",
    "robotiq-gripper": "powderbot.drivers.robotiq.gripper.RobotiqGripper",
    "sartorius-scale": "powderbot.drivers.balances.sartorius.SartoriusScale",
    "mettler-scale": "powderbot.drivers.balances.mettler.MettlerScale",
    "fisherbrand-scale": "powderbot.drivers.balances.fisherbrand.FisherbrandScale",
    "realsense-camera": "powderbot.drivers.realsense.camera.RealSenseCamera",
    "sounddevice-microphone": "powderbot.drivers.microphone.sounddevice_mic.SoundDeviceMicrophone",
    "plausible-scale": "powderbot.drivers.faults.PlausibleScale",
    "faulty-scale": "powderbot.drivers.faults.FaultyScale",
    "faulty-gripper": "powderbot.drivers.faults.FaultyGripper",
    "faulty-arm": "powderbot.drivers.faults.FaultyArm",
    "faulty-camera": "powderbot.drivers.faults.FaultyCamera",
    "audited-arm": "powderbot.controller.motion_audit.AuditedArm",  # the daemon's record of every motion
    "replay-arm": "powderbot.drivers.replay.replay.ReplayArm",
    "replay-gripper": "powderbot.drivers.replay.replay.ReplayGripper",
    "replay-scale": "powderbot.drivers.replay.replay.ReplayScale",
    "replay-camera": "powderbot.drivers.replay.replay.ReplayCamera",
    "replay-microphone": "powderbot.drivers.replay.replay.ReplayMicrophone",
}
UNREGISTERED = "unregistered"  # a driver of the user's own (or a test's fake): replay needs only its calls
_KIND_OF_CLASS = {path: kind for kind, path in DEVICE_KINDS.items()}

# The modules whose exceptions a replay rebuilds by class (others come back as a DeviceError
# naming the recorded type): the device errors, and the driver modules that define their own.
ERROR_MODULES = (
    "powderbot.drivers.errors",
    "powderbot.drivers.balances.serial_lines",
    "powderbot.drivers.realsense.camera",
    "powderbot.drivers.replay.frames",
    "powderbot.drivers.replay.session",
    "powderbot.drivers.safety",
)


class UnknownKind(ValueError):
    """A session names a device kind this powderbot does not know."""


def kind_of(device: object) -> str:
    """The kind `device` records as: its class's registered kind, else `unregistered`."""
    cls = type(device)
    return _KIND_OF_CLASS.get(f"{cls.__module__}.{cls.__qualname__}", UNREGISTERED)


def known_kind(role: str, name: str) -> str:
    """The registered kind `name` stands for; sessions recorded before the registry named the
    driver class by its path, which is accepted where it is a registered kind's class."""
    if name in DEVICE_KINDS or name == UNREGISTERED:
        return name
    if name in _KIND_OF_CLASS:
        return _KIND_OF_CLASS[name]
    raise UnknownKind(f"unknown {role} kind {name!r} (known: {', '.join(sorted(DEVICE_KINDS))}, {UNREGISTERED})")


def error_class(module: str, name: str) -> type[BaseException] | None:
    """The exception class an error record names, if it is a builtin, an asyncio one or one of
    `ERROR_MODULES`; None for anything else (no module a session names is imported)."""
    if module == "builtins":
        source: object = builtins
    elif module.startswith("asyncio"):
        source = importlib.import_module("asyncio")
    elif module in ERROR_MODULES:
        source = importlib.import_module(module)
    else:
        return None
    cls = getattr(source, name, None)
    return cls if isinstance(cls, type) and issubclass(cls, BaseException) else None
