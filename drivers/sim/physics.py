"""Reduced-order, stochastic powder physics for the simulated lab (no hidden state, no I/O).

A particle simulation is far too slow to train or evaluate a policy on two CPU cores
(shared/reference/powder-physics.md), so the lab runs on these closed-form models instead:

- scooping: the blade keeps what its cavity and heap can hold at the stroke's pitch and depth, never
  more than the cavity plus a full heap at the powder's heap angle, with random packing and, for
  cohesive powders, lumps;
- dispensing: start/stop hysteresis around the angle of repose, avalanches when tilting,
  shake-driven release near the angle of repose, granular quanta and falling lumps, and a speed
  (dynamics factor) that makes free-flowing powders overrun.

Every constant is named below with its provenance: a measured property (Table 1, the spatula), a fit
to the offline LIGGGHTS DEM (`drivers/sim/dem_data`), or a stated assumption. The paper's results
(Fig. 3–5, Tables 2–3) are never a target. `docs/simulation.md` gives the formulas and residuals.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from powderbot.drivers.lab.materials import Material
from powderbot.drivers.sim import spatula

# The spatula (drivers/sim/spatula.py, measured): the heap stands on the rim's outline, the cavity
# below it holds ≈ 66 mm³. BLADE_* is the outline (camera, wall check, microphone).
BLADE_LENGTH_MM = spatula.OUTER_LENGTH_MM
BLADE_WIDTH_MM = spatula.OUTER_WIDTH_MM
# Cohesive powders stand steeper than their angle of repose when lifted out of a bed (assumption).
COHESIVE_HEAP_EXTRA_DEG = 8.0
# Depth below the surface at the central scoop (D = 15 mm from a point A 3 mm above the surface).
REFERENCE_PENETRATION_MM = 12.0
REFERENCE_CHORD_MM = 22.4  # submerged chord of the central stroke (L = 25 mm)
# The geometric bound (docs/simulation.md, Scooping): a blade leaves the bed with at most its cavity
# plus a heap on its outline at the heap angle φ. A flat stroke deep enough fills it to the bound
# (CARRY_FILL = 1, geometry); a shallower one loads a lower heap, (d / DEPTH_FULL_HEAP_MM)^p of it.
CARRY_FILL = 1.0  # geometry: the most a level blade carries is its cavity plus a full heap
DEPTH_FULL_HEAP_MM = 14.0  # assumption (range 10–20 mm): penetration that loads a full heap
PENETRATION_EXPONENT = 0.8  # assumption (range 0.3–1.5): the DEM's depth trend is within its granularity
# DEM fits (drivers/sim/dem_data/scoop.csv, `powderbot sim dem compare`; docs/simulation.md, Scooping):
# the share of the load lost per degree of pitch above 20° falls linearly with the angle of repose
# (least squares over the seven powders' θ grids, both seeds, each relative to its own 20° load, so the
# fit holds whatever the DEM's level; residuals ≤ 0.22 %/°).
PITCH_SHEDDING_PER_DEG_AT_ZERO_AOR = 0.01746  # compare.fit_pitch_shedding
PITCH_SHEDDING_DROP_PER_AOR_DEG = 0.000248
PITCH_SHEDDING_FROM_DEG = 20.0  # the grid's lowest pitch: a flatter stroke keeps everything
# Packing of the retained powder (powder-physics: η ≈ 0.6–1.0).
PACKING_MEAN, PACKING_SD = 0.82, 0.08
LUMP_SIZE_SIGMA = 0.5  # log-normal spread of lump masses

# Dispensing.
BOWL_HOLD_EXTRA_DEG = 35.0  # the bowl keeps its layer until well past the angle of repose
SHAKE_RELEASE_FULL = 0.30  # most of the load a full 15.4 mm shake can release, well past onset
SHAKE_MAX_MM = 1000.0 / 65.0
# A full 15.4 mm shake at the reference velocity peaks at about 0.5 g (ω ≈ 17.8 rad/s, a period
# of about 0.35 s); ω scales with the velocity factor, so the fast profile shakes about 2.5× harder.
SHAKE_OMEGA_REF_RAD_S = 17.8
SHAKE_MARGIN_SCALE_DEG = 8.0  # how quickly release saturates past the onset tilt
REFERENCE_VELOCITY = 0.25  # dynamics factor of the authors' default profile
SPEED_OVERRUN_GAIN = 0.6  # extra release of free-flowing powder per unit of relative speed
LUMP_FALL_TILT_MARGIN_DEG = 6.0


@dataclass(frozen=True)
class DispenseParams:
    """The dispensing physics' uncertain constants, in one record the world and training share.

    The defaults are the module constants above (today's behaviour). Training's domain
    randomisation (`controller/research/training/worlds.py`) draws other values within physical ranges; the
    per-powder hysteresis and flow unit are scaled, so a randomised world keeps each powder's order.
    """

    hysteresis_scale: float = 1.0  # × the material's start/stop hysteresis
    flow_unit_scale: float = 1.0  # × the mass of a grain/agglomerate (`Material.flow_unit_mg`)
    shake_release_full: float = SHAKE_RELEASE_FULL
    speed_overrun_gain: float = SPEED_OVERRUN_GAIN
    bowl_hold_extra_deg: float = BOWL_HOLD_EXTRA_DEG
    shake_margin_scale_deg: float = SHAKE_MARGIN_SCALE_DEG
    lump_fall_tilt_margin_deg: float = LUMP_FALL_TILT_MARGIN_DEG
    packing_mean: float = PACKING_MEAN
    packing_sd: float = PACKING_SD
    # World knobs for what no fit pins down: the true load of a real spoon is uncertain by about 5×
    # (docs/simulation.md), and so is the strength of the release law. 1.0 = the fitted model.
    carry_scale: float = 1.0  # × what a stroke carries out of the bed (and what the level spoon holds)
    release_scale: float = 1.0  # × every release: a tilt's avalanche and a shake's share

    def __post_init__(self) -> None:
        for name in ("hysteresis_scale", "flow_unit_scale", "shake_release_full", "shake_margin_scale_deg",
                     "carry_scale", "release_scale"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"DispenseParams.{name} must be > 0, got {getattr(self, name)}")
        if self.speed_overrun_gain < 0.0 or self.packing_sd < 0.0:
            raise ValueError("DispenseParams: speed_overrun_gain and packing_sd must be ≥ 0")
        if not 0.0 < self.packing_mean <= 1.0:
            raise ValueError(f"DispenseParams.packing_mean must lie in (0, 1], got {self.packing_mean}")


DEFAULT_DISPENSE_PARAMS = DispenseParams()


@dataclass(frozen=True)
class StrokeGeometry:
    """What the executed path did relative to the powder surface."""

    pitch_deg: float  # mean tool pitch while under the surface
    penetration_mm: float  # deepest point below the surface
    chord_mm: float  # horizontal length travelled under the surface


@dataclass
class SpoonLoad:
    """The powder on the spatula: bulk volume of free powder plus discrete lumps (mg each)."""

    powder_mm3: float = 0.0
    lumps_mg: list[float] = field(default_factory=list)

    def mass_mg(self, material: Material) -> float:
        return self.powder_mm3 * material.density_mg_per_mm3 + sum(self.lumps_mg)

    def volume_mm3(self, material: Material) -> float:
        return self.powder_mm3 + sum(self.lumps_mg) / material.density_mg_per_mm3

    def copy(self) -> SpoonLoad:
        return SpoonLoad(self.powder_mm3, list(self.lumps_mg))


def heap_angle_deg(material: Material) -> float:
    return material.angle_of_repose_deg + COHESIVE_HEAP_EXTRA_DEG * material.cohesion


def bowl_volume_mm3() -> float:
    """The cavity under the rim (measured spatula, about 66 mm³)."""
    return spatula.cavity_volume_mm3()


def heap_volume_mm3(angle_deg: float) -> float:
    """Heap on the rim's outline at a slope angle: V ≈ ℓ·w²·tan θ / 4 (powder-physics notes)."""
    return BLADE_LENGTH_MM * BLADE_WIDTH_MM**2 * math.tan(math.radians(angle_deg)) / 4.0


def swept_volume_mm3(stroke: StrokeGeometry) -> float:
    """Powder the blade passes through: a parabolic segment (⅔·chord·depth) times the blade width."""
    return BLADE_WIDTH_MM * (2.0 / 3.0) * stroke.chord_mm * stroke.penetration_mm


def pitch_shedding_per_deg(material: Material) -> float:
    """Share of the load lost per degree of stroke pitch above 20° (DEM fit): free-flowing powder
    slides off a steeper blade before the lift levels it, cohesive powder holds on."""
    aor = material.angle_of_repose_deg
    return max(0.0, PITCH_SHEDDING_PER_DEG_AT_ZERO_AOR - PITCH_SHEDDING_DROP_PER_AOR_DEG * aor)


def pitch_retention(material: Material, pitch_deg: float) -> float:
    """What a stroke at pitch θ keeps of what a flat one would: 1 − σ·(θ − 20°), within [0, 1].

    The DEM (the controller's own stroke, which levels the blade on the way up) keeps 49–78 % of
    the 20° load at 60°, with no collapse at the heap angle; the earlier geometric drainage past φ
    (ADR 0010) is replaced by this fit.
    """
    lost = pitch_shedding_per_deg(material) * (pitch_deg - PITCH_SHEDDING_FROM_DEG)
    return min(1.0, max(0.0, 1.0 - lost))


def carry_bound_mm3(material: Material, params: DispenseParams = DEFAULT_DISPENSE_PARAMS) -> float:
    """The most a blade can hold level: its cavity plus a heap on its outline at the heap angle φ.

    No stroke carries more (`holding_volume_mm3`, `scoop`), and a level spoon holds exactly this
    (`dispense_capacity_mm3`). `params.carry_scale` scales it for a held-out world.
    """
    return params.carry_scale * (bowl_volume_mm3() + heap_volume_mm3(heap_angle_deg(material)))


def heap_share(penetration_mm: float) -> float:
    """Share of the full heap a stroke this deep loads: (d / d_full)^p, at most 1 (an assumption)."""
    if penetration_mm <= 0.0:
        return 0.0
    return min(1.0, (penetration_mm / DEPTH_FULL_HEAP_MM) ** PENETRATION_EXPONENT)


def holding_volume_mm3(
    material: Material, stroke: StrokeGeometry, params: DispenseParams = DEFAULT_DISPENSE_PARAMS
) -> float:
    """What the blade can carry out of the bed at this pitch and depth: at most `carry_bound_mm3`.

    Cavity plus the share of the heap this depth loads (a deeper stroke loads a taller heap, up to
    the full one at φ), times the fill a flat stroke reaches (1: geometry), times the pitch retention.
    """
    level = bowl_volume_mm3() + heap_volume_mm3(heap_angle_deg(material)) * heap_share(stroke.penetration_mm)
    return CARRY_FILL * params.carry_scale * level * pitch_retention(material, stroke.pitch_deg)


def heap_retained_fraction(material: Material, tilt_deg: float) -> float:
    """Share of the level heap that stands on a blade tilted by β: 1 − sin²β / sin²φ.

    The largest triangle with both flanks at the heap angle φ to the horizontal on a blade tilted
    by β has base angles φ + β and φ − β; its area relative to the level heap is 1 − sin²β / sin²φ,
    so a small tilt sheds little and nothing stays once β reaches φ.
    """
    beta = math.radians(max(0.0, min(tilt_deg, 89.0)))
    phi = math.radians(heap_angle_deg(material))
    return max(0.0, 1.0 - (math.sin(beta) / math.sin(phi)) ** 2)


def expected_scoop_volume_mm3(
    material: Material, stroke: StrokeGeometry, params: DispenseParams = DEFAULT_DISPENSE_PARAMS
) -> float:
    """Mean retained bulk volume of powder (without lumps or packing noise)."""
    if stroke.penetration_mm <= 0.0 or stroke.chord_mm <= 0.0:
        return 0.0
    hold = holding_volume_mm3(material, stroke, params)
    swept = swept_volume_mm3(stroke)
    # Saturating: a shallow stroke fills the blade only partly, a full one up to what it holds.
    retained = hold * (1.0 - math.exp(-swept / max(hold, 1e-9)))
    shedding = math.exp(-material.stroke_shedding_per_mm * (stroke.chord_mm - REFERENCE_CHORD_MM))
    return retained * shedding


def expected_lump_count(material: Material, stroke: StrokeGeometry) -> float:
    """Lumps caught per scoop: cohesive powders at shallow pitch and depth catch the most."""
    if stroke.penetration_mm <= 0.0 or material.lump_rate <= 0.0:
        return 0.0
    pitch_term = max(0.0, 1.0 - math.sin(math.radians(stroke.pitch_deg))) / (1.0 - math.sin(math.radians(40.0)))
    depth_term = stroke.penetration_mm / REFERENCE_PENETRATION_MM
    return material.lump_rate * pitch_term**2 * depth_term


def scoop(
    material: Material,
    stroke: StrokeGeometry,
    rng: np.random.Generator,
    params: DispenseParams = DEFAULT_DISPENSE_PARAMS,
) -> SpoonLoad:
    """One stochastic scoop: packing noise on the retained volume, Poisson lumps of log-normal mass.

    Lumps sit on the blade too: one that would take the load past `carry_bound_mm3` is not carried.
    """
    volume = expected_scoop_volume_mm3(material, stroke, params)
    packing = float(np.clip(rng.normal(params.packing_mean, params.packing_sd), 0.6, 1.0))
    powder = volume * packing
    n_lumps = int(rng.poisson(expected_lump_count(material, stroke)))
    room = carry_bound_mm3(material, params) - powder
    lumps = []
    for m in _lognormal(rng, material.lump_mass_mg, LUMP_SIZE_SIGMA, n_lumps):
        v = float(m) / material.density_mg_per_mm3
        if v <= room:
            lumps.append(float(m))
            room -= v
    return SpoonLoad(powder_mm3=powder, lumps_mg=lumps)


def _lognormal(rng: np.random.Generator, mean: float, sigma: float, n: int) -> np.ndarray:
    mu = math.log(max(mean, 1e-9)) - sigma**2 / 2.0
    return rng.lognormal(mu, sigma, size=n)


def quantised_release(mass_mg: float, unit_mg: float, rng: np.random.Generator) -> float:
    """Powder leaves as a compound Poisson sum of grains or agglomerates (powder-physics notes)."""
    if mass_mg <= 0.0:
        return 0.0
    n = int(rng.poisson(mass_mg / unit_mg))
    if n == 0:
        return 0.0
    if n > 400:  # central-limit shortcut: same mean and variance, much cheaper
        sd = math.sqrt(n) * unit_mg * math.sqrt(math.exp(0.3**2))
        return max(0.0, float(rng.normal(n * unit_mg, sd)))
    return float(_lognormal(rng, unit_mg, 0.3, n).sum())


def dispense_capacity_mm3(
    material: Material, tilt_deg: float, params: DispenseParams = DEFAULT_DISPENSE_PARAMS
) -> float:
    """Bulk volume the spoon retains at a tip-down tilt β: what stands above the cavity plus the cavity's layer.

    Level, the spoon holds the most any stroke carries out of the bed (`carry_bound_mm3`): the
    DEM's spoon keeps its load through the first small tilts of its tilt/shake episodes. Everything
    above the cavity sheds as a heap does (`heap_retained_fraction`, gone once β reaches φ); the
    cavity itself never holds more than its geometry and drains as tan β approaches tan of the
    bowl's holding angle.
    """
    beta = math.radians(max(0.0, min(tilt_deg, 89.0)))
    cavity = bowl_volume_mm3()
    level = carry_bound_mm3(material, params)
    above = max(0.0, level - cavity)
    bowl_angle = math.radians(min(material.angle_of_repose_deg + params.bowl_hold_extra_deg, 89.0))
    in_cavity = cavity * max(0.0, 1.0 - math.tan(beta) / math.tan(bowl_angle))
    return in_cavity + above * heap_retained_fraction(material, tilt_deg)


def speed_overrun(material: Material, velocity: float, params: DispenseParams = DEFAULT_DISPENSE_PARAMS) -> float:
    """Fraction by which a fast motion over-releases a free-flowing powder (inertia of the flow)."""
    relative = max(0.0, velocity / REFERENCE_VELOCITY - 1.0)
    return params.speed_overrun_gain * relative * (1.0 - material.cohesion)


def shake_acceleration_g(amplitude_mm: float, velocity: float) -> float:
    """Peak acceleration of the shake, in g: A·ω², with ω proportional to the velocity factor."""
    omega = SHAKE_OMEGA_REF_RAD_S * velocity / REFERENCE_VELOCITY
    return amplitude_mm / 1000.0 * omega**2 / 9.81


def shake_onset_deg(material: Material, amplitude_mm: float, velocity: float) -> float:
    """Tilt above which a shake moves the powder: a sliding layer yields when the pulse's
    acceleration exceeds g·tan(φ − β) (powder-physics notes), i.e. β > φ − atan(a/g)."""
    a_g = shake_acceleration_g(amplitude_mm, velocity)
    return heap_angle_deg(material) - math.degrees(math.atan(a_g))


@dataclass
class DispenseModel:
    """The spoon over the vial: tilt it and shake it, powder falls. Synchronous and pure-Python fast.

    `tilt_deg` is the tool pitch (tip down). Returns of `tilt_to` and `shake` are the mg that fell.
    `params` holds the uncertain constants (defaults: the module constants).
    """

    material: Material
    load: SpoonLoad
    tilt_deg: float
    rng: np.random.Generator
    params: DispenseParams = DEFAULT_DISPENSE_PARAMS

    def spoon_mass_mg(self) -> float:
        return self.load.mass_mg(self.material)

    def tilt_to(self, tilt_deg: float, velocity: float) -> float:
        """Avalanche when the load exceeds what the new tilt holds plus the start/stop hysteresis."""
        m, p = self.material, self.params
        rho = m.density_mg_per_mm3
        previous, self.tilt_deg = self.tilt_deg, tilt_deg
        released = 0.0
        hold_start = dispense_capacity_mm3(m, tilt_deg - m.hysteresis_deg * p.hysteresis_scale, p)
        if tilt_deg > previous and self.load.powder_mm3 > hold_start:
            stop = dispense_capacity_mm3(m, tilt_deg, p)
            excess = (self.load.powder_mm3 - stop) * (1.0 + speed_overrun(m, velocity, p)) * p.release_scale
            released += self._release_powder(excess * rho)
        released += self._release_lumps(shaking=0.0)
        return released

    def shake(self, amplitude_mm: float, velocity: float) -> float:
        """A back-and-forth pulse along the tool axis; powder yields where the pulse's acceleration
        beats the slope that still holds it (`shake_onset_deg`). A larger amplitude or a faster
        motion shakes harder, so it mobilises powder at a lower tilt and releases more of it."""
        m = self.material
        if amplitude_mm <= 0.0:
            return 0.0
        amplitude_mm = min(amplitude_mm, SHAKE_MAX_MM)
        margin = self.tilt_deg - shake_onset_deg(m, amplitude_mm, velocity)
        mobilised = 1.0 - math.exp(-max(0.0, margin) / self.params.shake_margin_scale_deg)
        p = self.params
        share = min(1.0, p.shake_release_full * p.release_scale * (amplitude_mm / SHAKE_MAX_MM) * mobilised)
        expected = self.load.powder_mm3 * m.density_mg_per_mm3 * share
        released = self._release_powder(expected)
        released += self._release_lumps(shaking=amplitude_mm / SHAKE_MAX_MM)
        return released

    def _release_powder(self, expected_mg: float) -> float:
        available = self.load.powder_mm3 * self.material.density_mg_per_mm3
        unit = self.material.flow_unit_mg * self.params.flow_unit_scale
        out = min(available, quantised_release(min(expected_mg, available), unit, self.rng))
        self.load.powder_mm3 = max(0.0, self.load.powder_mm3 - out / self.material.density_mg_per_mm3)
        return out

    def _release_lumps(self, shaking: float) -> float:
        """A lump rolls off once the tilt nears the heap angle, sooner when shaken."""
        if not self.load.lumps_mg:
            return 0.0
        threshold = heap_angle_deg(self.material) - self.params.lump_fall_tilt_margin_deg - 20.0 * shaking
        p = 1.0 / (1.0 + math.exp(-(self.tilt_deg - threshold) / 3.0))
        kept, fell = [], 0.0
        for lump in self.load.lumps_mg:
            if self.rng.random() < p * 0.5:
                fell += lump
            else:
                kept.append(lump)
        self.load.lumps_mg = kept
        return fell


# What the rendered camera reports (drivers/sim/render.py through models/fill.py, measured for the
# seven powders at 20–250 mm³ on the spoon, default light): P_fill rises about linearly, 0.19–0.22 %
# per mm³ (the cavity hides the first of the load, the heap shows the rest), and saturates at
# 27.5 % (SiO₂, a low heap) to 40 % (flour, a steep one). Training and policy evaluation use this
# proxy where the camera is not rendered; the lab itself always renders.
FILL_PERCENT_PER_MM3 = 0.21
FILL_MAX_PERCENT = 40.0


def fill_fraction_percent(volume_mm3: float) -> float:
    """Share of the spoon ROI the camera sees covered by `volume_mm3` of powder (the fit above).

    Because it is a volume, a light powder looks fuller than a dense one of the same mass: the
    bulk-density sensitivity the paper warns about (Section 3.3).
    """
    if volume_mm3 <= 0.0:
        return 0.0
    return min(FILL_MAX_PERCENT, FILL_PERCENT_PER_MM3 * volume_mm3)
