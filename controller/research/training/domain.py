"""Domain randomisation for "Random FLIP": which powder, which spoon load, which speed profile.

Powders are drawn across the whole flowability range (the seven built-ins and interpolations
between them, derived with `material_from_spec` so they obey the same formulas as user powders).
Spoon loads are what the scoop loop hands the dispenser: for training, a total volume the camera
would accept (`t_empty` ≤ fill ≤ `t_clumps`) with lumps drawn by the scoop model at a stroke that
yields it; for evaluation, the load Algorithm 2's loop itself accepts (`scoop_loop_load`), whose
final pitch also decides the controller's dual-velocity profile.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from powderbot.controller import scoop_loop
from powderbot.controller.lab.config import ScoopConfig, VelocityConfig
from powderbot.controller.modes import Mode, dispense_dynamics
from powderbot.controller.research.training import worlds
from powderbot.controller.research.training.episode import DispenseEpisode
from powderbot.drivers.lab.materials import Material, MaterialSpec, builtin_library, material_from_spec
from powderbot.drivers.sim import physics
from powderbot.models import flip_actions as fa

AOR_RANGE_DEG = (27.0, 52.0)
DENSITY_RANGE = (0.55, 1.6)
BUILTIN_SHARE = 0.5  # half the episodes use a built-in powder exactly
SCOOP_START_ABOVE_SURFACE_MM = 3.0  # point A of eqn (1) sits 3 mm above the bed (physics.py)
MAX_LUMP_REDRAWS = 20
GOAL_RANGE_MG = (10.0, 20.0)
LOAD_SOURCES = ("range", "scoop-loop", "mass")
# "mass": what a scoop aimed at a load hands over, and beyond: log-uniform over this range, so a policy
# knows every load from a near-empty spoon to an over-scoop (the true scale of a real spoon is uncertain).
LOAD_RANGE_MG = (15.0, 300.0)
LOAD_MARGIN_MG = 5.0  # a load at least this much above the goal (a shorter one cannot dose it)
# The controller's estimate of the load (fill or height-map prediction) is off by a log-normal factor
# with this σ, drawn per episode: 0 (exact) to 40 %.
LOAD_ESTIMATE_SD_RANGE = (0.0, 0.4)
# Goals: mostly the Tables' 10–25 mg, some across the lab's whole 5–50 mg target range.
WIDE_GOAL_RANGE_MG = (5.0, 50.0)
WIDE_GOAL_SHARE = 0.3


def volume_for_fill_percent(percent: float) -> float:
    """Invert `physics.fill_fraction_percent` (fill = k·V below its saturation)."""
    if not 0.0 < percent < physics.FILL_MAX_PERCENT:
        raise ValueError(f"fill {percent}% outside (0, {physics.FILL_MAX_PERCENT})%")
    return percent / physics.FILL_PERCENT_PER_MM3


def accepted_volume_range(scoop: ScoopConfig | None = None) -> tuple[float, float]:
    """Bulk volumes (mm³) the scoop loop accepts: fill between t_empty and t_clumps."""
    cfg = scoop or ScoopConfig()
    return volume_for_fill_percent(cfg.t_empty), volume_for_fill_percent(cfg.t_clumps)


def random_material(rng: np.random.Generator, library: list[Material] | None = None) -> Material:
    """A built-in powder, or a new one between them: AoR and density uniform, size log-interpolated."""
    builtins = library or builtin_library().materials
    if rng.random() < BUILTIN_SHARE:
        return builtins[int(rng.integers(len(builtins)))]
    aor = float(rng.uniform(*AOR_RANGE_DEG))
    by_aor = sorted(builtins, key=lambda m: m.angle_of_repose_deg)
    xs = [m.angle_of_repose_deg for m in by_aor]
    log_sizes = [math.log(m.particle_size_um) for m in by_aor]
    size = math.exp(float(np.interp(aor, xs, log_sizes)) + float(rng.normal(0.0, 0.3)))
    spec = MaterialSpec(
        name=f"random-{aor:.1f}",
        angle_of_repose_deg=aor,
        bulk_density_g_per_cm3=float(rng.uniform(*DENSITY_RANGE)),
        particle_size_um=float(np.clip(size, 20.0, 1000.0)),
        color="#808080",
    )
    return material_from_spec(spec)


def random_velocity(rng: np.random.Generator, velocity: VelocityConfig | None = None) -> float:
    """The dynamics factor of the slow or the fast profile, equally likely (not observed by the policy)."""
    cfg = velocity or VelocityConfig()
    return float(cfg.slow[0] if rng.random() < 0.5 else cfg.fast[0])


def dual_velocity(final_scoop_pitch_deg: float, velocity: VelocityConfig | None = None) -> float:
    """The dynamics factor the controller's dual-velocity rule picks after a scoop at this pitch."""
    return dispense_dynamics(Mode.ADAPTIVE_DUAL, final_scoop_pitch_deg, velocity or VelocityConfig())[1].velocity


@dataclass(frozen=True)
class LoadDraw:
    load: physics.SpoonLoad
    scoop_pitch_deg: float
    scoop_depth_mm: float


