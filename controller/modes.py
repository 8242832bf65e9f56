"""The methods of Tables 2 and 3, selectable per job, and the product's own dual velocity."""

from __future__ import annotations

from enum import Enum
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the CLI offers the modes as choices before any lab file is loaded
    from powderbot.controller.lab.config import VelocityConfig
    from powderbot.drivers.protocols import DynamicsFactor


class Mode(Enum):
    # Adaptive scooping; the profile the policy doses this powder and load best at (the load band's),
    # or, aiming by fill, Section 3.4's rule.
    ADAPTIVE_DUAL = "adaptive-dual"
    ADAPTIVE_DUAL_PITCH = "adaptive-dual-pitch"  # adaptive scooping, slow below a 40° final pitch (Section 3.4)
    ADAPTIVE_HIGH = "adaptive-high"  # adaptive scooping, fast dispensing
    FIXED_HIGH = "fixed-high"  # θ = 40°, D = 15 mm, no correction; fast dispensing
    FIXED_LOW = "fixed-low"  # θ = 40°, D = 15 mm, no correction; slow dispensing

    @property
    def adaptive(self) -> bool:
        return self in (Mode.ADAPTIVE_DUAL, Mode.ADAPTIVE_DUAL_PITCH, Mode.ADAPTIVE_HIGH)

    @classmethod
    def parse(cls, text: str) -> Mode:
        try:
            return cls(text)
        except ValueError:
            known = ", ".join(m.value for m in cls)
            raise ValueError(f"unknown mode {text!r}; expected one of {known}") from None


def dispense_dynamics(
    mode: Mode, final_pitch_deg: float, velocity: VelocityConfig, band_profile: str | None = None
) -> tuple[str, DynamicsFactor]:
    """The dispensing profile: adaptive-dual takes the load band's (`band_profile`, the one the
    policy doses this powder and load best at) when there is one; Section 3.4's rule picks slow
    when the final scoop pitch is below the threshold."""
    if mode is Mode.ADAPTIVE_DUAL and band_profile is not None:
        name = band_profile
    elif mode in (Mode.ADAPTIVE_DUAL, Mode.ADAPTIVE_DUAL_PITCH):
        name = "slow" if final_pitch_deg < velocity.dual_threshold_pitch_deg else "fast"
    elif mode in (Mode.ADAPTIVE_HIGH, Mode.FIXED_HIGH):
        name = "fast"
    else:
        name = "slow"
    return name, velocity.factor(getattr(velocity, name))
