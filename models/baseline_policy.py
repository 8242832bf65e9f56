"""A scripted dispensing controller to measure the learned policy against (numpy-free, no model).

Proportional in the remaining mass: tilt up by the full step while far from the goal, hold the
pitch when close, and shake with an amplitude that shrinks with the remaining mass. It has no
notion of the powder, which is exactly what the policy has to beat.
"""

from __future__ import annotations

from dataclasses import dataclass

from powderbot.models import flip_actions as fa


@dataclass(frozen=True)
class ProportionalBaseline:
    """Maps (w, θ, w_goal) to the normalised action a ∈ [−1, 1]² like the policy does."""

    tilt_until_remaining_mg: float = 4.0  # keep inclining while more than this remains
    shake_gain_per_mg: float = 0.1  # fraction of the full shake per mg remaining

    def act(self, w_current_mg: float, pitch_deg: float, w_goal_mg: float) -> tuple[float, float]:
        remaining = w_goal_mg - w_current_mg
        if remaining <= fa.ERROR_THRESHOLD_MG:
            return (0.0, -1.0)  # hold still: Δθ = 0, no shake
        a1 = 1.0 if remaining > self.tilt_until_remaining_mg else 0.0
        share = min(1.0, self.shake_gain_per_mg * remaining)
        return (a1, 2.0 * share - 1.0)
