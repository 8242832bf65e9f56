"""The FLIP observation, action and reward scaling: the ONE definition the env, exporter and runtime share.

The numbers are the authors' (shared/reference/method-details.md). A policy trained with one scaling
and run with another would silently dispense the wrong amounts, so the exporter writes
`SCALING_METADATA` into the ONNX file and the runtime refuses a model whose copy differs.
Numpy only: the controller imports this at runtime.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

OBS_DIM = 8
ACT_DIM = 2
# An actor with memory sees [o_t, o_{t−1}, a_{t−1}]: the authors' LSTM branch reads [state, last
# action]; one step of history is the part of it that says how the powder answered the last action.
MEMORY_KIND = "prev_obs_action"
MEMORY_INPUT_DIM = 2 * OBS_DIM + ACT_DIM
# A recurrent actor (RecurrentPPO's LSTM) takes o_t alone and carries (h, c) between steps.
LSTM_MEMORY_KIND = "lstm"
NO_ACTION = (0.0, -1.0)  # a₁ = 0: no incline, a₂ = −1: no shake; "before the first step"
MASS_OBS_SCALE = 0.5  # w / 2, masses in mg
PITCH_OBS_SCALE = 5.0  # 5 · pitch in radians
LOAD_OBS_SCALE = 0.05  # load / 20: 20–250 mg → 1–12.5, the size of the other inputs
AOR_OBS_CENTRE_DEG, AOR_OBS_SPAN_DEG = 40.0, 10.0  # (AoR − 40°) / 10°
SIZE_OBS_LOG10_CENTRE = 2.0  # log10(particle size / µm) − 2
VELOCITY_OBS_REFERENCE = 0.25  # dynamics factor / the authors' default profile's
INCLINE_MAX_DEG = 3.0  # a₁ ∈ [−1, 1] → −3° … +3°
SHAKE_SCALE_M = 1.0 / 65.0  # a₂ ∈ [−1, 1] → ((a₂+1)/2)/65 m
SHAKE_MIN_MM = 0.9  # shorter shakes are not worth a motion: skipped
PITCH_MIN_DEG = 0.0
PITCH_MAX_DEG = 45.0
EPISODE_LENGTH = 10
ERROR_THRESHOLD_MG = 1.0
REWARD_BONUS = 1.0
REWARD_GROWTH = 1.1  # ρ of the paper's R·ρ^N
SCALING_VERSION = "flip-scaling-2"

# Written into the ONNX metadata and compared on load (strings, as ONNX metadata_props are).
SCALING_METADATA: dict[str, str] = {
    "flip.scaling_version": SCALING_VERSION,
    "flip.observation": (
        "[w_current_mg*0.5, pitch_rad*5.0, w_goal_mg*0.5, load_left_mg*0.05, (aor_deg-40)/10, "
        "bulk_density_g_cm3, log10(particle_size_um)-2, velocity/0.25]; "
        "load_left_mg = max(0, load_mg - (w_current_mg - start_mg))"
    ),
    "flip.action": "incline_deg=-3+(a1+1)/2*6; shake_mm=(a2+1)/2/65*1000; a in [-1,1]",
}


@dataclass(frozen=True)
class DispenseAction:
    """One dispensing step in robot units, from the ONNX policy or the scripted baseline alike."""

    incline_deg: float  # pitch change
    shake_mm: float  # 0.0: no shake (amplitudes under 0.9 mm are skipped)
    raw: tuple[float, float]  # (a1, a2) in [−1, 1] as the policy gave them


class PowderFeatures(Protocol):
    """The table features of a powder the policy sees (a `Material` has them)."""

    @property
    def angle_of_repose_deg(self) -> float: ...
    @property
    def bulk_density_g_per_cm3(self) -> float: ...
    @property
    def particle_size_um(self) -> float: ...


@dataclass(frozen=True)
class DispenseContext:
    """What the policy knows of an episode beyond the balance: the load it carries and the powder.

    The authors' observation has none of it, so one first action served every load and powder,
    and a shake, which releases a share of the load, overshot with a large one. `load_mg` is the
    estimate at the episode's start (the scoop's predicted mass, or what is left of it after
    earlier episodes); `start_mg` is the balance reading then (0 after a tare, the dose so far when
    topping up), so what has left the spoon since is `w − start_mg`.
    """

    load_mg: float
    angle_of_repose_deg: float
    bulk_density_g_per_cm3: float
    particle_size_um: float
    velocity: float  # the dispensing profile's dynamics factor
    start_mg: float = 0.0

    def load_left_mg(self, w_current_mg: float) -> float:
        return max(0.0, self.load_mg - (w_current_mg - self.start_mg))

    @classmethod
    def for_material(
        cls, material: PowderFeatures, load_mg: float, velocity: float, start_mg: float = 0.0
    ) -> DispenseContext:
        """The context of a powder from the material library (its Table 1 features)."""
        return cls(
            load_mg,
            material.angle_of_repose_deg,
            material.bulk_density_g_per_cm3,
            material.particle_size_um,
            velocity,
            start_mg,
        )


def observation(w_current_mg: float, pitch_deg: float, w_goal_mg: float, context: DispenseContext) -> np.ndarray:
    """The policy input (`SCALING_METADATA["flip.observation"]`) as float32."""
    c = context
    return np.array(
        [
            w_current_mg * MASS_OBS_SCALE,
            math.radians(pitch_deg) * PITCH_OBS_SCALE,
            w_goal_mg * MASS_OBS_SCALE,
            c.load_left_mg(w_current_mg) * LOAD_OBS_SCALE,
            (c.angle_of_repose_deg - AOR_OBS_CENTRE_DEG) / AOR_OBS_SPAN_DEG,
            c.bulk_density_g_per_cm3,
            math.log10(max(c.particle_size_um, 1e-3)) - SIZE_OBS_LOG10_CENTRE,
            c.velocity / VELOCITY_OBS_REFERENCE,
        ],
        dtype=np.float32,
    )


def incline_deg(a1: float) -> float:
    """Δθ = −3° + (a₁+1)/2 · 6°, with a₁ clipped to [−1, 1]."""
    a = min(1.0, max(-1.0, float(a1)))
    return -INCLINE_MAX_DEG + (a + 1.0) / 2.0 * 2.0 * INCLINE_MAX_DEG


def shake_mm(a2: float) -> float:
    """((a₂+1)/2)/65 m in mm (0–15.4 mm); amplitudes under 0.9 mm are skipped and returned as 0."""
    a = min(1.0, max(-1.0, float(a2)))
    amplitude = (a + 1.0) / 2.0 * SHAKE_SCALE_M * 1000.0
    return amplitude if amplitude >= SHAKE_MIN_MM else 0.0


def to_physical(a1: float, a2: float) -> DispenseAction:
    """The action (a1, a2) of the network's output space in robot units."""
    return DispenseAction(incline_deg(a1), shake_mm(a2), (a1, a2))


