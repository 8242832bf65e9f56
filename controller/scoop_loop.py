"""Algorithm 2, lines 1–23: the scoop-correction decisions, as a pure function.

The controller executes the scoop and measures P_fill; this module only says what to do next,
so the rule can be read against the paper line by line and tested without a robot.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

from powderbot.controller.lab.config import ScoopConfig


class ScoopVerdict(Enum):
    ACCEPTED = "accepted"  # t_empty ≤ P_fill ≤ t_clumps: go and dispense
    UNDER = "under"  # P_fill < t_empty: more aggressive (lower θ, else deeper D)
    OVER = "over"  # P_fill > t_clumps: less aggressive (higher θ, else shallower D)


@dataclass(frozen=True)
class ScoopParams:
    pitch_deg: float
    depth_mm: float

    def within(self, config: ScoopConfig) -> bool:
        """Algorithm 2 line 3: the loop runs while D stays within [D_min, D_max]."""
        return config.depth_min_mm - 1e-9 <= self.depth_mm <= config.depth_max_mm + 1e-9


def initial_params(config: ScoopConfig) -> ScoopParams:
    return ScoopParams(config.pitch_init_deg, config.depth_init_mm)


def classify(p_fill: float, t_empty: float, t_clumps: float) -> ScoopVerdict:
    """Algorithm 2's reading of P_fill (%): under-scoop below t_empty, over-scoop above t_clumps."""
    if p_fill < t_empty:
        return ScoopVerdict.UNDER
    if p_fill > t_clumps:
        return ScoopVerdict.OVER
    return ScoopVerdict.ACCEPTED


def corrected(params: ScoopParams, verdict: ScoopVerdict, config: ScoopConfig) -> ScoopParams:
    """Lines 6–19: change θ by Δθ, or D by ΔD once θ would leave [θ_min, θ_max]."""
    if verdict is ScoopVerdict.UNDER:
        pitch = params.pitch_deg - config.pitch_step_deg
        if pitch < config.pitch_min_deg - 1e-9:
            return ScoopParams(params.pitch_deg, params.depth_mm + config.depth_step_mm)
        return ScoopParams(pitch, params.depth_mm)
    if verdict is ScoopVerdict.OVER:
        pitch = params.pitch_deg + config.pitch_step_deg
        if pitch > config.pitch_max_deg + 1e-9:
            return ScoopParams(params.pitch_deg, params.depth_mm - config.depth_step_mm)
        return ScoopParams(pitch, params.depth_mm)
    return params


def is_most_aggressive(params: ScoopParams, config: ScoopConfig) -> bool:
    """θ at its minimum and D at its maximum: nothing left to try for an empty scoop."""
    return params.pitch_deg <= config.pitch_min_deg + 1e-9 and params.depth_mm >= config.depth_max_mm - 1e-9


def carries_share(mass_mg: float, need_mg: float, fraction: float) -> bool:
    """A scoop that carries at least `fraction` of the dose still needed is worth dispensing even when
    it is short of it (the vial is topped up); less, and the strokes only move powder about."""
    return mass_mg >= fraction * need_mg


def limit_unders(count: int, at_limit: bool, verdict: ScoopVerdict, confirmations: int) -> tuple[int, bool]:
    """The planner's largest stroke under-scooping, counted in a row: the container is judged empty
    only after `confirmations` of them, so one misread fill on a carved bed is not a depletion."""
    count = count + 1 if at_limit and verdict is ScoopVerdict.UNDER else 0
    return count, count >= confirmations


def floor_overs(count: int, at_floor: bool, verdict: ScoopVerdict, confirmations: int) -> tuple[int, bool]:
    """Over-scoops with the load goal already at the band's low end, counted in a row. The goal goes
    no lower, so after `confirmations` of them the bed offers no smaller stroke and the over-scoop is
    dispensed (as Algorithm 2 dispenses one at its limit); one retry first, because a reading on a
    carved bed is noisy and the next plan may start elsewhere."""
    count = count + 1 if at_floor and verdict is ScoopVerdict.OVER else 0
    return count, count >= confirmations
