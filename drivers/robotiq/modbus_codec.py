"""Robotiq 2F-85 register codec (sans-IO): command registers out, status registers in.

Layout from the 2F-85 manual (hardware.md): three output registers at 0x03E8 carry the action
byte, rPR, rSP and rFR; three input registers at 0x07D0 carry status, faults, gPR, gPO and gCU.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum

OUTPUT_ADDRESS = 0x03E8
INPUT_ADDRESS = 0x07D0
REGISTER_COUNT = 3

R_ACT = 0x01  # activate
R_GTO = 0x08  # go to the requested position
R_ATR = 0x10  # automatic release
R_ARD = 0x20  # automatic release direction (1 = open)

STA_RESET, STA_ACTIVATING, STA_ACTIVATED = 0, 1, 3


class FaultSeverity(Enum):
    NONE = "none"
    PRIORITY = "priority"  # an action is requested that needs activation first, etc.
    MINOR = "minor"  # clears by itself (temperature, communication)
    MAJOR = "major"  # needs a reset: clear rACT, then a new rising edge
    UNKNOWN = "unknown"


_FAULTS = {
    0x05: (FaultSeverity.PRIORITY, "action delayed: activation must complete first"),
    0x07: (FaultSeverity.PRIORITY, "activation bit must be set before any action"),
    0x08: (FaultSeverity.MINOR, "maximum operating temperature exceeded"),
    0x09: (FaultSeverity.MINOR, "no communication for at least 1 s"),
    0x0A: (FaultSeverity.MAJOR, "under minimum operating voltage"),
    0x0B: (FaultSeverity.MAJOR, "automatic release in progress"),
    0x0C: (FaultSeverity.MAJOR, "internal fault"),
    0x0D: (FaultSeverity.MAJOR, "activation fault"),
    0x0E: (FaultSeverity.MAJOR, "overcurrent triggered"),
    0x0F: (FaultSeverity.MAJOR, "automatic release completed"),
}


def classify_fault(g_flt: int) -> FaultSeverity:
    """Severity of a gFLT code: what the driver must do about it."""
    if g_flt == 0:
        return FaultSeverity.NONE
    return _FAULTS.get(g_flt, (FaultSeverity.UNKNOWN, ""))[0]


def describe_fault(g_flt: int) -> str:
    """The manual's words for a gFLT code (0: "no fault")."""
    if g_flt == 0:
        return "no fault"
    return _FAULTS.get(g_flt, (FaultSeverity.UNKNOWN, f"unknown fault 0x{g_flt:02X}"))[1]


def _byte(name: str, value: int) -> int:
    if not 0 <= value <= 255:
        raise ValueError(f"{name} must be 0..255, got {value}")
    return value


def pack_command(
    *,
    activate: bool,
    go_to: bool = False,
    position: int = 0,
    speed: int = 255,
    force: int = 255,
    auto_release: bool = False,
    release_open: bool = False,
) -> list[int]:
    """The three output registers: [action << 8, rPR, rSP << 8 | rFR]."""
    action = (
        (R_ACT if activate else 0)
        | (R_GTO if go_to else 0)
        | (R_ATR if auto_release else 0)
        | (R_ARD if release_open else 0)
    )
    return [action << 8, _byte("position", position), (_byte("speed", speed) << 8) | _byte("force", force)]


CLEAR = (0, 0, 0)


@dataclass(frozen=True)
class RobotiqStatus:
    """Decoded input registers (names as in the manual)."""

    g_act: bool
    g_gto: bool
    g_sta: int
    g_obj: int
    g_flt: int
    k_flt: int
    g_pr: int
    g_po: int
    g_cu: int  # ×10 mA

    @property
    def activated(self) -> bool:
        return self.g_sta == STA_ACTIVATED

    @property
    def current_ma(self) -> int:
        return self.g_cu * 10

    @property
    def severity(self) -> FaultSeverity:
        return classify_fault(self.g_flt)


def decode_status(registers: Sequence[int]) -> RobotiqStatus:
    """Decode the three input registers; raises ValueError on a wrong count or out-of-range value."""
    if len(registers) != REGISTER_COUNT or any(not 0 <= r <= 0xFFFF for r in registers):
        raise ValueError(f"expected 3 16-bit registers, got {list(registers)}")
    status = registers[0] >> 8
    fault = registers[1] >> 8
    return RobotiqStatus(
        g_act=bool(status & 0x01),
        g_gto=bool(status & 0x08),
        g_sta=(status >> 4) & 0x03,
        g_obj=(status >> 6) & 0x03,
        g_flt=fault & 0x0F,
        k_flt=fault >> 4,
        g_pr=registers[1] & 0xFF,
        g_po=registers[2] >> 8,
        g_cu=registers[2] & 0xFF,
    )


def encode_status(s: RobotiqStatus) -> list[int]:
    """Inverse of `decode_status` (for the emulator and round-trip tests)."""
    status = (s.g_obj << 6) | (s.g_sta << 4) | (0x08 if s.g_gto else 0) | (0x01 if s.g_act else 0)
    fault = (s.k_flt << 4) | s.g_flt
    return [status << 8, (fault << 8) | s.g_pr, (s.g_po << 8) | s.g_cu]
