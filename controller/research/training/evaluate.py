"""Run a controller (ONNX policy or scripted baseline) through seeded episodes and summarise the errors.

Uses `DispenseEpisode`, the same stepping code as the training env; numpy only. Every episode
starts from a load the aimed scoop loop hands over (`domain.aimed_load`: log-uniform over the band
the controller aims at, with its fill-based estimate off by `domain.AIMED_ESTIMATE_SD`). The speed profile is the
one the controller's dual-velocity rule picks from that scoop's final pitch (`"dual"`, what a
weighing runs), or fixed slow or fast, or both alternating, to show what each profile alone does.
A `world` (`worlds.py`) sets the physics constants and the balance; the same seed gives the same
random streams in every world and for every controller (common random numbers).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np

from powderbot.controller.lab.config import VelocityConfig
from powderbot.controller.research.training import domain
from powderbot.controller.research.training.episode import DispenseEpisode
from powderbot.controller.research.training.worlds import NOMINAL, World
from powderbot.drivers.lab.materials import Material
from powderbot.models import flip_actions as fa

# (w_current_mg, pitch_deg, w_goal_mg) -> (a1, a2)
Controller = Callable[[float, float, float], tuple[float, float]]
SPEEDS = ("dual", "slow", "fast", "both")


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
    speed: str
    slow_share: float  # share of episodes dispensed at the slow profile

    def as_dict(self) -> dict[str, float | int | str]:
        return asdict(self)


Reset = Callable[[fa.DispenseContext], None]


def run_episode(episode: DispenseEpisode, controller: Controller, reset: Reset | None = None) -> None:
    if reset is not None:
        reset(episode.context)
    done = False
    while not done:
        a1, a2 = controller(episode.reading_mg, episode.pitch_deg, episode.goal_mg)
        done = episode.step(a1, a2).done


def episode_velocity(speed: str, index: int, final_scoop_pitch_deg: float, velocity: VelocityConfig) -> float:
    """The dynamics factor of episode `index` under `speed` (one of `SPEEDS`)."""
    if speed == "dual":
        return domain.dual_velocity(final_scoop_pitch_deg, velocity)
    if speed == "both":
        speed = ("slow", "fast")[index % 2]
    if speed not in ("slow", "fast"):
        raise ValueError(f"unknown speed {speed!r}; expected one of {', '.join(SPEEDS)}")
    return VelocityConfig.factor(getattr(velocity, speed)).velocity


def evaluate(
    controller: Controller,
    material: Material,
    target_mg: float,
    episodes: int,
    seed: int = 0,
    speed: str = "dual",
    reset: Reset | None = None,
    episode_length: int = fa.EPISODE_LENGTH,
    tolerance_mg: float = 2.0,
    world: World = NOMINAL,
) -> EvalSummary:
    """Same seed → same loads, speeds and noise for every controller (common random numbers)."""
    velocity_cfg = VelocityConfig()
    errors, steps, loads, velocities = [], [], [], []
    for i in range(episodes):
        load_rng = np.random.default_rng([seed, i, 0])
        draw = domain.aimed_load(material, load_rng, target_mg, world.dispense)
        estimate = draw.load.mass_mg(material) * float(np.exp(load_rng.normal(0.0, domain.AIMED_ESTIMATE_SD)))
        velocity = episode_velocity(speed, i, draw.scoop_pitch_deg, velocity_cfg)
        ep = DispenseEpisode(
            material,
            draw.load.copy(),
            target_mg,
            velocity,
            np.random.default_rng([seed, i, 1]),
            episode_length=episode_length,
            params=world.dispense,
            sensor=world.sensor,
            load_estimate_mg=estimate,
        )
        run_episode(ep, controller, reset)
        errors.append(ep.error_mg)
        steps.append(ep.steps)
        loads.append(draw.load.mass_mg(material))
        velocities.append(velocity)
    err = np.asarray(errors)
    abs_err = np.abs(err)
    slow = VelocityConfig.factor(velocity_cfg.slow).velocity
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
        speed=speed,
        slow_share=float(np.mean(np.isclose(velocities, slow))),
    )
