"""Compare a command's recorded arguments with the ones the controller issues now, within tolerances.

The tolerance of a float follows the unit in its field name (house rule: units in names), so a
session recorded on another machine, where the last bits of a trigonometric result may differ,
still replays, while any real change of a decision does not:

| field name ends in | tolerance (absolute)     |
|--------------------|--------------------------|
| `_m`               | 1e-6 m (a micrometre)    |
| `_mm`              | 1e-3 mm                  |
| `_deg`             | 1e-4 deg                 |
| `_rad`             | 1e-6 rad                 |
| `_s`               | 1e-6 s                   |
| `_mg`              | 1e-6 mg                  |
| anything else      | 1e-9 relative + 1e-12    |

Integers, booleans, strings, type tags and list lengths must match exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

UNIT_TOLERANCES: tuple[tuple[str, float, str], ...] = (
    ("_mm", 1e-3, "mm"),
    ("_mg", 1e-6, "mg"),
    ("_m", 1e-6, "m"),
    ("_deg", 1e-4, "deg"),
    ("_rad", 1e-6, "rad"),
    ("_s", 1e-6, "s"),
)
DEFAULT_REL_TOL = 1e-9
DEFAULT_ABS_TOL = 1e-12


@dataclass(frozen=True)
class Difference:
    """The first place two encoded values disagree: a path like `waypoints[3].pose.pitch_deg`."""

    path: str
    expected: Any
    actual: Any
    tolerance: str = ""

    def describe(self) -> str:
        where = self.path or "(value)"
        tol = f" (tolerance {self.tolerance})" if self.tolerance else ""
        return f"{where}: expected {_short(self.expected)}, came {_short(self.actual)}{tol}"


def tolerance_for(key: str) -> tuple[float, str] | None:
    """The absolute tolerance and unit of a float field, or None for the default relative one."""
    for suffix, tol, unit in UNIT_TOLERANCES:
        if key.endswith(suffix):
            return tol, unit
    return None


def first_difference(expected: Any, actual: Any, path: str = "", key: str = "") -> Difference | None:
    """Walk two JSON trees in order; the first leaf or shape that differs, or None if they agree."""
    if isinstance(expected, dict) and isinstance(actual, dict):
        if expected.get("type") != actual.get("type"):
            return Difference(_join(path, "type"), expected.get("type"), actual.get("type"))
        for k in expected.keys() | actual.keys():
            if k not in actual or k not in expected:
                return Difference(_join(path, k), expected.get(k, "<absent>"), actual.get(k, "<absent>"))
        for k in expected:
            diff = first_difference(expected[k], actual[k], _join(path, k), k)
            if diff is not None:
                return diff
        return None
    if isinstance(expected, list) and isinstance(actual, list):
        if len(expected) != len(actual):
            return Difference(f"{path or '(list)'} length", len(expected), len(actual))
        for i, (e, a) in enumerate(zip(expected, actual, strict=True)):
            diff = first_difference(e, a, f"{path}[{i}]", key)
            if diff is not None:
                return diff
        return None
    if _is_number(expected) and _is_number(actual):
        return _compare_numbers(float(expected), float(actual), path, key)
    if type(expected) is not type(actual) or expected != actual:
        return Difference(path, expected, actual)
    return None


def _compare_numbers(expected: float, actual: float, path: str, key: str) -> Difference | None:
    if math.isnan(expected) and math.isnan(actual):
        return None
    unit = tolerance_for(key)
    if unit is not None:
        tol, name = unit
        if abs(expected - actual) <= tol:
            return None
        return Difference(path, expected, actual, f"{tol:g} {name}")
    if math.isclose(expected, actual, rel_tol=DEFAULT_REL_TOL, abs_tol=DEFAULT_ABS_TOL):
        return None
    return Difference(path, expected, actual, f"relative {DEFAULT_REL_TOL:g}")


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _short(value: Any, limit: int = 90) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 1] + "…"
