"""Exact conversion between balance display units and milligrams, shared by the balance codecs.

Decimal arithmetic keeps a printed `123.56 g` exactly 123560 mg, so codec round trips are exact.
"""

from __future__ import annotations

from decimal import ROUND_HALF_EVEN, Decimal

MG_PER_UNIT: dict[str, Decimal] = {"mg": Decimal(1), "g": Decimal(1000), "kg": Decimal(1_000_000)}


def is_mass_unit(unit: str) -> bool:
    return unit in MG_PER_UNIT


def to_mg(value: Decimal, unit: str) -> float:
    """`value` in `unit` as float milligrams (never -0.0); KeyError for a unit not in MG_PER_UNIT."""
    return float(value * MG_PER_UNIT[unit]) + 0.0


def from_mg(mass_mg: float | Decimal, unit: str, decimals: int) -> Decimal:
    """`mass_mg` expressed in `unit`, rounded half-even to `decimals` places as a balance displays it."""
    exact = Decimal(str(mass_mg)) if isinstance(mass_mg, float) else Decimal(mass_mg)
    value = (exact / MG_PER_UNIT[unit]).quantize(Decimal(1).scaleb(-decimals), rounding=ROUND_HALF_EVEN)
    return value + Decimal(0)  # normalises -0 to 0
