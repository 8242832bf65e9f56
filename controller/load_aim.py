"""A scoop judged by the load it carries, not by one global fill percentage (`[scoop] aim = "load"`).

The camera's P_fill grows with the powder's volume on the spoon until the heap hides its own growth;
the same percentage is three times the mass for sand as for flour. So the fill is turned into a
mass with the powder's bulk density and the lab's fill calibration, and the scoop is accepted when
that mass lies in the band of loads the dispensing policy doses best from (`models/load_bands.py`).
Pure functions, so the rule can be read and tested without a robot.
"""

from __future__ import annotations

from dataclasses import dataclass

from powderbot.controller.lab.config import ScoopConfig
from powderbot.controller.scoop_loop import ScoopVerdict
from powderbot.models.load_bands import LoadBand

MIN_LOAD_PER_DOSE = 1.25  # a load at least this × the dose: some powder always stays on the spoon
# A band narrower than this (hi / lo) is widened upward: a stroke's mass scatters by about ±20 % (packing
# and the planner's model), so a narrower band costs attempts for little accuracy.
MIN_BAND_RATIO = 1.6


@dataclass(frozen=True)
class AimedBand:
    """The band a job's scoops aim at, as the camera can judge it."""

    lo_mg: float
    hi_mg: float
    profile: str  # the dispensing profile the policy doses this band best at
    visible_max_mg: float  # above this mass the camera's reading saturates
    source: LoadBand

    @property
    def middle_mg(self) -> float:
        return float((self.lo_mg * self.hi_mg) ** 0.5)  # float ** float is typed Any (it may be complex)


def visible_max_mg(bulk_density_g_per_cm3: float, scoop: ScoopConfig) -> float:
    """The most mass whose fill is still below saturation (mg; g/cm³ = mg/mm³)."""
    return scoop.fill_saturation_percent / scoop.fill_percent_per_mm3 * bulk_density_g_per_cm3


def estimated_mass_mg(p_fill: float, bulk_density_g_per_cm3: float, scoop: ScoopConfig) -> float | None:
    """The spoon's load from its fill, or None once the reading is saturated (it says only "a lot")."""
    if p_fill >= scoop.fill_saturation_percent:
        return None
    return max(0.0, p_fill) / scoop.fill_percent_per_mm3 * bulk_density_g_per_cm3


def aimed_band(band: LoadBand, target_mg: float, bulk_density_g_per_cm3: float, scoop: ScoopConfig) -> AimedBand:
    """The policy's band, its top capped where the camera can still tell the mass, at least
    `MIN_BAND_RATIO` wide.

    A load must also exceed the dose: the band never starts below `MIN_LOAD_PER_DOSE` × the target.
    When the camera cannot see even the band's bottom, a saturated reading is taken as enough
    (`classify_load`)."""
    top = visible_max_mg(bulk_density_g_per_cm3, scoop)
    lo = max(band.lo_mg, target_mg * MIN_LOAD_PER_DOSE)
    hi = max(lo * MIN_BAND_RATIO, min(band.hi_mg, top))
    return AimedBand(lo, hi, band.profile, top, band)


def classify_load(mass_mg: float | None, band: AimedBand) -> ScoopVerdict:
    """UNDER below the band, OVER above it; a saturated reading is OVER unless the camera cannot
    see the band at all (then it is the best evidence of enough powder there is)."""
    if mass_mg is None:
        return ScoopVerdict.ACCEPTED if band.lo_mg >= band.visible_max_mg else ScoopVerdict.OVER
    if mass_mg < band.lo_mg:
        return ScoopVerdict.UNDER
    if mass_mg > band.hi_mg:
        return ScoopVerdict.OVER
    return ScoopVerdict.ACCEPTED


def load_estimate_mg(mass_mg: float | None, band: AimedBand, predicted_mg: float | None) -> float:
    """What the policy is told it carries: the fill's mass, else the planner's prediction, else the
    least a saturated reading implies."""
    if mass_mg is not None:
        return mass_mg
    if predicted_mg is not None:
        return max(predicted_mg, band.visible_max_mg)
    return band.visible_max_mg
