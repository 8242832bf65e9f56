"""Gymnasium env for Random FLIP: the authors' observation and actions over `DispenseModel`.

Each reset draws a powder across the flowability range, a speed profile the policy does not see,
a spoon load from the scoop loop's accepted range and a goal uniform in [10, 20] mg.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from powderbot.controller.materials import Material
from powderbot.models import flip_actions as fa
from powderbot.models.training import domain
from powderbot.models.training.episode import DispenseEpisode

GOAL_RANGE_MG = (10.0, 20.0)


class FlipDispenseEnv(gym.Env[np.ndarray, np.ndarray]):
    """`materials`/`velocities`/`goal_range_mg` narrow the randomisation (eval); defaults are training's."""

    metadata = {"render_modes": []}

    def __init__(
        self,
        materials: list[Material] | None = None,
        velocities: tuple[float, ...] | None = None,
        goal_range_mg: tuple[float, float] = GOAL_RANGE_MG,
        episode_length: int = fa.EPISODE_LENGTH,
    ) -> None:
        self.materials = materials
        self.velocities = velocities
        self.goal_range_mg = goal_range_mg
        self.episode_length = episode_length
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(fa.OBS_DIM,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(fa.ACT_DIM,), dtype=np.float32)
        self.episode: DispenseEpisode | None = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self.episode = new_episode(
            self.np_random, self.materials, self.velocities, self.goal_range_mg, self.episode_length
        )
        return self.episode.observation(), self._info()

    def step(self, action: np.ndarray):
        assert self.episode is not None, "call reset() first"
        result = self.episode.step(float(action[0]), float(action[1]))
        truncated = False
        return result.observation, result.reward, result.done, truncated, self._info()

    def _info(self) -> dict[str, Any]:
        ep = self.episode
        assert ep is not None
        return {"material": ep.material.name, "error_mg": ep.error_mg, "velocity": ep.velocity}


def new_episode(
    rng: np.random.Generator,
    materials: list[Material] | None = None,
    velocities: tuple[float, ...] | None = None,
    goal_range_mg: tuple[float, float] = GOAL_RANGE_MG,
    episode_length: int = fa.EPISODE_LENGTH,
) -> DispenseEpisode:
    """Draw one episode's domain: powder, speed, load and goal, all from `rng`."""
    if materials:
        material = materials[int(rng.integers(len(materials)))]
    else:
        material = domain.random_material(rng)
    velocity = float(rng.choice(velocities)) if velocities else domain.random_velocity(rng)
    load = domain.random_load(material, rng).load
    goal = float(rng.uniform(*goal_range_mg))
    return DispenseEpisode(material, load, goal, velocity, rng, episode_length=episode_length)
