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

EPISODES = 40
SEED = 1234
TARGETS = (15.0, 20.0)
POWDERS = [m.name for m in builtin_library().materials]
# Powders for which even the most aggressive action sequence (+3° and a full shake every step, from
# θ = 10°) pours less than the target on average within ten steps (test_physics_limit below).
# With this physics no policy can reach ≤ 2 mg there: see docs/policy.md.
PHYSICALLY_OUT_OF_REACH: set[tuple[str, float]] = set()


@cache
def _policy() -> FlipPolicy:
    return FlipPolicy.load()


@cache
def _summary(name: str, target: float, which: str) -> EvalSummary:
    material = builtin_library().get(name)
    if which == "policy":
        policy = _policy()
        return evaluate(
            lambda w, p, g: policy.act(w, p, g).raw, material, target, EPISODES, SEED, reset=policy.reset
        )
    return evaluate(ProportionalBaseline().act, material, target, EPISODES, SEED)


def _cases() -> list:
    cases = []
    for name in POWDERS:
        for target in TARGETS:
            marks = []
            if (name, target) in PHYSICALLY_OUT_OF_REACH:
                marks.append(
                    pytest.mark.xfail(strict=True, reason="target out of physical reach in 10 steps")
                )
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


def _max_effort_mean_mg(name: str, episodes: int = 60) -> float:
    material = builtin_library().get(name)
    poured = []
    for i in range(episodes):
        rng = np.random.default_rng([SEED, i])
        model = physics.DispenseModel(material, domain.random_load(material, rng).load, 10.0, rng)
        total = 0.0
        for k in range(10):
            total += model.tilt_to(min(45.0, 13.0 + 3.0 * k), 0.4)
            total += model.shake(1000.0 / 65.0, 0.4)
        poured.append(total)
    return float(np.mean(poured))


@pytest.mark.parametrize(("name", "target"), sorted(PHYSICALLY_OUT_OF_REACH))
def test_physics_limit(name: str, target: float) -> None:
    """The evidence behind each xfail: pouring flat out for ten steps does not reach the target."""
    assert _max_effort_mean_mg(name) < target
