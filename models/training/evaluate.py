"""Run a controller (ONNX policy or scripted baseline) through seeded episodes and summarise the errors.

Uses `DispenseEpisode`, the same stepping code as the training env; numpy only.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np

from powderbot.controller.materials import Material
from powderbot.drivers.sim import physics
from powderbot.models import flip_actions as fa
from powderbot.models.training import domain
from powderbot.models.training.episode import DispenseEpisode

# (w_current_mg, pitch_deg, w_goal_mg) -> (a1, a2)
Controller = Callable[[float, float, float], tuple[float, float]]


@dataclass(frozen=True)
class EvalSummary:
    material: str
    target_mg: float
    episodes: int
    mean_abs_error_mg: float
    std_mg: float  # standard deviation of the absolute error
    mean_error_mg: float
    mean_steps: float
    overshoot_rate: float
    success_rate: float  # within the 2 mg tolerance of a job
    mean_load_mg: float

    def as_dict(self) -> dict[str, float | int | str]:
        return asdict(self)


def run_episode(episode: DispenseEpisode, controller: Controller, reset: Callable[[], None] | None = None) -> None:
    if reset is not None:
        reset()
    done = False
    while not done:
        a1, a2 = controller(episode.reading_mg, episode.pitch_deg, episode.goal_mg)
        done = episode.step(a1, a2).done


def evaluate(
    controller: Controller,
    material: Material,
    target_mg: float,
    episodes: int,
    seed: int = 0,
    velocities: tuple[float, ...] = (0.25, 0.4),
    reset: Callable[[], None] | None = None,
    episode_length: int = fa.EPISODE_LENGTH,
    tolerance_mg: float = 2.0,
) -> EvalSummary:
    """Same seed → same loads, speeds and noise for every controller (common random numbers)."""
    errors, steps, loads = [], [], []
    for i in range(episodes):
        setup_rng = np.random.default_rng([seed, i, 0])
        velocity = float(velocities[i % len(velocities)])
        load: physics.SpoonLoad = domain.random_load(material, setup_rng).load
        ep = DispenseEpisode(
            material,
            load,
            target_mg,
            velocity,
            np.random.default_rng([seed, i, 1]),
            episode_length=episode_length,
        )
        run_episode(ep, controller, reset)
        errors.append(ep.error_mg)
        steps.append(ep.steps)
        loads.append(load.mass_mg(material))
    err = np.asarray(errors)
    abs_err = np.abs(err)
    return EvalSummary(
        material=material.name,
        target_mg=target_mg,
        episodes=episodes,
        mean_abs_error_mg=float(abs_err.mean()),
        std_mg=float(abs_err.std()),
        mean_error_mg=float(err.mean()),
        mean_steps=float(np.mean(steps)),
        overshoot_rate=float(np.mean(err > fa.ERROR_THRESHOLD_MG)),
        success_rate=float(np.mean(abs_err <= tolerance_mg)),
        mean_load_mg=float(np.mean(loads)),
    )
