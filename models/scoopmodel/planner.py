"""Choose a scoop for a desired spoon load: the cross-entropy method over eqn (1)'s action (thesis §2, [3]).

A candidate is (x, y, clearance, θ, D, L): where in the container to start, how far above the local
surface to put point A, and the stroke. Candidates that would put the blade into the wall or the
floor, leave the safe zone or the arm's reach are never scored; the rest are scored by how far the
predicted mass is from the goal, and the sampling distribution refits to the best few. Pure: the
height map, the predictor and the random generator come in, a plan comes out.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from powderbot.drivers.lab.heightgrid import ContainerGrid
from powderbot.drivers.lab.materials import Material
from powderbot.models.scoopmodel.features import (
    BLADE_LENGTH_MM,
    ScoopAction,
    action_features,
    local_height_maps,
    start_height_mm,
)

# maps (B, 14, 48) relative to A, actions (B, 6) → predicted mass (B,) in mg
MassPredictor = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclass(frozen=True)
class ActionRanges:
    """Bounds of the stroke (the lab file's [scoop] ranges) and of A's clearance above the surface."""

    pitch_deg: tuple[float, float] = (20.0, 60.0)
    depth_mm: tuple[float, float] = (12.0, 18.0)
    length_mm: tuple[float, float] = (21.0, 29.0)
    clearance_mm: tuple[float, float] = (0.0, 6.0)


@dataclass(frozen=True)
class ScoopConstraints:
    """Where the blade may go, in the container frame (mm)."""

    grid: ContainerGrid
    blade_half_length_mm: float = BLADE_LENGTH_MM / 2.0  # the wall check of motions.check_scoop_in_container
    floor_clearance_mm: float = 1.5  # the arm refuses a path within 1 mm of the floor
    safe_box_mm: tuple[float, float, float, float, float, float] | None = None  # x0, x1, y0, y1, z0, z1
    reach_centre_mm: tuple[float, float, float] | None = None  # the arm's shoulder, container frame
    reach_radius_mm: float | None = None

    def feasible(self, actions: np.ndarray) -> np.ndarray:
        """(B,) bool for actions (B, 6) = (x, y, z, θ, D, L)."""
        a = np.atleast_2d(actions)
        x, y, z, depth, length = a[:, 0], a[:, 1], a[:, 2], a[:, 4], a[:, 5]
        limit = self.grid.inner_radius_mm - self.blade_half_length_mm
        ok: np.ndarray = (np.hypot(x, y) <= limit) & (np.hypot(x + length, y) <= limit)
        ok &= z - depth >= self.floor_clearance_mm
        ok &= z <= self.grid.depth_mm
        t = np.linspace(0.0, 1.0, 11)[None, :]
        px = x[:, None] + t * length[:, None]
        py = np.repeat(y[:, None], t.shape[1], axis=1)
        pz = z[:, None] - 4.0 * depth[:, None] * t * (1.0 - t)
        if self.safe_box_mm is not None:
            x0, x1, y0, y1, z0, z1 = self.safe_box_mm
            ok &= ((px >= x0) & (px <= x1) & (py >= y0) & (py <= y1) & (pz >= z0) & (pz <= z1)).all(axis=1)
        if self.reach_centre_mm is not None and self.reach_radius_mm is not None:
            cx, cy, cz = self.reach_centre_mm
            ok &= (np.sqrt((px - cx) ** 2 + (py - cy) ** 2 + (pz - cz) ** 2) <= self.reach_radius_mm).all(axis=1)
        return ok


@dataclass(frozen=True)
class ScoopPlan:
    action: ScoopAction
    predicted_mg: float
    error_mg: float  # |predicted − goal|
    reachable: bool  # the goal is within tolerance of some feasible action's prediction
    iterations: int
    evaluated: int


def plan_scoop(
    predict: MassPredictor,
    height_mm: np.ndarray,
    valid: np.ndarray,
    goal_mg: float,
    constraints: ScoopConstraints,
    rng: np.random.Generator,
    *,
    ranges: ActionRanges = ActionRanges(),
    tolerance_mg: float = 1.0,
    samples: int = 200,
    elites: int = 20,
    iterations: int = 6,
) -> ScoopPlan:
    """CEM: sample candidates from a Gaussian over (x, y, clearance, θ, D, L), keep the feasible ones
    whose predicted mass is nearest the goal, refit, repeat; stop early once the elites agree on the goal.

    The first round is uniform over the container and the ranges, so the plan may start anywhere.
    """
    grid = constraints.grid
    r = grid.inner_radius_mm
    lo = np.array([-r, -r, ranges.clearance_mm[0], ranges.pitch_deg[0], ranges.depth_mm[0], ranges.length_mm[0]])
    hi = np.array([r, r, ranges.clearance_mm[1], ranges.pitch_deg[1], ranges.depth_mm[1], ranges.length_mm[1]])
    mean, sd = (lo + hi) / 2.0, (hi - lo) / 2.0
    best: tuple[float, np.ndarray, float] | None = None
    evaluated = 0
    rounds = 0
    for it in range(1, iterations + 1):
        rounds = it
        if best is None:  # uniform until something feasible turns up
            cand = rng.uniform(lo, hi, size=(samples * 3, 6))
        else:
            cand = np.clip(rng.normal(mean, sd, size=(samples, 6)), lo, hi)
        actions = _to_actions(cand, height_mm, valid, grid)
        ok = constraints.feasible(actions)
        if not ok.any():
            continue
        cand, actions = cand[ok][:samples], actions[ok][:samples]
        masses = np.asarray(predict(local_height_maps(height_mm, valid, grid, actions), actions), dtype=float)
        evaluated += len(actions)
        err = np.abs(masses - goal_mg)
        order = np.argsort(err)
        if best is None or err[order[0]] < best[0]:
            best = (float(err[order[0]]), actions[order[0]], float(masses[order[0]]))
        elite = cand[order[: min(elites, len(order))]]
        mean = elite.mean(axis=0)
        sd = np.maximum(elite.std(axis=0), (hi - lo) * 0.01)
        if err[order[min(elites, len(order)) - 1]] <= tolerance_mg:
            break
    if best is None:
        raise ValueError("no feasible scoop: the container, ranges and constraints leave no room for a stroke")
    error, action, predicted = best
    return ScoopPlan(ScoopAction.from_array(action), predicted, error, error <= tolerance_mg, rounds, evaluated)


def _to_actions(cand: np.ndarray, height_mm: np.ndarray, valid: np.ndarray, grid: ContainerGrid) -> np.ndarray:
    """(x, y, clearance, θ, D, L) → (x, y, z, θ, D, L), z = local surface under A + clearance."""
    z = start_height_mm(height_mm, valid, grid, cand[:, :2]) + cand[:, 2]
    return np.column_stack([cand[:, 0], cand[:, 1], z, cand[:, 3], cand[:, 4], cand[:, 5]])


def model_predictor(
    predict_fn: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]], material: Material
) -> MassPredictor:
    """Adapt a (maps, features) → (mass, H′) model (the ONNX `ScoopModel.predict`) to the planner."""

    def predict(maps: np.ndarray, actions: np.ndarray) -> np.ndarray:
        return predict_fn(maps, action_features(actions, material))[0]

    return predict
