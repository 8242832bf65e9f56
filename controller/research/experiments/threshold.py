"""Section 3.3's rule for the empty-scoop threshold t_empty, as a pure function of calibration data.

A scoop is accepted when P_fill ≥ t_empty (`scoop_loop.classify`). For a powder, t "guarantees" the
minimum mass when every one of its calibration scoops at or above t weighed at least that mass.
t must lie inside every powder's observed P_fill range (else a powder would always read as empty).
Among those t, the rule maximises the number of guaranteed powders, then takes the smallest t.
When the ranges do not overlap the rule has no answer; with `allow_infeasible` the same mass
criterion is searched over the union of the ranges instead, and the choice says why it is a fallback.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from powderbot.drivers.errors import PowderbotError

MIN_MASS_MG = 20.0  # lower edge of the policy's optimal starting load, Section 3.3


class NoFeasibleThreshold(PowderbotError, ValueError):
    """The powders' P_fill ranges do not overlap, so no t_empty lies inside all of them (the CLI
    prints it as a one-line error with exit status 2)."""


@dataclass(frozen=True)
class ThresholdChoice:
    t_empty: float
    guaranteed: tuple[str, ...]  # powders for which every scoop with P_fill ≥ t_empty met the mass
    not_guaranteed: tuple[str, ...]
    feasible_range: tuple[float, float]  # [max of the minima, min of the maxima] of P_fill
    min_mass_mg: float
    infeasible: str = ""  # why no t lies inside every range (the fallback was used); "" when it does


def guarantees(samples: Sequence[tuple[float, float]], t: float, min_mass_mg: float) -> bool:
    """Every (P_fill, mass) sample accepted at threshold t carries at least `min_mass_mg`."""
    return all(mass >= min_mass_mg for p_fill, mass in samples if p_fill >= t)


def choose_t_empty(
    samples: Mapping[str, Sequence[tuple[float, float]]],
    min_mass_mg: float = MIN_MASS_MG,
    resolution: float = 1.0,
    allow_infeasible: bool = False,
) -> ThresholdChoice:
    """t_empty by Section 3.3's rule, searched on multiples of `resolution` (% fill).

    `samples` maps each powder to its (P_fill %, scooped mass mg) pairs. Disjoint ranges raise
    `NoFeasibleThreshold`, unless `allow_infeasible` (then: the fallback in the module docstring).
    """
    if not samples or any(len(v) == 0 for v in samples.values()):
        raise ValueError("every powder needs at least one (P_fill, mass) sample")
    if resolution <= 0:
        raise ValueError(f"resolution must be positive, got {resolution}")
    low = max(min(p for p, _ in pairs) for pairs in samples.values())
    high = min(max(p for p, _ in pairs) for pairs in samples.values())
    why = ""
    lo, hi = low, high
    if low > high:
        why = (
            f"no P_fill lies inside every powder's observed range: the highest minimum is {low:.2f} % "
            f"but the lowest maximum is {high:.2f} %"
        )
        if not allow_infeasible:
            raise NoFeasibleThreshold(why)
        lo = min(min(p for p, _ in pairs) for pairs in samples.values())
        hi = max(max(p for p, _ in pairs) for pairs in samples.values())
    first, last = math.ceil(lo / resolution - 1e-9), math.floor(hi / resolution + 1e-9)
    candidates = [k * resolution for k in range(first, last + 1)] or [lo]
    best: tuple[int, float] | None = None
    for t in candidates:
        count = sum(guarantees(pairs, t, min_mass_mg) for pairs in samples.values())
        if best is None or count > best[0]:  # strict: ties keep the smaller t
            best = (count, t)
    assert best is not None
    t_empty = round(best[1], 6)
    good = tuple(name for name, pairs in samples.items() if guarantees(pairs, t_empty, min_mass_mg))
    bad = tuple(name for name in samples if name not in good)
    return ThresholdChoice(t_empty, good, bad, (low, high), min_mass_mg, why)