def _pitch_for_volume(material: Material, volume: float, penetration_mm: float, lo: float, hi: float) -> float:
    """Bisection on the (decreasing) mean scooped volume; clamps when the volume is out of reach."""

    def mean_volume(pitch: float) -> float:
        stroke = physics.StrokeGeometry(pitch, penetration_mm, physics.REFERENCE_CHORD_MM)
        return physics.expected_scoop_volume_mm3(material, stroke) * physics.PACKING_MEAN

    if mean_volume(lo) <= volume:
        return lo
    if mean_volume(hi) >= volume:
        return hi
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if mean_volume(mid) > volume else (lo, mid)
    return 0.5 * (lo + hi)


def random_load(
    material: Material,
    rng: np.random.Generator,
    scoop: ScoopConfig | None = None,
    dispense_params: physics.DispenseParams = physics.DEFAULT_DISPENSE_PARAMS,
) -> LoadDraw:
    """A spoon load in the scoop loop's accepted range, lumps included in its volume."""
    cfg = scoop or ScoopConfig()
    v_lo, v_hi = accepted_volume_range(cfg)
    volume = float(rng.uniform(v_lo, v_hi))
    depth = float(rng.uniform(cfg.depth_min_mm, cfg.depth_max_mm))
    penetration = depth - SCOOP_START_ABOVE_SURFACE_MM
    pitch = _pitch_for_volume(material, volume, penetration, cfg.pitch_min_deg, cfg.pitch_max_deg)
    stroke = physics.StrokeGeometry(pitch, penetration, physics.REFERENCE_CHORD_MM)
    rho = material.density_mg_per_mm3
    lumps: list[float] = []
    for _ in range(MAX_LUMP_REDRAWS):  # lumps larger than the accepted volume would have been rejected
        lumps = physics.scoop(material, stroke, rng, dispense_params).lumps_mg
        if sum(lumps) / rho < 0.8 * volume:
            break
    else:
        lumps = []
    powder = volume - sum(lumps) / rho
    return LoadDraw(physics.SpoonLoad(powder, lumps), pitch, depth)


def lumps_within(lumps_mg: list[float], room_mg: float) -> list[float]:
    """The lumps, in order, that fit in `room_mg` (a load is at most half lumps)."""
    kept: list[float] = []
    for m in lumps_mg:
        if m <= room_mg:
            kept.append(m)
            room_mg -= m
    return kept


def mass_load(
    material: Material,
    rng: np.random.Generator,
    goal_mg: float,
    dispense_params: physics.DispenseParams = physics.DEFAULT_DISPENSE_PARAMS,
) -> LoadDraw:
    """A load of log-uniform mass in `LOAD_RANGE_MG` (above the goal), lumps from a random stroke."""
    lo = max(LOAD_RANGE_MG[0], goal_mg + LOAD_MARGIN_MG)
    hi = max(LOAD_RANGE_MG[1], lo * 1.5)
    mass = float(math.exp(rng.uniform(math.log(lo), math.log(hi))))
    pitch = float(rng.uniform(20.0, 60.0))
    stroke = physics.StrokeGeometry(pitch, float(rng.uniform(2.0, 15.0)), physics.REFERENCE_CHORD_MM)
    kept = lumps_within(physics.scoop(material, stroke, rng, dispense_params).lumps_mg, 0.5 * mass)
    powder_mm3 = (mass - sum(kept)) / material.density_mg_per_mm3
    return LoadDraw(physics.SpoonLoad(powder_mm3, kept), pitch, stroke.penetration_mm + SCOOP_START_ABOVE_SURFACE_MM)


# What the controller's aimed scoop loop hands over (`controller/load_aim.py`): a load in the band
# the shipped policy doses best from, which for the built-in powders lies within about 20–110 mg,
# never below 1.25× the dose; the fill-based mass estimate scatters by about 15 %.
AIMED_LOAD_RANGE_MG = (20.0, 90.0)
AIMED_ESTIMATE_SD = 0.15


def aimed_load(
    material: Material,
    rng: np.random.Generator,
    target_mg: float,
    dispense_params: physics.DispenseParams = physics.DEFAULT_DISPENSE_PARAMS,
) -> LoadDraw:
    """A load the aimed scoop loop would hand over for `target_mg` (log-uniform in the typical band).

    Never more than this world's spoon holds level (`physics.carry_bound_mm3`): a world whose spoon
    carries a third (`carry_scale`) is handed at most that, not a load that would spill at once.
    """
    lo = max(AIMED_LOAD_RANGE_MG[0], 1.25 * target_mg)
    hi = max(AIMED_LOAD_RANGE_MG[1], 1.6 * lo)
    bound_mg = physics.carry_bound_mm3(material, dispense_params) * material.density_mg_per_mm3
    mass = min(float(math.exp(rng.uniform(math.log(lo), math.log(hi)))), bound_mg)
    stroke = physics.StrokeGeometry(50.0, 8.0, physics.REFERENCE_CHORD_MM)
    kept = lumps_within(physics.scoop(material, stroke, rng, dispense_params).lumps_mg, 0.5 * mass)
    load = physics.SpoonLoad((mass - sum(kept)) / material.density_mg_per_mm3, kept)
    return LoadDraw(load, stroke.pitch_deg, stroke.penetration_mm + SCOOP_START_ABOVE_SURFACE_MM)


