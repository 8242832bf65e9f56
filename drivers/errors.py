"""The small error hierarchy every driver raises: each error names the device and what happened."""

from __future__ import annotations


class DeviceError(Exception):
    """Base class: something went wrong talking to, or inside, a device."""

    def __init__(self, device: str, message: str) -> None:
        super().__init__(f"{device}: {message}")
        self.device = device
        self.detail = message


class DeviceTimeout(DeviceError):
    """The device did not answer (or did not finish) within the allowed time."""


class DeviceFault(DeviceError):
    """The device answered and reported a fault of its own (overload, gripper fault, robot error)."""


class ProtocolError(DeviceError):
    """The device's reply could not be understood (garbage bytes, wrong framing, bad checksum)."""


class SafetyViolation(DeviceError):
    """A command was refused before anything moved: outside the safe zone, out of reach, bad limits."""


class DeviceNotConnected(DeviceError):
    """A command was issued to a device that is not connected."""


class ScaleOverload(DeviceFault):
    """The balance reports a load above its capacity (SBI `Stat High`, MT-SICS `S +`)."""


class ScaleUnderload(DeviceFault):
    """The balance reports a load below its zero range, usually a missing pan (SBI `Low`, `S -`)."""


class CommandRejected(DeviceFault):
    """The device understood the framing but refused the command (Ohaus/MT-SICS `ES`, `EL`)."""
