"""The shipped policy in the simulated dispensing model: ≤ 2 mg MAE per powder at 15 and 20 mg.

Seeded and short (common random numbers: policy and baseline see the same loads and noise).
Spoon loads come from the scoop loop's accepted range (16–28 % fill), both speed profiles alternate.
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest

from powderbot.controller.materials import builtin_library
from powderbot.drivers.sim import physics
from powderbot.models.baseline_policy import ProportionalBaseline
from powderbot.models.policy import FlipPolicy
from powderbot.models.training import domain
from powderbot.models.training.evaluate import EvalSummary, evaluate

EPISODES = 50  # the same episodes as the table in docs/policy.md
SEED = 0
TARGETS = (15.0, 20.0)
POWDERS = [m.name for m in builtin_library().materials]
# Where even the most aggressive sequence (+3° and a full shake every step from θ = 10°) falls so far
# short of the target within ten steps that no policy can average ≤ 2 mg (test_physics_limit).
PHYSICALLY_OUT_OF_REACH: set[tuple[str, float]] = {("flour", 20.0)}
# Reachable in principle, but the shipped policy misses 2 mg (numbers and reasons: docs/policy.md).
# Strict: a better policy makes these XPASS, and then the mark must go.
POLICY_SHORTFALL: set[tuple[str, float]] = {("SiO2", 15.0), ("SiO2", 20.0), ("pectin", 20.0), ("flour", 15.0)}


@cache
def _policy() -> FlipPolicy:
    return FlipPolicy.load()


@cache
def _summary(name: str, target: float, which: str) -> EvalSummary:
    material = builtin_library().get(name)
    if which == "policy":
        policy = _policy()
        return evaluate(lambda w, p, g: policy.act(w, p, g).raw, material, target, EPISODES, SEED, reset=policy.reset)
    return evaluate(ProportionalBaseline().act, material, target, EPISODES, SEED)


def _cases() -> list:
    cases = []
    for name in POWDERS:
        for target in TARGETS:
            marks = []
            if (name, target) in PHYSICALLY_OUT_OF_REACH:
                marks.append(pytest.mark.xfail(strict=True, reason="target out of physical reach in 10 steps"))
            elif (name, target) in POLICY_SHORTFALL:
                marks.append(pytest.mark.xfail(strict=True, reason="shipped policy misses 2 mg here"))
            cases.append(pytest.param(name, target, marks=marks, id=f"{name}-{target:g}mg"))
    return cases


@pytest.mark.parametrize(("name", "target"), _cases())
def test_policy_mae_within_2mg(name: str, target: float) -> None:
    s = _summary(name, target, "policy")
    assert s.mean_abs_error_mg <= 2.0, f"{name} at {target:g} mg: MAE {s.mean_abs_error_mg:.2f} mg"


def test_policy_beats_scripted_baseline_overall() -> None:
    policy = np.mean([_summary(n, t, "policy").mean_abs_error_mg for n in POWDERS for t in TARGETS])
    baseline = np.mean([_summary(n, t, "baseline").mean_abs_error_mg for n in POWDERS for t in TARGETS])
    assert policy < baseline, f"policy MAE {policy:.2f} mg vs baseline {baseline:.2f} mg"


def _unreachable_shortfall_mg(name: str, target: float) -> float:
    """Mean of max(0, target − what flat-out pouring delivers): a lower bound on any policy's MAE."""
    material = builtin_library().get(name)
    shortfall = []
    for i in range(EPISODES):
        load = domain.random_load(material, np.random.default_rng([SEED, i, 0])).load
        velocity = (0.25, 0.4)[i % 2]
        model = physics.DispenseModel(material, load, 10.0, np.random.default_rng([SEED, i, 1]))
        poured = 0.0
        for k in range(10):
            poured += model.tilt_to(min(45.0, 13.0 + 3.0 * k), velocity)
            poured += model.shake(1000.0 / 65.0, velocity)
        shortfall.append(max(0.0, target - poured))
    return float(np.mean(shortfall))


@pytest.mark.parametrize(("name", "target"), sorted(PHYSICALLY_OUT_OF_REACH))
def test_physics_limit(name: str, target: float) -> None:
    """The evidence behind each physics xfail: pouring flat out leaves more than 2 mg missing on average."""
    assert _unreachable_shortfall_mg(name, target) > 2.0