def noisy_estimate(true_mg: float, rng: np.random.Generator) -> float:
    """The controller's load estimate: the truth times a log-normal error of an episode-drawn σ."""
    sd = float(rng.uniform(*LOAD_ESTIMATE_SD_RANGE))
    return true_mg * float(math.exp(rng.normal(0.0, sd)))


def random_goal(rng: np.random.Generator, goal_range_mg: tuple[float, float]) -> float:
    """A goal in `goal_range_mg`, or with `WIDE_GOAL_SHARE` anywhere in the lab's target range."""
    wide = rng.random() < WIDE_GOAL_SHARE
    return float(rng.uniform(*(WIDE_GOAL_RANGE_MG if wide else goal_range_mg)))


def scoop_loop_load(
    material: Material,
    rng: np.random.Generator,
    scoop: ScoopConfig | None = None,
    dispense_params: physics.DispenseParams = physics.DEFAULT_DISPENSE_PARAMS,
) -> LoadDraw:
    """The load Algorithm 2's scoop loop (lines 1–23) accepts, scooping with `physics.scoop`.

    As in the controller, an over-scoop is dispensed once the loop runs out of attempts or of depth.
    A full container at the reference stroke length, judged on the true fill without camera noise:
    the scoop-loop half of a weighing without the arm, so the dispense policy can be evaluated on
    the loads and final pitches the controller would hand it.
    """
    cfg = scoop or ScoopConfig()
    params = scoop_loop.initial_params(cfg)
    for attempt in range(cfg.max_attempts):
        stroke = physics.StrokeGeometry(
            params.pitch_deg, params.depth_mm - SCOOP_START_ABOVE_SURFACE_MM, physics.REFERENCE_CHORD_MM
        )
        load = physics.scoop(material, stroke, rng, dispense_params)
        p_fill = physics.fill_fraction_percent(load.volume_mm3(material))
        verdict = scoop_loop.classify(p_fill, cfg.t_empty, cfg.t_clumps)
        if verdict is scoop_loop.ScoopVerdict.ACCEPTED:
            return LoadDraw(load, params.pitch_deg, params.depth_mm)
        nxt = scoop_loop.corrected(params, verdict, cfg)
        last = attempt == cfg.max_attempts - 1 or not nxt.within(cfg)
        if last and verdict is scoop_loop.ScoopVerdict.OVER:  # the controller dispenses an over-scoop at the limit
            return LoadDraw(load, params.pitch_deg, params.depth_mm)
        if not nxt.within(cfg):
            break
        params = nxt
    raise RuntimeError(f"the scoop loop found no accepted load of {material.name} within {cfg.max_attempts} scoops")


def new_episode(
    rng: np.random.Generator,
    materials: list[Material] | None = None,
    velocities: tuple[float, ...] | None = None,
    goal_range_mg: tuple[float, float] = GOAL_RANGE_MG,
    episode_length: int = fa.EPISODE_LENGTH,
    load_source: str = "range",
    dual_speed_share: float = 0.0,
    randomise_world: bool = False,
    randomise: frozenset[str] = frozenset(),
) -> DispenseEpisode:
    """Draw one episode's domain: powder, load, speed and goal, all from `rng`.

    With `randomise_world` the physics constants and the balance are drawn too
    (`worlds.sample_world`); `randomise` names the categories to draw instead (`worlds.CATEGORIES`:
    powder, balance, sensor). With neither the episode is in the nominal world.

    Loads are uniform over the accepted fill range (`range`) or what Algorithm 2's loop accepts
    (`scoop-loop`). With probability `dual_speed_share` the speed is the one the dual-velocity rule
    picks from the load's scoop pitch (the pairing a weighing uses), otherwise slow or fast at random.
    """
    material = materials[int(rng.integers(len(materials)))] if materials else random_material(rng)
    categories = worlds.ALL_CATEGORIES if randomise_world else randomise
    world = worlds.sample_world(rng, categories) if categories else worlds.NOMINAL
    p = world.dispense
    estimate: float | None = None
    if load_source == "mass":
        goal = random_goal(rng, goal_range_mg)
        draw = mass_load(material, rng, goal, dispense_params=p)
        estimate = noisy_estimate(draw.load.mass_mg(material), rng)
    elif load_source == "scoop-loop":
        draw = scoop_loop_load(material, rng, dispense_params=p)
    else:
        draw = random_load(material, rng, dispense_params=p)
    if velocities:
        velocity = float(rng.choice(velocities))
    elif rng.random() < dual_speed_share:
        velocity = dual_velocity(draw.scoop_pitch_deg)
    else:
        velocity = random_velocity(rng)
    if load_source != "mass":
        goal = float(rng.uniform(*goal_range_mg))
    return DispenseEpisode(
        material,
        draw.load,
        goal,
        velocity,
        rng,
        episode_length=episode_length,
        params=p,
        sensor=world.sensor,
        load_estimate_mg=estimate,
    )
