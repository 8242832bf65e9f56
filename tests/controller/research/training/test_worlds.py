"""Training and held-out worlds: the ranges, the held-out sets outside them, and that every
parameter really reaches the physics and the balance reading."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from powderbot.controller.research.training import domain, worlds
from powderbot.controller.research.training.episode import DispenseEpisode
from powderbot.controller.research.training.evaluate import evaluate
from powderbot.drivers.lab.materials import builtin_library
from powderbot.drivers.settings import SimScaleSettings
from powderbot.drivers.sim import physics

LIBRARY = builtin_library()


def test_default_dispense_params_are_todays_constants() -> None:
    p = physics.DispenseParams()
    assert (p.hysteresis_scale, p.flow_unit_scale) == (1.0, 1.0)
    assert p.shake_release_full == physics.SHAKE_RELEASE_FULL == 0.30
    assert p.speed_overrun_gain == physics.SPEED_OVERRUN_GAIN == 0.6
    assert p.bowl_hold_extra_deg == physics.BOWL_HOLD_EXTRA_DEG == 35.0
    assert p.shake_margin_scale_deg == physics.SHAKE_MARGIN_SCALE_DEG == 8.0
    assert p.lump_fall_tilt_margin_deg == physics.LUMP_FALL_TILT_MARGIN_DEG == 6.0
    assert (p.packing_mean, p.packing_sd) == (physics.PACKING_MEAN, physics.PACKING_SD) == (0.82, 0.08)
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.shake_release_full = 0.5  # type: ignore[misc]


@pytest.mark.parametrize("bad", [{"flow_unit_scale": 0.0}, {"packing_mean": 1.2}, {"speed_overrun_gain": -0.1}])
def test_unphysical_dispense_params_are_refused(bad: dict[str, float]) -> None:
    with pytest.raises(ValueError, match="DispenseParams"):
        physics.DispenseParams(**bad)


def _pour(params: physics.DispenseParams, name: str = "NaHCO3", seeds: int = 30, shake: float = 8.0) -> np.ndarray:
    """Mass poured by a tilt 10° → 40° then one shake, per seed, from the same load."""
    material = LIBRARY.get(name)
    out = []
    for s in range(seeds):
        load = physics.SpoonLoad(200.0, [])
        model = physics.DispenseModel(material, load, 10.0, np.random.default_rng(s), params)
        out.append(model.tilt_to(40.0, 0.25) + model.shake(shake, 0.25))
    return np.asarray(out)


def test_default_params_reproduce_the_model_without_params() -> None:
    material = LIBRARY.get("flour")
    a = physics.DispenseModel(material, physics.SpoonLoad(40.0, [3.0]), 10.0, np.random.default_rng(5))
    b = physics.DispenseModel(
        material, physics.SpoonLoad(40.0, [3.0]), 10.0, np.random.default_rng(5), worlds.NOMINAL.dispense
    )
    for pitch in (20.0, 30.0, 40.0, 45.0):
        assert a.tilt_to(pitch, 0.4) + a.shake(10.0, 0.4) == b.tilt_to(pitch, 0.4) + b.shake(10.0, 0.4)


def test_each_dispense_param_reaches_the_physics() -> None:
    nominal = _pour(physics.DispenseParams()).mean()
    assert _pour(physics.DispenseParams(shake_release_full=0.6)).mean() > nominal * 1.05
    assert _pour(physics.DispenseParams(speed_overrun_gain=0.0), name="SiO2").mean() == pytest.approx(
        _pour(physics.DispenseParams(speed_overrun_gain=2.0), name="SiO2").mean()
    )  # no overrun at the reference speed …
    fast = [
        physics.DispenseModel(
            LIBRARY.get("SiO2"), physics.SpoonLoad(140.0, []), 10.0, np.random.default_rng(1), p
        ).tilt_to(30.0, 0.4)
        for p in (physics.DispenseParams(speed_overrun_gain=0.0), physics.DispenseParams(speed_overrun_gain=2.0))
    ]
    assert fast[1] > fast[0] * 1.2  # … but the gain drives it at the fast profile
    # A larger hysteresis holds the avalanche back: salt tilted to 31° starts to flow only above what
    # the blade holds at 31° − δθ, so a load between that (nominal δθ) and the same at 3·δθ only
    # avalanches nominally.
    salt = LIBRARY.get("NaCl")
    starts = [physics.dispense_capacity_mm3(salt, 31.0 - k * salt.hysteresis_deg) for k in (1.0, 3.0)]
    assert starts[0] < starts[1]
    step = [
        physics.DispenseModel(
            salt, physics.SpoonLoad(sum(starts) / 2.0, []), 28.0, np.random.default_rng(2), p
        ).tilt_to(31.0, 0.25)
        for p in (physics.DispenseParams(), physics.DispenseParams(hysteresis_scale=3.0))
    ]
    assert step[0] > 5.0 and step[1] == 0.0
    # Coarser flow units: the same mean, a larger spread between seeds.
    fine = _pour(physics.DispenseParams(flow_unit_scale=0.5), seeds=200)
    coarse = _pour(physics.DispenseParams(flow_unit_scale=4.0), seeds=200)
    assert coarse.std() > fine.std() * 1.3
    dense = physics.scoop(
        LIBRARY.get("sugar"),
        _stroke(),
        np.random.default_rng(0),
        physics.DispenseParams(packing_mean=0.95, packing_sd=0.0),
    )
    loose = physics.scoop(
        LIBRARY.get("sugar"),
        _stroke(),
        np.random.default_rng(0),
        physics.DispenseParams(packing_mean=0.7, packing_sd=0.0),
    )
    assert dense.powder_mm3 == pytest.approx(loose.powder_mm3 * 0.95 / 0.7)


def _stroke() -> physics.StrokeGeometry:
    return physics.StrokeGeometry(30.0, physics.REFERENCE_PENETRATION_MM, physics.REFERENCE_CHORD_MM)


def test_nominal_world_is_inside_the_training_ranges_and_every_held_out_world_is_outside() -> None:
    assert worlds.outside_training(worlds.NOMINAL) == []
    assert worlds.NOMINAL.sensor == worlds.SensorParams.from_settings(SimScaleSettings())
    assert set(worlds.HELD_OUT) == {
        "light-loads",
        "heavy-loads",
        "strong-release",
        "weak-release",
        "sticky",
        "slippery",
        "coarse-balance",
    }
    for world in worlds.HELD_OUT.values():
        assert worlds.outside_training(world), f"{world.name} lies inside the training ranges"
        assert world.description


@pytest.mark.parametrize(
    ("name", "knob", "value"),
    [
        ("light-loads", "carry_scale", 1 / 3),
        ("heavy-loads", "carry_scale", 1.5),
        ("strong-release", "release_scale", 1.3),
        ("weak-release", "release_scale", 0.7),
    ],
)
def test_the_load_and_release_worlds_lie_outside_training_by_their_one_knob(name: str, knob: str, value: float) -> None:
    """Each changes one knob beyond the range the policy trained over and leaves the rest nominal,
    so its result measures that knob alone."""
    world = worlds.HELD_OUT[name]
    assert world in worlds.LOAD_AND_RELEASE_WORLDS
    assert getattr(world.dispense, knob) == pytest.approx(value)
    r = worlds.DR_RANGES[knob]
    assert not r.contains(value) and (value < r.lo or value > r.hi)
    assert worlds.outside_training(world) == [knob]
    assert (
        dataclasses.replace(world.dispense, **{knob: getattr(physics.DispenseParams(), knob)})
        == physics.DispenseParams()
    )
    assert world.sensor == worlds.NOMINAL.sensor
    assert world.description


def test_the_training_ranges_of_load_and_release_span_the_nominal_world() -> None:
    carry, release = worlds.DR_RANGES["carry_scale"], worlds.DR_RANGES["release_scale"]
    assert (carry.lo, carry.hi, carry.log) == (0.5, 1.25, True)
    assert (release.lo, release.hi) == (0.8, 1.2)
    assert carry.contains(1.0) and release.contains(1.0)


def test_sampled_training_worlds_stay_inside_the_ranges_and_cover_both_balances() -> None:
    rng = np.random.default_rng(0)
    drawn = [worlds.sample_world(rng) for _ in range(300)]
    assert all(worlds.outside_training(w) == [] for w in drawn)
    assert {w.sensor.readability_mg for w in drawn} == set(worlds.READABILITIES_MG)
    for name, r in worlds.DR_RANGES.items():
        values = [getattr(w.dispense, name) for w in drawn]
        assert min(values) < r.lo + 0.2 * (r.hi - r.lo) and max(values) > r.hi - 0.2 * (r.hi - r.lo), name
        assert r.reason


def _episode(sensor: worlds.SensorParams | None, seed: int = 3) -> DispenseEpisode:
    material = LIBRARY.get("semolina")
    load = domain.scoop_loop_load(material, np.random.default_rng(seed)).load
    return DispenseEpisode(material, load, 15.0, 0.4, np.random.default_rng(seed), sensor=sensor)


def test_a_nominal_sensor_keeps_the_historical_random_stream() -> None:
    a, b = _episode(None), _episode(worlds.NOMINAL.sensor)
    for action in [(1.0, 1.0)] * 6:
        assert a.step(*action).reading_mg == b.step(*action).reading_mg


def test_the_balance_reading_follows_readability_lag_and_offset() -> None:
    coarse = _episode(worlds.SensorParams(readability_mg=1.0, noise_mg=0.0))
    lagging = _episode(worlds.SensorParams(readability_mg=0.001, noise_mg=0.0, settle_lag=0.5))
    for _ in range(8):
        r = coarse.step(1.0, 1.0).reading_mg
        assert r == round(r) and abs(r - coarse.vial_mg) <= 0.5 + 1e-9
        before = lagging.vial_mg
        r = lagging.step(1.0, 1.0).reading_mg
        assert r == pytest.approx(lagging.vial_mg - 0.5 * (lagging.vial_mg - before), abs=1e-3)
    offsets = {_episode(worlds.SensorParams(noise_mg=0.0, zero_offset_sd_mg=2.0), seed=s).reading_mg for s in range(6)}
    assert len(offsets) > 3  # a zero offset per episode, before anything fell


def test_evaluation_in_a_held_out_world_uses_common_random_numbers() -> None:
    sugar = LIBRARY.get("sugar")

    def pour(w: float, th: float, g: float) -> tuple[float, float]:
        return (1.0, 0.0)

    nominal = evaluate(pour, sugar, 15.0, 6, seed=1)
    balance = evaluate(pour, sugar, 15.0, 6, seed=1, world=worlds.HELD_OUT["coarse-balance"])
    sticky = evaluate(pour, sugar, 15.0, 6, seed=1, world=worlds.HELD_OUT["sticky"])
    assert balance.mean_load_mg == nominal.mean_load_mg  # same physics, same loads
    assert balance.mean_abs_error_mg != nominal.mean_abs_error_mg  # a different balance changes the outcome
    assert sticky.mean_abs_error_mg != nominal.mean_abs_error_mg
    assert evaluate(pour, sugar, 15.0, 6, seed=1, world=worlds.HELD_OUT["sticky"]) == sticky


def test_world_names_parse() -> None:
    assert [w.name for w in worlds.worlds_named("all")] == [
        "nominal",
        "light-loads",
        "heavy-loads",
        "strong-release",
        "weak-release",
        "sticky",
        "slippery",
        "coarse-balance",
    ]
    assert [w.name for w in worlds.worlds_named("light-loads,weak-release")] == ["light-loads", "weak-release"]
    assert [w.name for w in worlds.worlds_named("sticky,coarse-balance")] == ["sticky", "coarse-balance"]
    with pytest.raises(ValueError, match="unknown world"):
        worlds.worlds_named("moon")


def test_carry_scale_scales_what_a_stroke_takes_in_the_simulated_lab() -> None:
    from powderbot.controller.lab.config import load_lab

    lab = load_lab()
    material = LIBRARY.get("sugar")
    stroke = physics.StrokeGeometry(40.0, 12.0, 22.4)
    nominal = physics.expected_scoop_volume_mm3(material, stroke)
    third = physics.expected_scoop_volume_mm3(material, stroke, physics.DispenseParams(carry_scale=1 / 3))
    assert third == pytest.approx(nominal / 3, rel=0.1) and third < nominal / 2.5
    from powderbot.drivers.sim.world import PowderWorld

    world = PowderWorld(lab, material, 3, physics_params=physics.DispenseParams(carry_scale=0.5))
    assert world.dispenser.params.carry_scale == 0.5


def test_release_scale_scales_tilt_and_shake_release() -> None:
    nominal = _pour(physics.DispenseParams()).mean()
    assert _pour(physics.DispenseParams(release_scale=1.3)).mean() > nominal * 1.15
    assert _pour(physics.DispenseParams(release_scale=0.7)).mean() < nominal * 0.85
