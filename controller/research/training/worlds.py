"""The worlds a dispensing policy is trained and judged in: nominal, randomised, held out.

A world is the dispensing physics' uncertain constants (`physics.DispenseParams`) plus the balance
as the policy reads it (`SensorParams`). The powder itself is randomised separately
(`domain.random_material`: AoR, density, size). Defined once here so that training, evaluation,
the report and the tests use the same numbers.

- `NOMINAL`: today's constants and the default sim balance (Entris II, 0.1 mg): the world the
  shipped model was trained in, and the one `tests/controller/research/training/test_policy_accuracy.py` measures.
- `DR_RANGES` / `sample_world`: domain randomisation for training, each range with its reason.
- `HELD_OUT`: parameter sets outside the training ranges (each one lies beyond a bound of
  `DR_RANGES` in at least one parameter and is never drawn in training;
  `tests/controller/research/training/test_worlds.py`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from powderbot.drivers.settings import SIM_SCALE_MODELS, SimScaleSettings
from powderbot.drivers.sim import physics


@dataclass(frozen=True)
class SensorParams:
    """The settled balance reading as the policy sees it.

    reading = quantise(true + offset − settle_lag · last step + N(0, noise), readability), where the
    offset (zero drift since the tare) is drawn once per episode from N(0, zero_offset_sd_mg) and
    `settle_lag` is the share of the last load step the reading has not yet shown (read at the
    stability flag rather than fully settled).
    """

    readability_mg: float = 0.1
    noise_mg: float = 0.03
    settle_lag: float = 0.0
    zero_offset_sd_mg: float = 0.0

    def __post_init__(self) -> None:
        if not self.readability_mg > 0.0:
            raise ValueError(f"readability must be > 0, got {self.readability_mg}")
        if self.noise_mg < 0.0 or self.zero_offset_sd_mg < 0.0:
            raise ValueError("noise and zero-offset σ must be ≥ 0")
        if not 0.0 <= self.settle_lag < 1.0:
            raise ValueError(f"settle_lag must lie in [0, 1), got {self.settle_lag}")

    @classmethod
    def from_settings(cls, scale: SimScaleSettings) -> SensorParams:
        """The episode's historical reading: the sim balance's readability and draft noise, nothing else."""
        return cls(readability_mg=scale.readability_mg, noise_mg=scale.noise_mg)


@dataclass(frozen=True)
class World:
    name: str
    dispense: physics.DispenseParams = field(default_factory=physics.DispenseParams)
    sensor: SensorParams = field(default_factory=lambda: SensorParams.from_settings(SimScaleSettings()))
    description: str = ""


NOMINAL = World("nominal", description="today's constants, Entris II 0.1 mg balance (the training world)")


@dataclass(frozen=True)
class Range:
    lo: float
    hi: float
    reason: str
    log: bool = False  # log-uniform (for multiplicative uncertainty)

    def draw(self, rng: np.random.Generator) -> float:
        if self.log:
            return float(math.exp(rng.uniform(math.log(self.lo), math.log(self.hi))))
        return float(rng.uniform(self.lo, self.hi))

    def contains(self, value: float) -> bool:
        return self.lo <= value <= self.hi


# Dispensing physics (fields of physics.DispenseParams). Every default of physics.py lies inside.
DR_RANGES: dict[str, Range] = {
    "hysteresis_scale": Range(
        0.7, 1.4, "the start/stop hysteresis 2° + 8°·c is a formula, not a measurement; ±30–40 % of a few degrees"
    ),
    "flow_unit_scale": Range(
        0.6,
        1.6,
        "agglomerate size shifts with humidity and compaction; ±17 % in diameter is ±60 % in mass (cube)",
        log=True,
    ),
    "shake_release_full": Range(
        0.22, 0.40, "the 0.30 share a full shake releases is invented (physics.py); about ±30 %"
    ),
    "speed_overrun_gain": Range(0.4, 0.8, "the 0.6 overrun per unit of relative speed is invented; ±33 %"),
    "shake_margin_scale_deg": Range(6.0, 10.0, "how fast shake release saturates past onset: 8° ± 2°, unmeasured"),
    "bowl_hold_extra_deg": Range(30.0, 40.0, "the bowl layer holds until AoR + 35°; ±5°, geometry of a worn bowl"),
    "lump_fall_tilt_margin_deg": Range(4.0, 8.0, "lumps roll 6° before the heap angle; ±2°, unmeasured"),
    "packing_mean": Range(
        0.76, 0.88, "retained packing η (powder-physics notes: 0.6–1.0 across scoops); the mean ±0.06"
    ),
    "carry_scale": Range(
        0.5,
        1.25,
        "what a real spoon carries is uncertain by about 5× (docs/simulation.md); training spans part of it, "
        "the held-out worlds at 1/3 and 1.5× lie beyond",
        log=True,
    ),
    "release_scale": Range(
        0.8, 1.2, "the release law is fitted on few coarse DEM episodes; ±20 % in training, ±30 % held out"
    ),
}
# The lab's two balances (drivers/settings.py SIM_SCALE_MODELS), equally likely.
READABILITIES_MG = (0.1, 1.0)
SENSOR_RANGES: dict[float, dict[str, Range]] = {
    0.1: {
        "noise_mg": Range(
            0.03, 0.15, "Entris II: draft 0.03 mg up to its ±0.1 mg repeatability with some vibration left"
        ),
        "zero_offset_sd_mg": Range(0.0, 0.1, "zero drift since the tare: 0.05 mg σ assumed (SIM_SCALE_MODELS), ×2"),
    },
    1.0: {
        "noise_mg": Range(0.3, 1.0, "Fisherbrand 1 mg: draft 0.3 mg up to the ±1 digit repeatability"),
        "zero_offset_sd_mg": Range(0.0, 0.6, "zero drift 0.3 mg σ assumed, ×2"),
    },
}
SETTLE_LAG = Range(
    0.0,
    0.03,
    "read at the stability flag instead of fully settled: the sim balance's step response is within "
    "0.5 % after the settle time, a 2-digit stability band can be met up to a few % early",
)


# What `--randomise` can draw per episode. The powder's identity (AoR, density, size) is always drawn
# (`domain.random_material`); these are the uncertain constants on top of it.
CATEGORIES: dict[str, str] = {
    "powder": "how the powder flows: the dispensing physics constants of DR_RANGES",
    "balance": "which of the lab's two balances reads (0.1 or 1 mg), at its nominal draft noise",
    "sensor": "how the balance reads: noise σ, zero offset σ and settle lag within that balance's ranges",
}
ALL_CATEGORIES = frozenset(CATEGORIES)
# Draft noise σ of each of the lab's balances when the sensor is not randomised.
NOMINAL_NOISE_MG = {m["readability_mg"]: m["noise_mg"] for m in SIM_SCALE_MODELS.values()}


def parse_categories(text: str) -> frozenset[str]:
    """`powder,sensor,balance` (any subset, comma-separated), `all` or `none`."""
    text = text.strip()
    if text == "all":
        return ALL_CATEGORIES
    if text == "none":
        return frozenset()
    names = [n.strip() for n in text.split(",")]
    unknown = [n for n in names if n not in CATEGORIES]
    if unknown or not names:
        raise ValueError(
            f"unknown randomisation {', '.join(map(repr, unknown)) or repr(text)}; "
            f"expected a comma-separated subset of {','.join(CATEGORIES)}, or all, or none"
        )
    return frozenset(names)


def sample_world(rng: np.random.Generator, randomise: frozenset[str] = ALL_CATEGORIES) -> World:
    """One training world: the categories in `randomise` drawn from the ranges above, the rest nominal.

    With every category the draws are in the historical order (physics, readability, noise, lag,
    offset), so runs trained before categories existed replay unchanged.
    """
    dispense = physics.DEFAULT_DISPENSE_PARAMS
    if "powder" in randomise:
        dispense = physics.DispenseParams(
            **{name: r.draw(rng) for name, r in DR_RANGES.items()},
            packing_sd=physics.PACKING_SD,
        )
    readability = NOMINAL.sensor.readability_mg
    if "balance" in randomise:
        readability = float(READABILITIES_MG[int(rng.integers(len(READABILITIES_MG)))])
    if "sensor" in randomise:
        ranges = SENSOR_RANGES[readability]
        sensor = SensorParams(
            readability_mg=readability,
            noise_mg=ranges["noise_mg"].draw(rng),
            settle_lag=SETTLE_LAG.draw(rng),
            zero_offset_sd_mg=ranges["zero_offset_sd_mg"].draw(rng),
        )
    else:
        sensor = SensorParams(readability_mg=readability, noise_mg=NOMINAL_NOISE_MG[readability])
    return World("randomised", dispense, sensor)


# A seeded held-out world lies this far beyond a training bound, as a share of the range's width
# (in log space for log-uniform ranges): far enough to be unseen, near enough to stay physical.
BEYOND_SHARE = (0.25, 0.75)
# Physical limits a held-out draw is clipped to (a share stays below 1, angles and scales positive).
_PHYSICAL = {
    "shake_release_full": (0.02, 0.95),
    "packing_mean": (0.5, 1.0),
    "speed_overrun_gain": (0.05, 3.0),
}
# Balances the training never reads: a semi-micro balance and a coarser precision one.
HELD_OUT_READABILITIES_MG = (0.01, 2.0)


def _beyond(r: Range, rng: np.random.Generator, limits: tuple[float, float] | None) -> float:
    """A value outside `r`: below its low or above its high bound, whichever sides stay physical."""
    share = float(rng.uniform(*BEYOND_SHARE))
    if r.log:
        width = math.log(r.hi / r.lo)
        sides = [r.lo * math.exp(-share * width), r.hi * math.exp(share * width)]
    else:
        width = r.hi - r.lo
        sides = [r.lo - share * width, r.hi + share * width]
    lo, hi = limits if limits is not None else (0.0, math.inf)
    valid = [v for v in sides if lo <= v <= hi and (v > 0.0 or r.lo <= 0.0) and v >= 0.0]
    if not valid:
        raise ValueError(f"no held-out value beyond [{r.lo}, {r.hi}] within the limits {limits}")
    return float(valid[int(rng.integers(len(valid)))])


def held_out_world(seed: int, randomise: frozenset[str] = ALL_CATEGORIES) -> World:
    """A world drawn from `seed` that training never sees: each parameter of the `randomise`
    categories (all of them when none is randomised) lies beyond its training range.

    The same seed gives the same world, so a held-out evaluation is reproducible by its seed.
    """
    categories = randomise or ALL_CATEGORIES
    # One stream per category: a category's held-out values do not depend on which others are drawn.
    rng_powder, rng_balance, rng_sensor = (np.random.default_rng([seed, 15, k]) for k in range(3))
    dispense = physics.DEFAULT_DISPENSE_PARAMS
    if "powder" in categories:
        dispense = physics.DispenseParams(
            **{name: _beyond(r, rng_powder, _PHYSICAL.get(name)) for name, r in DR_RANGES.items()},
            packing_sd=physics.PACKING_SD,
        )
    readability = NOMINAL.sensor.readability_mg
    if "balance" in categories:
        readability = float(HELD_OUT_READABILITIES_MG[int(rng_balance.integers(len(HELD_OUT_READABILITIES_MG)))])
    # A held-out balance has no ranges of its own: the nearest training balance's, scaled by readability.
    nearest = min(SENSOR_RANGES, key=lambda d: abs(math.log(readability / d)))
    scale, ranges = readability / nearest, SENSOR_RANGES[nearest]
    if "sensor" in categories:
        sensor = SensorParams(
            readability_mg=readability,
            noise_mg=_beyond(ranges["noise_mg"], rng_sensor, (0.0, 10.0)) * scale,
            settle_lag=_beyond(SETTLE_LAG, rng_sensor, (0.0, 0.2)),
            zero_offset_sd_mg=_beyond(ranges["zero_offset_sd_mg"], rng_sensor, (0.0, 10.0)) * scale,
        )
    else:
        sensor = SensorParams(readability_mg=readability, noise_mg=NOMINAL_NOISE_MG.get(readability, 0.3 * readability))
    names = "+".join(sorted(categories))
    return World(
        f"held-out-{seed}",
        dispense,
        sensor,
        description=f"drawn from seed {seed} beyond the training ranges of {names}",
    )


# The worlds the whole-weighing robustness experiment runs besides the nominal one: loads and
# release strength beyond the training ranges (DR_RANGES carry_scale 0.5–1.25, release_scale 0.8–1.2).
LOAD_AND_RELEASE_WORLDS: tuple[World, ...] = (
    World("light-loads", physics.DispenseParams(carry_scale=1 / 3), description="a spoon carries a third as much"),
    World("heavy-loads", physics.DispenseParams(carry_scale=1.5), description="a spoon carries 1.5× as much"),
    World("strong-release", physics.DispenseParams(release_scale=1.3), description="every release 30 % stronger"),
    World("weak-release", physics.DispenseParams(release_scale=0.7), description="every release 30 % weaker"),
)

HELD_OUT: dict[str, World] = {
    w.name: w
    for w in (
        *LOAD_AND_RELEASE_WORLDS,
        World(
            "sticky",
            physics.DispenseParams(hysteresis_scale=1.8, flow_unit_scale=2.5, shake_release_full=0.16),
            description="a stickier powder: 1.8× hysteresis, 2.5× agglomerates, a shake releases 0.16 "
            "(training: ≤ 1.4×, ≤ 1.6×, ≥ 0.22); nominal balance",
        ),
        World(
            "slippery",
            physics.DispenseParams(
                hysteresis_scale=0.45, flow_unit_scale=0.35, shake_release_full=0.5, speed_overrun_gain=1.0
            ),
            description="a freer-flowing powder: 0.45× hysteresis, 0.35× flow unit, shake share 0.5, "
            "overrun gain 1.0 (training: ≥ 0.7×, ≥ 0.6×, ≤ 0.40, ≤ 0.8); nominal balance",
        ),
        World(
            "coarse-balance",
            sensor=SensorParams(readability_mg=1.0, noise_mg=1.5, settle_lag=0.06, zero_offset_sd_mg=1.0),
            description="a worse 1 mg balance: σ 1.5 mg, 6 % settle lag, zero offset σ 1 mg "
            "(training at 1 mg: σ ≤ 1.0, lag ≤ 3 %, offset σ ≤ 0.6); nominal physics",
        ),
    )
}
WORLD_SETS = ("nominal", "held-out", "all")


def worlds_named(spec: str) -> list[World]:
    """`nominal`, `held-out`, `all`, or a comma-separated list of world names."""
    if spec == "nominal":
        return [NOMINAL]
    if spec == "held-out":
        return list(HELD_OUT.values())
    if spec == "all":
        return [NOMINAL, *HELD_OUT.values()]
    known = {NOMINAL.name: NOMINAL, **HELD_OUT}
    out = []
    for name in spec.split(","):
        if name.strip() not in known:
            raise ValueError(f"unknown world {name!r}; expected one of {', '.join([*WORLD_SETS, *known])}")
        out.append(known[name.strip()])
    return out


def outside_training(world: World) -> list[str]:
    """The parameters of `world` that lie outside the training ranges (empty: it is not held out)."""
    out = [name for name, r in DR_RANGES.items() if not r.contains(getattr(world.dispense, name))]
    s = world.sensor
    if s.readability_mg not in READABILITIES_MG:
        out.append("readability_mg")
    else:
        ranges = SENSOR_RANGES[s.readability_mg]
        out += [name for name, r in ranges.items() if not r.contains(getattr(s, name))]
    if not SETTLE_LAG.contains(s.settle_lag):
        out.append("settle_lag")
    return out
