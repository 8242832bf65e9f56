"""One FLIP dispensing episode over `DispenseModel`: the stepping code the env, eval and tests share.

No gymnasium or torch here, so `powderbot policy eval` and the accuracy test run on the runtime
dependencies alone. Each step inclines, then shakes, then reads the settled scale as the sim scale
would (true mass + N(0, noise), quantised to the readability). A world (`worlds.World`) may change
the physics constants (`physics.DispenseParams`) and the balance (`worlds.SensorParams`: readability,
noise, a per-episode zero offset and a settle lag); without one the episode is the nominal world.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from powderbot.controller.lab.config import DispenseConfig
from powderbot.controller.research.training.worlds import SensorParams
from powderbot.drivers.lab.materials import Material
from powderbot.drivers.settings import SimScaleSettings
from powderbot.drivers.sim import physics
from powderbot.models import flip_actions as fa


@dataclass
class StepResult:
    observation: np.ndarray
    reward: float
    done: bool
    reading_mg: float


@dataclass
class DispenseEpisode:
    """The spoon over the vial from θ_dispensing until success, overshoot or `episode_length` steps.

    The reward is the per-step FLIP reward; when the episode ends early the remaining steps are
    credited with the final state's reward, because the mass is then frozen: without that an
    overshoot would end the stream of negative rewards and look cheap (docs/decisions/0002).
    """

    material: Material
    load: physics.SpoonLoad
    goal_mg: float
    velocity: float
    rng: np.random.Generator
    dispense: DispenseConfig = field(default_factory=DispenseConfig)
    scale: SimScaleSettings = field(default_factory=SimScaleSettings)
    episode_length: int = fa.EPISODE_LENGTH
    params: physics.DispenseParams = physics.DEFAULT_DISPENSE_PARAMS
    sensor: SensorParams | None = None  # None: the sim balance's readability and noise (`scale`)
    # What the controller believes the spoon carries (its scoop's predicted mass); None: the truth.
    load_estimate_mg: float | None = None

    def __post_init__(self) -> None:
        if self.sensor is None:
            self.sensor = SensorParams.from_settings(self.scale)
        self.pitch_deg = self.dispense.pitch_start_deg
        self.model = physics.DispenseModel(self.material, self.load.copy(), self.pitch_deg, self.rng, self.params)
        self.vial_mg = 0.0
        self._last_step_mg = 0.0
        # Drawn only when the world has a drift, so the nominal world keeps its random stream.
        sd = self.sensor.zero_offset_sd_mg
        self.zero_offset_mg = float(self.rng.normal(0.0, sd)) if sd > 0.0 else 0.0
        self.reading_mg = self.read_scale()
        self.steps = 0
        estimate = self.load.mass_mg(self.material) if self.load_estimate_mg is None else self.load_estimate_mg
        self.context = fa.DispenseContext.for_material(self.material, estimate, self.velocity)

    def read_scale(self) -> float:
        sensor = self.sensor
        assert sensor is not None
        value = self.vial_mg + self.zero_offset_mg - sensor.settle_lag * self._last_step_mg
        value += self.rng.normal(0.0, sensor.noise_mg)
        step = sensor.readability_mg
        return round(round(value / step) * step, 6)

    def observation(self) -> np.ndarray:
        return fa.observation(self.reading_mg, self.pitch_deg, self.goal_mg, self.context)

    def step(self, a1: float, a2: float) -> StepResult:
        act = fa.to_physical(a1, a2)
        new_pitch = fa.apply_incline(
            self.pitch_deg, act.incline_deg, self.dispense.pitch_min_deg, self.dispense.pitch_max_deg
        )
        before = self.vial_mg
        if new_pitch != self.pitch_deg:
            self.vial_mg += self.model.tilt_to(new_pitch, self.velocity)
            self.pitch_deg = new_pitch
        if act.shake_mm > 0.0:
            self.vial_mg += self.model.shake(act.shake_mm, self.velocity)
        self._last_step_mg = self.vial_mg - before
        self.steps += 1
        self.reading_mg = self.read_scale()
        # Success and overshoot are judged on the reading, as the controller would.
        done = fa.is_done(self.reading_mg, self.goal_mg, 0) or self.steps >= self.episode_length
        reward = fa.step_reward(self.vial_mg, self.goal_mg, self.steps)
        if done:
            for k in range(self.steps + 1, self.episode_length + 1):
                reward += fa.step_reward(self.vial_mg, self.goal_mg, k)
        return StepResult(self.observation(), reward, done, self.reading_mg)

    @property
    def error_mg(self) -> float:
        """Signed true error (vial − goal); the scale reads it to within its noise."""
        return self.vial_mg - self.goal_mg