def apply_incline(pitch_deg: float, incline: float, lo: float = PITCH_MIN_DEG, hi: float = PITCH_MAX_DEG) -> float:
    """The new pitch; a step that would leave [lo, hi] is skipped (pitch unchanged), as the authors do."""
    new = pitch_deg + incline
    return new if lo <= new <= hi else pitch_deg


def step_reward(w_mg: float, w_goal_mg: float, step: int) -> float:
    """(−|w − w_goal| + 1 if within 1 mg) · 1.1^min(step, 10): later steps weigh more."""
    error = abs(w_mg - w_goal_mg)
    r = -error + (REWARD_BONUS if error < ERROR_THRESHOLD_MG else 0.0)
    return r * REWARD_GROWTH ** min(step, EPISODE_LENGTH)


def is_done(
    w_mg: float,
    w_goal_mg: float,
    step: int,
    threshold_mg: float = ERROR_THRESHOLD_MG,
    episode_length: int = EPISODE_LENGTH,
) -> bool:
    """Stop within 1 mg, on overshoot (more than 1 mg over: powder cannot be taken back) or after 10 steps.

    The one stopping rule of training and of the controller's dispense loop (Algorithm 2, lines 27–33).
    """
    error = w_mg - w_goal_mg
    return abs(error) < threshold_mg or error > threshold_mg or step >= episode_length


def memory_input(obs: np.ndarray, prev_obs: np.ndarray | None, prev_action: tuple[float, float] | None) -> np.ndarray:
    """[o_t, o_{t−1}, a_{t−1}] as float32; at the first step o_{t−1} = o_t and a_{t−1} = `NO_ACTION`."""
    prev = obs if prev_obs is None else prev_obs
    action = NO_ACTION if prev_action is None else prev_action
    return np.concatenate([obs, prev, np.asarray(action, dtype=np.float32)]).astype(np.float32)


def check_observation(obs: np.ndarray, dim: int = OBS_DIM) -> None:
    """Raise ValueError for a wrong shape or a non-finite value (a broken scale must not move the arm)."""
    if obs.shape[-1] != dim:
        raise ValueError(f"observation must have {dim} values, got shape {obs.shape}")
    if not np.all(np.isfinite(obs)):
        raise ValueError(f"observation contains NaN or inf: {obs.tolist()}")
