"""The shipped policy in the simulated dispensing model: better than the scripted baseline, and no
worse than the figures measured when the model was last changed (ADR 0010).

There is no absolute bar: a fixed "≤ 2 mg per powder" was tighter than the paper's own real-robot
results and pulled the simulator towards ease. A change that makes the simulation harder may raise
these figures; then measure again and update MEASURED_MAE_MG in the same commit, saying why.
Seeded and short (common random numbers: policy and baseline see the same loads and noise). Each
episode starts from the load Algorithm 2's scoop loop accepts and dispenses at the profile the
dual-velocity rule picks from its final pitch, as a weighing does (docs/policy.md also gives each
fixed profile alone).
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
# Policy MAE (mg) per cell, measured on this physics with these episodes (2026-12-15, after the scoop
# model was refitted to the DEM on the measured spatula, ADR 0012; baseline MAE beside each). Loads are
# 100–200 mg now and every powder ends the loop at ≥ 40°, so dual velocity dispenses fast: sand's
# first step overshoots (its slow-only MAE is 1.8 mg). A cell may regress by REGRESSION_MARGIN.
MEASURED_MAE_MG = {
    ("SiO2", 15.0): 9.84,  # baseline 42.76
    ("SiO2", 20.0): 10.71,  # baseline 37.76
    ("sugar", 15.0): 0.54,  # baseline 15.10
    ("sugar", 20.0): 0.56,  # baseline 10.10
    ("NaCl", 15.0): 1.09,  # baseline 31.96
    ("NaCl", 20.0): 1.14,  # baseline 26.96
    ("semolina", 15.0): 0.97,  # baseline 13.84
    ("semolina", 20.0): 1.23,  # baseline 8.84
    ("NaHCO3", 15.0): 1.34,  # baseline 21.37
    ("NaHCO3", 20.0): 1.62,  # baseline 16.37
    ("pectin", 15.0): 1.41,  # baseline 13.70
    ("pectin", 20.0): 1.33,  # baseline 8.80
    ("flour", 15.0): 2.84,  # baseline 7.96
    ("flour", 20.0): 1.92,  # baseline 5.10
}
REGRESSION_MARGIN = 1.25  # ×, plus 0.1 mg (one Entris digit) for cells near zero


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
def test_policy_does_not_regress_from_the_measured_figure(name: str, target: float) -> None:
    s = _summary(name, target, "policy")
    limit = MEASURED_MAE_MG[(name, target)] * REGRESSION_MARGIN + 0.1
    assert s.mean_abs_error_mg <= limit, f"{name} at {target:g} mg: MAE {s.mean_abs_error_mg:.2f} mg > {limit:.2f}"


@pytest.mark.parametrize("target", TARGETS, ids=lambda t: f"{t:g}mg")
@pytest.mark.parametrize("name", POWDERS)
def test_policy_beats_the_scripted_baseline_on_every_powder(name: str, target: float) -> None:
    policy, baseline = _summary(name, target, "policy"), _summary(name, target, "baseline")
    assert policy.mean_abs_error_mg < baseline.mean_abs_error_mg, f"{name} at {target:g} mg"


def test_measured_table_covers_every_cell() -> None:
    assert set(MEASURED_MAE_MG) == {(n, t) for n in POWDERS for t in TARGETS}


def test_policy_beats_scripted_baseline_overall() -> None:
    policy = np.mean([_summary(n, t, "policy").mean_abs_error_mg for n in POWDERS for t in TARGETS])
    baseline = np.mean([_summary(n, t, "baseline").mean_abs_error_mg for n in POWDERS for t in TARGETS])
    assert policy < baseline, f"policy MAE {policy:.2f} mg vs baseline {baseline:.2f} mg"
