"""Sartorius SBI (Entris II and kin) as a sans-IO codec: command bytes out, typed reply lines in.

Reply lines are fixed width (shared/reference/hardware.md): a 16-character body
`sign, space, 8-character value, space, 3-character unit, CR LF`, optionally preceded by a
6-character ID (`N     `, `Stat  `) to make 22 characters. Checking the width is what lets the
parser reject a truncated line instead of reading a wrong value from it. A blank unit (or a `?` prefix,
on some firmware) means the reading is not stable.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from decimal import Decimal
from enum import StrEnum

from powderbot.drivers.balances.mass_units import from_mg, is_mass_unit, to_mg
from powderbot.drivers.errors import DeviceFault, ProtocolError, ScaleOverload, ScaleUnderload

DEVICE = "sartorius-sbi"
ESC = b"\x1b"
CRLF = b"\r\n"

BODY_CHARS = 14  # 16 with CR LF
IDENT_CHARS = 6
VALUE_CHARS = 8


class SbiCommand(StrEnum):
    """Command letters; each is sent as `ESC <letters> CR LF`."""

    PRINT = "P"
    TARE_ZERO = "T"  # tares with a load on the pan, zeroes without
    TARE = "U"  # the tare key
    ZERO = "V"  # the zero key
    MODEL = "x1_"
    SERIAL = "x2_"
    SOFTWARE = "x3_"
    SOFTWARE_2 = "x4_"


def encode(command: SbiCommand) -> bytes:
    """The bytes that send `command` (ESC and LF are optional to the balance; we always send both)."""
    return ESC + command.value.encode("ascii") + CRLF


@dataclass(frozen=True)
class SbiWeight:
    """A weight line. `unit` is as printed: empty when the balance left it blank (unstable)."""

    mass_mg: float
    stable: bool
    unit: str
    ident: str  # the 22-character line's ID field, stripped ("N", "G", …); "" on 16-character lines


@dataclass(frozen=True)
class SbiStatus:
    """A status line that is neither a weight nor a fault (e.g. `Stat Cal.Ext.` while adjusting)."""

    text: str


_ERROR_MODULE = re.compile(r"\b(APP|DIS|PRT|COMM|SYS)\.ERR\b", re.IGNORECASE)
_ERROR_CODE = re.compile(r"\bERR\s*(\d{1,3})\b", re.IGNORECASE)
_BODY = re.compile(r"(?P<sign>[+\- ]) *(?P<value>\d+\.?\d*|\.\d+)(?: (?P<unit>[A-Za-z]{1,3}))? *")
# One character short of the manual's width is accepted (the manual's own example is); a line cut
# inside its digits loses at least sign, space and a digit, so it still falls outside these lengths.
_BODY_LENGTHS = (BODY_CHARS - 1, BODY_CHARS)
_IDENTED_LENGTHS = tuple(IDENT_CHARS + n for n in _BODY_LENGTHS)
_IDENT = re.compile(r"[A-Za-z0-9 .?]*")


def _text(line: bytes, device: str) -> str:
    try:
        text = line.decode("ascii")
    except UnicodeDecodeError:
        raise ProtocolError(device, f"non-ASCII bytes in line {line!r}") from None
    text = text.rstrip("\r\n")
    if any(not 32 <= ord(ch) < 127 for ch in text):
        raise ProtocolError(device, f"control characters in line {line!r}")
    return text


def _special(text: str, line: bytes, device: str) -> SbiStatus | None:
    """Faults raise; a harmless status line is returned; a weight line gives None."""
    module = _ERROR_MODULE.search(text)
    if module:
        raise DeviceFault(device, f"balance reports {module.group(0).upper()} (line {line!r})")
    code = _ERROR_CODE.search(text)
    if code:
        raise DeviceFault(device, f"balance reports error {code.group(1)} (line {line!r})")
    words = text.split()
    if words and words[0].lower() == "stat":
        words = words[1:]
    elif len(words) != 1 or words[0].lower() not in ("high", "low"):
        return None
    state = " ".join(words)
    if state.lower() in ("high", "h"):
        raise ScaleOverload(device, f"overload: load above capacity (line {line!r})")
    if state.lower() in ("low", "l"):
        raise ScaleUnderload(device, f"underload: load below zero range, pan missing? (line {line!r})")
    return SbiStatus(state)


def parse_line(line: bytes, *, default_unit: str = "g", device: str = DEVICE) -> SbiWeight | SbiStatus:
    """Parse one reply line (with or without CR LF).

    `default_unit` converts unstable lines whose unit field is blank; pass the unit the balance
    displays. Raises ProtocolError for anything that is not a well-formed SBI line and
    DeviceFault (ScaleOverload, ScaleUnderload) for lines reporting a fault.
    """
    text = _text(line, device)
    status = _special(text, line, device)
    if status is not None:
        return status
    if text.startswith("?"):  # some firmware marks unstable lines with a leading `?`
        try:
            return _weight(text[1:], line, True, default_unit, device)
        except ProtocolError:
            pass  # the `?` may instead sit inside the ID field
    return _weight(text, line, False, default_unit, device)


def _weight(text: str, line: bytes, questioned: bool, default_unit: str, device: str) -> SbiWeight:
    if len(text) in _BODY_LENGTHS:
        ident, body = "", text
    elif len(text) in _IDENTED_LENGTHS:
        ident, body = text[:IDENT_CHARS], text[IDENT_CHARS:]
    else:
        raise ProtocolError(
            device, f"{len(line)}-byte line {line!r} is neither a 16- nor a 22-character line"
        )
    if not _IDENT.fullmatch(ident):
        raise ProtocolError(device, f"bad ID field {ident!r} in line {line!r}")
    if "?" in ident:
        questioned, ident = True, ident.replace("?", "")
    match = _BODY.fullmatch(body)
    if match is None:
        raise ProtocolError(device, f"malformed weight field in line {line!r}")
    sign, unit = match.group("sign"), match.group("unit") or ""
    if unit and not is_mass_unit(unit):
        raise ProtocolError(
            device, f"unit {unit!r} cannot be converted to mg; set the balance to g, mg or kg"
        )
    used_unit = unit or default_unit
    if not is_mass_unit(used_unit):
        raise ValueError(f"default_unit must be mg, g or kg, got {default_unit!r}")
    value = Decimal(match.group("value"))
    if sign == "-":
        value = -value
    return SbiWeight(
        to_mg(value, used_unit), stable=bool(unit) and not questioned, unit=unit, ident=ident.strip()
    )


def format_weight(
    mass_mg: float | Decimal,
    *,
    unit: str = "g",
    decimals: int = 3,
    stable: bool = True,
    ident: str | None = "N",
    question_mark: bool = False,
) -> bytes:
    """The line a balance prints for `mass_mg` (used by the emulator and the round-trip tests).

    `ident=None` gives a 16-character line; unstable lines get a blank unit, plus a `?` prefix
    when `question_mark` is set. Raises ValueError when the value does not fit 8 characters.
    """
    value = from_mg(mass_mg, unit, decimals)
    digits = f"{abs(value):.{decimals}f}"
    if len(digits) > VALUE_CHARS:
        raise ValueError(f"{value} {unit} does not fit the {VALUE_CHARS}-character SBI value field")
    sign = "-" if value < 0 else "+"
    body = f"{sign} {digits:>{VALUE_CHARS}} {(unit if stable else ''):<3}"
    head = "" if ident is None else f"{ident:<{IDENT_CHARS}}"[:IDENT_CHARS]
    prefix = "?" if question_mark and not stable else ""
    return (prefix + head + body).encode("ascii") + CRLF


def format_status(text: str) -> bytes:
    """A 22-character `Stat` line such as the balance prints for `High`, `Low` or `Cal.Ext.`."""
    return f"{'Stat':<{IDENT_CHARS}}{text:>{BODY_CHARS - 3}}   ".encode("ascii") + CRLF


def parse_text(line: bytes, *, device: str = DEVICE) -> str:
    """A free-text reply (model, serial number, software version), stripped; error lines raise."""
    text = _text(line, device)
    _special(text, line, device)
    return text.strip()
