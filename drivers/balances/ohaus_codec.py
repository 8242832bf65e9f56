"""The Ohaus-style ASCII balance protocol as a sans-IO codec (what the Fisherbrand FPRS22 probably speaks).

*Unverified*: no protocol document for the FPRS22 was found; this follows the nearest Fisherbrand
and Ohaus models (shared/reference/hardware.md). A weight line is a right-justified value, a unit,
`?` when unstable and sometimes a `G`/`N` gross/net marker; an invalid command answers `ES`. The
overload words (`OL`, `-OL-`, `UL`, `-UL-`) are the Ohaus display's and are assumed, not seen.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from decimal import Decimal
from enum import StrEnum

from powderbot.drivers.balances.mass_units import from_mg, is_mass_unit, to_mg
from powderbot.drivers.errors import CommandRejected, ProtocolError, ScaleOverload, ScaleUnderload

DEVICE = "fisherbrand"
CRLF = b"\r\n"
VALUE_CHARS = 10


class OhausCommand(StrEnum):
    IMMEDIATE_PRINT = "IP"  # the current reading, stable or not
    PRINT = "P"
    CONTINUOUS = "CP"
    PRINT_STABLE = "SP"  # the next stable reading
    PRINT_OFF = "0P"  # ends CP and xP
    ZERO = "Z"
    TARE = "T"
    SERIAL = "PSN"
    VERSION = "PV"


def encode(command: OhausCommand) -> bytes:
    return command.value.encode("ascii") + CRLF


def encode_interval_print(interval_s: int) -> bytes:
    """`xP`: print every `interval_s` seconds (1…3600), stopped by `0P`."""
    if not 1 <= interval_s <= 3600:
        raise ValueError(f"interval print period must be 1…3600 s, got {interval_s}")
    return f"{interval_s}P".encode("ascii") + CRLF


@dataclass(frozen=True)
class OhausWeight:
    mass_mg: float
    stable: bool
    unit: str
    mode: str  # "G" gross, "N" net, "" when the line carries no marker


_VALUE = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)")
_MODES = {"G": "G", "N": "N", "NET": "N", "GROSS": "G"}
_OVERLOAD = {"OL", "-OL-", "OVERLOAD"}
_UNDERLOAD = {"UL", "-UL-", "UNDERLOAD"}


def _text(line: bytes, device: str) -> str:
    try:
        text = line.decode("ascii").rstrip("\r\n")
    except UnicodeDecodeError:
        raise ProtocolError(device, f"non-ASCII bytes in line {line!r}") from None
    if any(not 32 <= ord(ch) < 127 for ch in text):
        raise ProtocolError(device, f"control characters in line {line!r}")
    return text


def _check_errors(text: str, line: bytes, device: str) -> None:
    word = text.strip().upper()
    if word == "ES":
        raise CommandRejected(
            device, "balance answered ES (invalid command); is it set to the Ohaus-style protocol?"
        )
    if word in _OVERLOAD:
        raise ScaleOverload(device, f"overload: load above capacity (line {line!r})")
    if word in _UNDERLOAD:
        raise ScaleUnderload(device, f"underload: load below zero range (line {line!r})")


def parse_line(line: bytes, *, device: str = DEVICE) -> OhausWeight:
    """Parse one weight line; ProtocolError for anything else, DeviceFault for ES and overload."""
    text = _text(line, device)
    _check_errors(text, line, device)
    words = text.split()
    stable = "?" not in text
    words = [w.rstrip("?") for w in words if w != "?"]
    mode = _MODES[words.pop()] if len(words) >= 3 and words[-1] in _MODES else ""
    if len(words) == 3 and words[0] in ("+", "-"):  # a sign set apart from the digits
        words = [words[0] + words[1], words[2]]
    if len(words) != 2 or not _VALUE.fullmatch(words[0]):
        raise ProtocolError(device, f"not a weight line: {line!r}")
    value_text, unit = words
    if not is_mass_unit(unit):
        raise ProtocolError(
            device, f"unit {unit!r} cannot be converted to mg; set the balance to g, mg or kg"
        )
    return OhausWeight(to_mg(Decimal(value_text), unit), stable=stable, unit=unit, mode=mode)


def parse_text(line: bytes, *, device: str = DEVICE) -> str:
    """A free-text reply (PSN serial number, PV version), stripped; ES raises CommandRejected."""
    text = _text(line, device)
    _check_errors(text, line, device)
    return text.strip()


def format_weight(
    mass_mg: float | Decimal, *, unit: str = "g", decimals: int = 3, stable: bool = True, mode: str = ""
) -> bytes:
    """The line an Ohaus-style balance prints (used by the emulator and the round-trip tests)."""
    value = from_mg(mass_mg, unit, decimals)
    digits = f"{value:.{decimals}f}"
    if len(digits) > VALUE_CHARS:
        raise ValueError(f"{value} {unit} does not fit the {VALUE_CHARS}-character value field")
    text = f"{digits:>{VALUE_CHARS}} {unit:<3}{'?' if not stable else ' '}"
    if mode:
        text += f" {mode}"
    return text.encode("ascii") + CRLF
