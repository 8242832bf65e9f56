"""The gymnasium env the policy trains in: observation layout with and without memory, bad options."""

from __future__ import annotations

import numpy as np
import pytest

from powderbot.controller.research.training.env import FlipDispenseEnv
from powderbot.models import flip_actions as fa


def test_memory_observation_carries_the_previous_observation_and_action() -> None:
    env = FlipDispenseEnv(memory=True)
    assert env.observation_space.shape == (fa.MEMORY_INPUT_DIM,)
    first, _ = env.reset(seed=3)
    np.testing.assert_array_equal(first[3:6], first[:3])  # no history yet
    np.testing.assert_array_equal(first[6:], np.float32(fa.NO_ACTION))
    action = np.array([0.7, 0.3], dtype=np.float32)
    second, *_ = env.step(action)
    np.testing.assert_array_equal(second[3:6], first[:3])
    np.testing.assert_allclose(second[6:], action)


def test_plain_observation_is_the_authors_three_values() -> None:
    env = FlipDispenseEnv()
    obs, info = env.reset(seed=3)
    assert obs.shape == (fa.OBS_DIM,) and obs[0] == 0.0  # nothing dispensed yet
    assert {"material", "error_mg", "velocity"} <= set(info)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [({"load_source": "bucket"}, "load source"), ({"dual_speed_share": 2.0}, "dual_speed_share")],
)
def test_bad_options_are_refused(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        FlipDispenseEnv(**kwargs)
