"""The simulated balance behaves like a balance: per-model readability, settling that follows the load
step, vibration after the arm moves, drift, and a stability flag from the spread of its readings."""

from __future__ import annotations

import asyncio
import statistics
from collections.abc import Coroutine
from typing import Any, TypeVar

import pytest

from powderbot.controller.lab.config import load_lab
from powderbot.drivers.clock import FastForwardLoop, LoopClock
from powderbot.drivers.lab.materials import builtin_library
from powderbot.drivers.settings import SimScaleSettings
from powderbot.drivers.sim.scale import SimScale
from powderbot.drivers.sim.world import PowderWorld

LAB = load_lab()
SUGAR = builtin_library().get("sugar")
T = TypeVar("T")


def _run(coro: Coroutine[Any, Any, T]) -> T:
    loop = FastForwardLoop()
    try:
        return loop.run_until_complete(coro)
    finally:
        loop.close()


def _scale(seed: int = 0, **settings: object) -> tuple[PowderWorld, SimScale, LoopClock]:
    world = PowderWorld(LAB, SUGAR, seed)
    clock = LoopClock()
    return world, SimScale(world, clock, SimScaleSettings.model_validate(settings)), clock


def _land(world: PowderWorld, mass_mg: float, now_s: float) -> None:
    world.vial_mg += mass_mg
    world.pan_steps.append((now_s, mass_mg))


def test_models_differ_in_readability_and_repeatability() -> None:
    entris, fisher = SimScaleSettings(model="entris-ii"), SimScaleSettings(model="fisherbrand")
    assert entris.readability_mg == 0.1 and fisher.readability_mg == 1.0
    assert fisher.repeatability_mg > entris.repeatability_mg
    # A lab file key overrides the model's preset; the rest stays the model's.
    tuned = SimScaleSettings.model_validate({"model": "fisherbrand", "noise_mg": 0.5})
    assert tuned.noise_mg == 0.5 and tuned.readability_mg == 1.0


def test_readings_are_quantised_to_the_models_readability() -> None:
    async def go() -> list[float]:
        world, scale, clock = _scale(model="fisherbrand")
        await scale.tare()
        _land(world, 12.34, clock.now())
        await clock.sleep(10.0)
        return [(await scale.read()).mass_mg for _ in range(5)]

    readings = _run(go())
    assert all(abs(r - round(r)) < 1e-9 for r in readings)
    assert all(abs(r - 12.34) <= 3.0 for r in readings)


def _time_to_stable_s(step_mg: float, seed: int) -> float:
    async def go() -> float:
        world, scale, clock = _scale(seed)
        await scale.tare()
        start = clock.now()
        _land(world, step_mg, start)
        await clock.sleep(0.05)
        await scale.read_stable(30.0)
        return clock.now() - start

    return float(_run(go()))


def test_a_larger_load_step_takes_longer_to_settle() -> None:
    small = statistics.median(_time_to_stable_s(0.5, seed) for seed in range(8))
    large = statistics.median(_time_to_stable_s(40.0, seed) for seed in range(8))
    assert large > small + 0.3, (small, large)


def test_the_settled_reading_is_the_load_within_repeatability() -> None:
    errors = []
    for seed in range(30):

        async def go(seed: int = seed) -> float:
            world, scale, clock = _scale(seed)
            await scale.tare()
            _land(world, 20.0, clock.now())
            await clock.sleep(0.05)
            return (await scale.read_stable(30.0)).mass_mg - 20.0

        errors.append(_run(go()))
    sd = statistics.pstdev(errors)
    # σ of the settled value ≈ repeatability (0.1 mg) with drift, draft and rounding on top;
    # an ideal balance (or a repeatability drawn once per world) would spread far less.
    assert 0.05 < sd < 0.25, sd


def test_a_shake_over_the_pan_makes_it_unstable_for_a_while() -> None:
    async def go() -> tuple[bool, bool, float]:
        world, scale, clock = _scale()
        await scale.tare()
        quiet = (await scale.read()).stable
        world.tcp = LAB.locations.vial.pose()
        await clock.sleep(0.05)
        world.on_shake(0.015, 0.4, clock.now())  # no spatula held: nothing falls, only the bench shakes
        await clock.sleep(0.2)
        shaken = (await scale.read()).stable
        start = clock.now()
        await scale.read_stable(10.0)
        return quiet, shaken, clock.now() - start

    quiet, shaken, wait_s = _run(go())
    assert quiet and not shaken
    assert wait_s >= 0.5  # the disturbed samples must leave the stability window first


def test_a_far_away_move_disturbs_less_than_one_over_the_pan() -> None:
    world, scale, _ = _scale()
    home = LAB.locations.home.pose()
    world.on_path([home], 0.25, 10.0)
    far = scale._vibration_sigma_mg(10.0)
    world.on_path([LAB.locations.vial.pose()], 0.25, 10.0)
    near = scale._vibration_sigma_mg(10.0)
    assert 0.0 < far < near / 2
    assert scale._vibration_sigma_mg(12.0) < near / 50  # and it dies away


def test_stability_is_the_windows_spread_against_a_threshold() -> None:
    async def go(range_mg: float) -> bool:
        _, scale, clock = _scale(noise_mg=0.2, stability_range_mg=range_mg)
        await clock.sleep(5.0)
        return (await scale.read()).stable

    assert not _run(go(0.1))  # 0.2 mg draft jitter spans more than 0.1 mg in a second
    assert _run(go(5.0))


def test_zero_drifts_slowly() -> None:
    async def go() -> list[float]:
        _, scale, clock = _scale(drift_mg=1.0, drift_tau_s=600.0, noise_mg=0.0, repeatability_mg=0.0)
        await scale.tare()
        values = []
        for _ in range(10):
            await clock.sleep(120.0)
            scale._sample_to(clock.now())
            values.append(scale._samples[-1][1] - scale._offset_mg)
        return values

    values = _run(go())
    assert max(abs(v) for v in values) > 0.2  # it wanders off zero over twenty minutes


def test_a_stalled_scale_times_out() -> None:
    from powderbot.drivers.errors import DeviceTimeout

    async def go() -> None:
        _, scale, _ = _scale()
        scale.stalled = True
        await scale.read()

    with pytest.raises(DeviceTimeout):
        _run(go())


def test_same_seed_same_readings() -> None:
    assert _time_to_stable_s(10.0, 3) == _time_to_stable_s(10.0, 3)
    assert asyncio.iscoroutinefunction(SimScale.read_stable)
