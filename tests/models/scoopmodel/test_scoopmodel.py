"""The scoop model's runtime side (issue 16): local maps, the geometric baseline, CEM, the ONNX runtime.
None of these need torch."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from powderbot.drivers.lab.heightgrid import ContainerGrid
from powderbot.drivers.lab.materials import builtin_library
from powderbot.models.scoopmodel.baseline import baseline_predict
from powderbot.models.scoopmodel.features import (
    ACTION_DIM,
    MAP_COLS,
    MAP_ROWS,
    action_features,
    edge_heights_mm,
    local_height_maps,
)
from powderbot.models.scoopmodel.planner import ActionRanges, ScoopConstraints, plan_scoop
from powderbot.models.scoopmodel.runtime import ScoopModel, ScoopModelError

GRID = ContainerGrid()
FLOUR = builtin_library().get("flour")


def flat(height_mm: float = 17.0) -> tuple[np.ndarray, np.ndarray]:
    mask = GRID.inside_mask()
    return np.where(mask, height_mm, np.nan), mask


def test_local_map_is_relative_to_the_start_point_and_the_wall_reads_as_the_rim() -> None:
    h, valid = flat(17.0)
    centre = local_height_maps(h, valid, GRID, np.array([[-12.5, 0.0, 20.0, 40, 15, 25]]))[0]
    assert centre.shape == (MAP_ROWS, MAP_COLS)
    assert np.allclose(centre[:, :30], -3.0, atol=1e-5)  # the bed is 3 mm below A
    # 40 mm ahead of A = −12.5 + 39.5 > 23: the last columns are wall, at the rim's height.
    assert np.allclose(centre[:, -1], GRID.depth_mm - 20.0)
    near_wall = local_height_maps(h, valid, GRID, np.array([[0.0, 15.0, 20.0, 40, 15, 25]]))[0]
    assert (near_wall == GRID.depth_mm - 20.0).sum() > (centre == GRID.depth_mm - 20.0).sum()


def test_action_features_carry_sin_and_cos_of_the_pitch() -> None:
    f = action_features(np.array([[0, 0, 20, 30.0, 15, 25], [0, 0, 20, 60.0, 15, 25]]), FLOUR)
    assert f.shape == (2, ACTION_DIM)
    assert f[0, 3] == pytest.approx(0.5) and f[1, 4] == pytest.approx(0.5)


def test_the_baseline_rises_with_depth_and_stops_at_the_payload() -> None:
    h, valid = flat(17.0)
    masses = []
    for depth in (6.0, 10.0, 14.0, 18.0):
        a = np.array([[-12.5, 0.0, 20.0, 40.0, depth, 25.0]])
        m, after = baseline_predict(local_height_maps(h, valid, GRID, a), a, FLOUR.density_mg_per_mm3, 1e9)
        masses.append(float(m[0]))
    assert masses == sorted(masses) and masses[0] > 0.0 and masses[-1] > 2.0 * masses[0]
    # 3 mm above the bed, depth 14: the parabolic segment is ⅔·chord·penetration × 6 mm wide.
    t = np.roots([56.0, -56.0, 3.0])
    chord = abs(t[0] - t[1]) * 25.0
    assert masses[2] == pytest.approx(6.0 * (2 / 3) * chord * 11.0 * FLOUR.density_mg_per_mm3, rel=0.1)
    a = np.array([[-12.5, 0.0, 20.0, 40.0, 18.0, 25.0]])
    capped, _ = baseline_predict(local_height_maps(h, valid, GRID, a), a, FLOUR.density_mg_per_mm3, 20.0)
    assert capped[0] == 20.0


def test_the_baseline_carves_the_map_down_to_the_edge_only_under_the_blade() -> None:
    h, valid = flat(17.0)
    a = np.array([[-12.5, 0.0, 20.0, 40.0, 15.0, 25.0]])
    maps = local_height_maps(h, valid, GRID, a)
    _, after = baseline_predict(maps, a, 1.0, 1e9)
    edge, inside = edge_heights_mm(a)
    assert np.all(after[0][~inside[0]] == maps[0][~inside[0]])
    assert np.all(after[0][inside[0]] <= maps[0][inside[0]])
    assert after[0][inside[0]].min() == pytest.approx(edge[0][inside[0]].min())


def known_model(maps: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """A made-up predictor with a known optimum: mass grows with depth and falls with pitch."""
    mass: np.ndarray = 4.0 * actions[:, 4] * np.cos(np.radians(actions[:, 3])) + 0.0 * maps.sum(axis=(1, 2))
    return mass


@pytest.mark.parametrize("goal_mg", [30.0, 45.0, 60.0])
def test_cem_finds_a_feasible_action_whose_prediction_meets_the_goal(goal_mg: float) -> None:
    h, valid = flat(17.0)
    constraints = ScoopConstraints(GRID)
    plan = plan_scoop(known_model, h, valid, goal_mg, constraints, np.random.default_rng(0), tolerance_mg=0.5)
    a = plan.action
    assert plan.reachable and abs(known_model(np.zeros((1, 1, 1)), a.as_array()[None])[0] - goal_mg) <= 0.5
    assert constraints.feasible(a.as_array()[None])[0]
    ranges = ActionRanges()
    assert ranges.pitch_deg[0] <= a.pitch_deg <= ranges.pitch_deg[1]
    assert ranges.depth_mm[0] <= a.depth_mm <= ranges.depth_mm[1]
    assert 17.0 <= a.z_mm <= 17.0 + ranges.clearance_mm[1] + 1e-9


def test_cem_says_when_no_feasible_scoop_reaches_the_goal() -> None:
    h, valid = flat(17.0)
    plan = plan_scoop(known_model, h, valid, 500.0, ScoopConstraints(GRID), np.random.default_rng(1))
    assert not plan.reachable and plan.error_mg > 100.0


def test_feasibility_refuses_the_wall_the_floor_and_the_safe_box() -> None:
    c = ScoopConstraints(GRID, safe_box_mm=(-30, 30, -30, 30, 3.0, 60))
    ok = np.array([-12.5, 0.0, 20.0, 40, 15, 25])
    wall = np.array([0.0, 0.0, 20.0, 40, 15, 25])  # ends at x = 25 > 23 − 6
    floor = np.array([-12.5, 0.0, 14.0, 40, 15, 25])  # edge 1 mm below the floor
    box = np.array([-12.5, 0.0, 17.0, 40, 15, 25])  # edge 2 mm above the floor, under the box's 3 mm
    assert c.feasible(np.stack([ok, wall, floor, box])).tolist() == [True, False, False, False]
    c_reach = ScoopConstraints(GRID, reach_centre_mm=(-500.0, 0.0, 300.0), reach_radius_mm=560.0)
    assert c_reach.feasible(np.stack([ok]))[0] == (np.hypot(512.5, 280.0) <= 560.0)


def test_the_runtime_refuses_a_missing_or_foreign_model(tmp_path: Path) -> None:
    with pytest.raises(ScoopModelError, match="not found"):
        ScoopModel(tmp_path / "none.onnx")
    onnx = pytest.importorskip("onnx", reason="onnx builds the foreign test graph")
    from onnx import TensorProto, helper

    x = helper.make_tensor_value_info("obs", TensorProto.FLOAT, [1, 2])
    y = helper.make_tensor_value_info("act", TensorProto.FLOAT, [1, 2])
    graph = helper.make_graph([helper.make_node("Identity", ["obs"], ["act"])], "g", [x], [y])
    path = tmp_path / "foreign.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), str(path))
    with pytest.raises(ScoopModelError, match="expected inputs"):
        ScoopModel(path)
