"""The gymnasium env the policy trains in: observation layout with and without memory, bad options."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from powderbot.controller.research.training.env import FlipDispenseEnv
from powderbot.models import flip_actions as fa


def test_memory_observation_carries_the_previous_observation_and_action() -> None:
    d = fa.OBS_DIM
    env = FlipDispenseEnv(memory=True)
    assert env.observation_space.shape == (fa.MEMORY_INPUT_DIM,) == (2 * d + 2,)
    first, _ = env.reset(seed=3)
    np.testing.assert_array_equal(first[d : 2 * d], first[:d])  # no history yet
    np.testing.assert_array_equal(first[2 * d :], np.asarray(fa.NO_ACTION, dtype=np.float32))
    action = np.array([0.7, 0.3], dtype=np.float32)
    second, *_ = env.step(action)
    np.testing.assert_array_equal(second[d : 2 * d], first[:d])
    np.testing.assert_allclose(second[2 * d :], action)


def test_plain_observation_is_the_episodes_reading_pitch_goal_and_context() -> None:
    env = FlipDispenseEnv()
    obs, info = env.reset(seed=3)
    assert obs.shape == (fa.OBS_DIM,) == (8,) and obs[0] == 0.0  # nothing dispensed yet
    assert {"material", "error_mg", "velocity"} <= set(info)
    ep = env.episode
    assert ep is not None
    assert ep.context.velocity == ep.velocity == info["velocity"]
    assert ep.context.angle_of_repose_deg == ep.material.angle_of_repose_deg
    expected = fa.observation(ep.reading_mg, ep.pitch_deg, ep.goal_mg, ep.context)
    np.testing.assert_array_equal(obs, expected)
    # The load feature is what the episode believes it carries, less what the balance has received.
    after, *_ = env.step(np.array([1.0, 1.0], dtype=np.float32))
    assert after[3] == pytest.approx(ep.context.load_left_mg(ep.reading_mg) * fa.LOAD_OBS_SCALE, rel=1e-6)
    assert after[3] <= obs[3] + 1e-6


def test_the_mass_source_hands_the_policy_an_estimate_not_the_truth() -> None:
    env = FlipDispenseEnv(load_source="mass")
    off = 0
    for seed in range(8):
        env.reset(seed=seed)
        ep = env.episode
        assert ep is not None and ep.load_estimate_mg is not None
        assert ep.context.load_mg == ep.load_estimate_mg
        off += ep.load_estimate_mg != pytest.approx(ep.load.mass_mg(ep.material), rel=1e-9)
    assert off >= 6  # σ is drawn from 0 to 40 %: an exact estimate is the exception


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [({"load_source": "bucket"}, "load source"), ({"dual_speed_share": 2.0}, "dual_speed_share")],
)
def test_bad_options_are_refused(kwargs: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        FlipDispenseEnv(**kwargs)
