"""Every error type below the controller: device errors, each naming the device and what happened,
and the errors a user can act on (a wrong lab or materials file).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the CLI imports these errors at start-up; pydantic loads only with a lab file
    from pydantic import ValidationError


class PowderbotError(Exception):
    """Base class for errors a user can act on."""


class ConfigError(PowderbotError):
    """A lab or materials file, or a command-line value, is wrong; the message says where and why."""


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


def format_validation_error(path: Path | str, exc: ValidationError, prefix: str = "") -> str:
    lines = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"])
        field = f"{prefix}.{loc}" if prefix and loc else (prefix or loc)
        got = err.get("input")
        got_text = "" if isinstance(got, dict | list) and err["type"] != "too_long" else f" (got {_short(got)})"
        msg = err["msg"]
        if err["type"] == "value_error":  # a validator's own sentence: it names its fields
            msg, got_text = msg.removeprefix("Value error, "), ""
        lines.append(f"{path}: field '{field}': {msg}{got_text}" if field else f"{path}: {msg}{got_text}")
    return "\n".join(lines)


def _short(value: object) -> str:
    text = repr(value)
    return text if len(text) <= 80 else f"{text[:60]}… ({len(value) if hasattr(value, '__len__') else '?'} items)"
