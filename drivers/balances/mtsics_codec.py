"""Mettler Toledo MT-SICS (level 0/1) as a sans-IO codec: command bytes out, typed replies in.

Every reply starts with the command's ID and a status letter: `S S     12.345 g` stable weight,
`S D …` dynamic (unstable), `<ID> A …` done, `<ID> I` cannot execute now (busy), `<ID> +`/`-`
beyond the range, and the bare `ES` (syntax), `ET` (transmission), `EL` (logical) errors.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from decimal import Decimal
from enum import StrEnum

from powderbot.drivers.balances.mass_units import from_mg, is_mass_unit, to_mg
from powderbot.drivers.errors import (
    CommandRejected,
    DeviceFault,
    ProtocolError,
    ScaleOverload,
    ScaleUnderload,
)

DEVICE = "mt-sics"
CRLF = b"\r\n"
VALUE_CHARS = 10


class SicsCommand(StrEnum):
    STABLE_WEIGHT = "S"  # waits on the balance for stability
    WEIGHT_NOW = "SI"
    WEIGHT_REPEAT = "SIR"  # streams immediate weights until another weight command or @
    TARE = "T"  # replies `T S <tare weight>` once tared
    ZERO = "Z"  # replies `Z A` once zeroed
    MODEL = "I2"
    SOFTWARE = "I3"
    SERIAL = "I4"
    RESET = "@"


def encode(command: SicsCommand) -> bytes:
    return command.value.encode("ascii") + CRLF


@dataclass(frozen=True)
class SicsWeight:
    mass_mg: float
    stable: bool
    unit: str
    command: str  # the reply's ID: "S" for S/SI/SIR, "T" for a tare


@dataclass(frozen=True)
class SicsAck:
    """`<ID> A [text]`: the command completed; `text` is the unquoted payload (model, serial…)."""

    command: str
    text: str


@dataclass(frozen=True)
class SicsBusy:
    """`<ID> I`: understood but not executable now (e.g. no stability within the balance's timeout)."""

    command: str


SicsReply = SicsWeight | SicsAck | SicsBusy

_WEIGHT = re.compile(
    r"(?P<id>S|SI|SIR|T|TA|TI) +(?P<status>[SD]) +(?P<value>[-+]?(?:\d+\.?\d*|\.\d+)) +(?P<unit>\S+)"
)
_STATUS = re.compile(r"(?P<id>[A-Z][A-Z0-9]{0,3}|@) +(?P<status>[AIL+-])(?: +(?P<text>.*))?")
_ERRORS = {
    "ES": (CommandRejected, "balance answered ES (syntax error: command not recognised)"),
    "ET": (ProtocolError, "balance answered ET (transmission error: check baud rate and parity)"),
    "EL": (CommandRejected, "balance answered EL (logical error: command not executable)"),
}
_BEYOND = {"S": ScaleOverload, "SI": ScaleOverload, "SIR": ScaleOverload}


def _text(line: bytes, device: str) -> str:
    try:
        text = line.decode("ascii").rstrip("\r\n")
    except UnicodeDecodeError:
        raise ProtocolError(device, f"non-ASCII bytes in line {line!r}") from None
    if any(not 32 <= ord(ch) < 127 for ch in text):
        raise ProtocolError(device, f"control characters in line {line!r}")
    return text.strip()


def parse_reply(line: bytes, *, device: str = DEVICE) -> SicsReply:
    """Parse one reply line; faults raise DeviceFault subclasses, anything unreadable ProtocolError."""
    text = _text(line, device)
    if text in _ERRORS:
        error, message = _ERRORS[text]
        raise error(device, message)
    weight = _WEIGHT.fullmatch(text)
    if weight:
        unit = weight.group("unit")
        if not is_mass_unit(unit):
            raise ProtocolError(
                device, f"unit {unit!r} cannot be converted to mg; set the balance to g, mg or kg"
            )
        mass_mg = to_mg(Decimal(weight.group("value")), unit)
        return SicsWeight(mass_mg, weight.group("status") == "S", unit, weight.group("id"))
    status = _STATUS.fullmatch(text)
    if status is None:
        raise ProtocolError(device, f"not an MT-SICS reply: {line!r}")
    ident, code, payload = status.group("id"), status.group("status"), status.group("text") or ""
    if code == "A":
        return SicsAck(ident, payload.strip().strip('"').strip())
    if code == "I":
        return SicsBusy(ident)
    if code == "L":
        raise CommandRejected(device, f"{ident} rejected (L: logical error or bad parameter)")
    if payload:
        raise ProtocolError(device, f"unexpected text after {ident} {code}: {line!r}")
    if ident in _BEYOND:
        beyond = _BEYOND[ident] if code == "+" else ScaleUnderload
        word = "overload: load above capacity" if code == "+" else "underload: load below zero range"
        raise beyond(device, f"{word} ({text})")
    side = "upper" if code == "+" else "lower"
    raise DeviceFault(device, f"{ident} failed: {side} limit of its range exceeded ({text})")


_TYPE = re.compile(r"(?P<model>.*?)\s+(?P<capacity>\d+(?:\.\d*)?)\s*(?P<unit>mg|g|kg)")


def split_balance_type(text: str) -> tuple[str, float | None]:
    """`I2`'s text `<type> <capacity> <unit>` as (type, capacity in mg); (text, None) without a capacity."""
    match = _TYPE.fullmatch(text.strip())
    if match is None or not match.group("model"):
        return text.strip(), None
    return match.group("model"), to_mg(Decimal(match.group("capacity")), match.group("unit"))


def format_weight(
    mass_mg: float | Decimal, *, unit: str = "g", decimals: int = 4, stable: bool = True, command: str = "S"
) -> bytes:
    """The line an MT-SICS balance sends (used by the emulator and the round-trip tests)."""
    value = from_mg(mass_mg, unit, decimals)
    digits = f"{value:.{decimals}f}"
    if len(digits) > VALUE_CHARS:
        raise ValueError(f"{value} {unit} does not fit the {VALUE_CHARS}-character value field")
    return f"{command} {'S' if stable else 'D'} {digits:>{VALUE_CHARS}} {unit}".encode("ascii") + CRLF


def format_reply(command: str, status: str, text: str | None = None) -> bytes:
    """`<ID> <status>` with an optional quoted payload, e.g. `I4 A "B123456789"`."""
    tail = f' "{text}"' if text is not None else ""
    return f"{command} {status}{tail}".encode("ascii") + CRLF
