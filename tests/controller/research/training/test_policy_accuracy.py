"""The shipped policy in the simulated dispensing model: better than the scripted baseline on every
powder, and most episodes within the lab's tolerance band.

There is no pinned per-cell figure: the shipped model is retrained with each change of its
observation, and a table of its own last figures would only say "this model". What must hold for
any model worth shipping is stated instead: it beats the baseline on every cell, the median episode
ends within the 2 mg tolerance of a job, and on the whole it stays inside that band.
Seeded and short (common random numbers: policy and baseline see the same loads and noise). Each
episode starts from the load Algorithm 2's scoop loop accepts and dispenses at the profile the
dual-velocity rule picks from its final pitch, as a weighing does (docs/policy.md also gives each
fixed profile alone); the policy is told the true load and the powder (`DispenseEpisode.context`).
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest

from powderbot.controller.research.training.evaluate import EvalSummary, evaluate
from powderbot.drivers.lab.materials import builtin_library
from powderbot.models.baseline_policy import ProportionalBaseline
from powderbot.models.policy import FlipPolicy

EPISODES = 50  # the same episodes as the table in docs/policy.md
SEED = 0
TARGETS = (15.0, 20.0)
POWDERS = [m.name for m in builtin_library().materials]
TOLERANCE_MG = 2.0  # a job's default tolerance, and `evaluate`'s success criterion
MEDIAN_WITHIN_TOLERANCE = 0.5  # per cell: at least half the episodes end within it


@cache
def _policy() -> FlipPolicy:
    return FlipPolicy.load()


@cache
def _summary(name: str, target: float, which: str) -> EvalSummary:
    material = builtin_library().get(name)
    if which == "policy":
        policy = _policy()
        return evaluate(
            lambda w, p, g: policy.act(w, p, g).raw,
            material,
            target,
            EPISODES,
            SEED,
            reset=policy.reset,
            tolerance_mg=TOLERANCE_MG,
        )
    return evaluate(ProportionalBaseline().act, material, target, EPISODES, SEED, tolerance_mg=TOLERANCE_MG)


@pytest.mark.parametrize("target", TARGETS, ids=lambda t: f"{t:g}mg")
@pytest.mark.parametrize("name", POWDERS)
def test_the_median_episode_ends_within_the_tolerance_band(name: str, target: float) -> None:
    s = _summary(name, target, "policy")
    assert s.success_rate >= MEDIAN_WITHIN_TOLERANCE, (
        f"{name} at {target:g} mg: {s.success_rate:.0%} within {TOLERANCE_MG:g} mg "
        f"(MAE {s.mean_abs_error_mg:.2f} mg, mean error {s.mean_error_mg:+.2f} mg, loads {s.mean_load_mg:.0f} mg)"
    )


@pytest.mark.parametrize("target", TARGETS, ids=lambda t: f"{t:g}mg")
@pytest.mark.parametrize("name", POWDERS)
def test_policy_beats_the_scripted_baseline_on_every_powder(name: str, target: float) -> None:
    policy, baseline = _summary(name, target, "policy"), _summary(name, target, "baseline")
    assert policy.mean_abs_error_mg < baseline.mean_abs_error_mg, f"{name} at {target:g} mg"


def test_policy_beats_scripted_baseline_overall() -> None:
    policy = np.mean([_summary(n, t, "policy").mean_abs_error_mg for n in POWDERS for t in TARGETS])
    baseline = np.mean([_summary(n, t, "baseline").mean_abs_error_mg for n in POWDERS for t in TARGETS])
    assert policy < baseline, f"policy MAE {policy:.2f} mg vs baseline {baseline:.2f} mg"
    assert policy <= TOLERANCE_MG, f"policy MAE {policy:.2f} mg over all cells, outside the {TOLERANCE_MG:g} mg band"
