"""The shipped policy in the simulated dispensing model: ≤ 2 mg MAE per powder at 15 and 20 mg.

Seeded and short (common random numbers: policy and baseline see the same loads and noise). Each
episode starts from the load Algorithm 2's scoop loop accepts and dispenses at the profile the
dual-velocity rule picks from its final pitch, as a weighing does (docs/policy.md also gives each
fixed profile alone).
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest

from powderbot.controller.lab.config import VelocityConfig
from powderbot.drivers.lab.materials import builtin_library
from powderbot.drivers.sim import physics
from powderbot.models.baseline_policy import ProportionalBaseline
from powderbot.models.policy import FlipPolicy
from powderbot.models.training import domain
from powderbot.models.training.evaluate import EvalSummary, evaluate

EPISODES = 50  # the same episodes as the table in docs/policy.md
SEED = 0
TARGETS = (15.0, 20.0)
SLOW = VelocityConfig().slow[0]  # the slow profile's velocity factor
POWDERS = [m.name for m in builtin_library().materials]
# Where even the most aggressive sequence (+3° and a full shake every step from θ = 10°) at the slow
# profile falls so far short that no policy can average ≤ 2 mg: why dual velocity dispenses cohesive
# powders fast (test_physics_limit; the paper's low-velocity baseline fails on flour too).
SLOW_OUT_OF_REACH: list[tuple[str, float]] = [("flour", 15.0), ("flour", 20.0)]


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


@pytest.mark.parametrize("target", TARGETS, ids=lambda t: f"{t:g}mg")
@pytest.mark.parametrize("name", POWDERS)
def test_policy_mae_within_2mg(name: str, target: float) -> None:
    s = _summary(name, target, "policy")
    assert s.mean_abs_error_mg <= 2.0, f"{name} at {target:g} mg: MAE {s.mean_abs_error_mg:.2f} mg"


def test_policy_beats_scripted_baseline_overall() -> None:
    policy = np.mean([_summary(n, t, "policy").mean_abs_error_mg for n in POWDERS for t in TARGETS])
    baseline = np.mean([_summary(n, t, "baseline").mean_abs_error_mg for n in POWDERS for t in TARGETS])
    assert policy < baseline, f"policy MAE {policy:.2f} mg vs baseline {baseline:.2f} mg"


def _unreachable_shortfall_mg(name: str, target: float) -> float:
    """Mean of max(0, target − what flat-out slow pouring delivers): a lower bound on any policy's MAE."""
    material = builtin_library().get(name)
    shortfall = []
    for i in range(EPISODES):
        load = domain.scoop_loop_load(material, np.random.default_rng([SEED, i, 0])).load
        model = physics.DispenseModel(material, load, 10.0, np.random.default_rng([SEED, i, 1]))
        poured = 0.0
        for k in range(10):
            poured += model.tilt_to(min(45.0, 13.0 + 3.0 * k), SLOW)
            poured += model.shake(1000.0 / 65.0, SLOW)
        shortfall.append(max(0.0, target - poured))
    return float(np.mean(shortfall))


@pytest.mark.parametrize(("name", "target"), SLOW_OUT_OF_REACH)
def test_physics_limit(name: str, target: float) -> None:
    """Pouring flat out at the slow profile leaves more than 2 mg missing on average."""
    assert _unreachable_shortfall_mg(name, target) > 2.0
