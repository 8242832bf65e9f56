"""Gymnasium env for Random FLIP: the authors' observation and actions over `DispenseModel`.

Each reset draws a powder across the flowability range, a spoon load the scoop loop would hand
over, a speed profile the policy does not see and a goal uniform in [10, 20] mg.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from powderbot.controller.research.training import domain, worlds
from powderbot.controller.research.training.episode import DispenseEpisode
from powderbot.drivers.lab.materials import Material
from powderbot.models import flip_actions as fa


class FlipDispenseEnv(gym.Env[np.ndarray, np.ndarray]):
    """`materials`/`velocities`/`goal_range_mg` narrow the randomisation (eval); defaults are training's."""

    metadata = {"render_modes": []}

    def __init__(
        self,
        materials: list[Material] | None = None,
        velocities: tuple[float, ...] | None = None,
        goal_range_mg: tuple[float, float] = domain.GOAL_RANGE_MG,
        episode_length: int = fa.EPISODE_LENGTH,
        load_source: str = "range",
        dual_speed_share: float = 0.0,
        memory: bool = False,
        randomise_world: bool = False,
        randomise: frozenset[str] = frozenset(),
    ) -> None:
        if load_source not in domain.LOAD_SOURCES:
            raise ValueError(f"unknown load source {load_source!r}; expected one of {', '.join(domain.LOAD_SOURCES)}")
        if not 0.0 <= dual_speed_share <= 1.0:
            raise ValueError(f"dual_speed_share must lie in [0, 1], got {dual_speed_share}")
        self.load_source = load_source
        self.dual_speed_share = dual_speed_share
        self.materials = materials
        self.velocities = velocities
        self.goal_range_mg = goal_range_mg
        self.episode_length = episode_length
        self.randomise_world = randomise_world  # domain randomisation of physics and balance (worlds.py)
        unknown = set(randomise) - set(worlds.CATEGORIES)
        if unknown:
            raise ValueError(
                f"unknown randomisation {sorted(unknown)}; expected some of {', '.join(worlds.CATEGORIES)}"
            )
        self.randomise = frozenset(randomise)  # or only these categories (worlds.CATEGORIES)
        self.memory = memory  # observations become [o_t, o_{t−1}, a_{t−1}] (flip_actions.memory_input)
        dim = fa.MEMORY_INPUT_DIM if memory else fa.OBS_DIM
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(dim,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(fa.ACT_DIM,), dtype=np.float32)
        self.episode: DispenseEpisode | None = None
        self._prev_obs: np.ndarray | None = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self.episode = domain.new_episode(
            self.np_random,
            self.materials,
            self.velocities,
            self.goal_range_mg,
            self.episode_length,
            self.load_source,
            self.dual_speed_share,
            self.randomise_world,
            self.randomise,
        )
        obs = self.episode.observation()
        self._prev_obs = obs
        return (fa.memory_input(obs, None, None) if self.memory else obs), self._info()

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        assert self.episode is not None, "call reset() first"
        result = self.episode.step(float(action[0]), float(action[1]))
        obs = result.observation
        if self.memory:
            obs = fa.memory_input(obs, self._prev_obs, (float(action[0]), float(action[1])))
        self._prev_obs = result.observation
        truncated = False
        return obs, result.reward, result.done, truncated, self._info()

    def _info(self) -> dict[str, Any]:
        ep = self.episode
        assert ep is not None
        return {"material": ep.material.name, "error_mg": ep.error_mg, "velocity": ep.velocity}
