"""Issue 16's planner in the scoop loop: `weigh --scoop-planner cem` on the simulated lab's carved bed,
strokes kept inside the walls and the safe zone, and depletion raised before a stroke is wasted."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from powderbot.controller import motions
from powderbot.controller.cli.main import main
from powderbot.controller.controller import WeighingController
from powderbot.controller.events import Event, EventBus
from powderbot.controller.lab.config import LabConfig, default_lab_text, load_lab
from powderbot.controller.lab.devices import build_devices
from powderbot.controller.lab.surface import bed_surface
from powderbot.controller.policies import load_policy
from powderbot.controller.results import JobRequest, JobResult, Outcome
from powderbot.controller.scoop_loop import ScoopVerdict
from powderbot.controller.scoop_planner import ScoopPlanner, build_scoop_planner, constraints_for, onnx_predictor
from powderbot.drivers.clock import LoopClock
from powderbot.drivers.devices import Devices
from powderbot.drivers.lab.materials import Material, builtin_library
from powderbot.drivers.sim.surface import SimBedSurface
from powderbot.models.flip_actions import DispenseContext
from powderbot.models.scoopmodel.planner import MassPredictor

pytestmark = pytest.mark.simtime
LAB = load_lab()
POLICY = load_policy(LAB.dispense.policy_model)


def planned_controller(
    material: str, predict: MassPredictor | None = None, lab: LabConfig = LAB, **kwargs: Any
) -> tuple[WeighingController, Devices, list[tuple[str, dict[str, Any]]]]:
    m = builtin_library().get(material)
    devices = build_devices(lab, m, LoopClock(), seed=5, **kwargs)
    planner = ScoopPlanner(lab, bed_surface(lab, devices), predict or onnx_predictor(lab.scoop.planner_model, m), 5)
    events = EventBus(log_events=False)
    seen: list[tuple[str, dict[str, Any]]] = []
    original = events.emit

    def record(kind: str, **data: Any) -> Event:
        seen.append((kind, data))
        return original(kind, **data)

    events.emit = record  # type: ignore[method-assign]
    return WeighingController(lab, devices, POLICY, events, scoop_planner=planner), devices, seen


async def test_cem_plans_each_stroke_on_the_carved_bed_and_the_job_ends_judged() -> None:
    controller, devices, seen = planned_controller("sugar")
    world = devices.sim.world  # type: ignore[union-attr]
    before = world.bed.volume_mm3()  # type: ignore[union-attr]
    result = await controller.run_job(JobRequest("sugar", 15.0))
    assert result.outcome in (Outcome.OK, Outcome.OUT_OF_TOLERANCE), result.summary()
    plans = [d for k, d in seen if k == "scoop_plan"]
    assert len(plans) == len(result.scoop_attempts) >= 1 and all(p["reachable"] for p in plans)
    # Each attempt records the planned stroke, not Algorithm 2's θ/D at point A.
    for plan, attempt in zip(plans, result.scoop_attempts, strict=True):
        assert (attempt.pitch_deg, attempt.depth_mm, attempt.length_mm) == (
            plan["pitch_deg"],
            plan["depth_mm"],
            plan["length_mm"],
        )
    # The world scooped from its height field: the bed lost what the strokes took and is carved.
    bed = world.bed
    assert bed is not None and bed.volume_mm3() < before
    assert world.container_mass_mg == pytest.approx(bed.mass_mg(world.material), rel=1e-9)
    assert np.ptp(bed.height_mm[bed.mask]) > 0.05  # no longer level (the trench relaxes to the AoR)


def test_weigh_cli_runs_a_job_with_the_cem_planner(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(
        ["weigh", "--material", "NaCl", "--target-mg", "20", "--scoop-planner", "cem", "--json", "--quiet",
         "--db", str(tmp_path / "r.sqlite")]
    )  # fmt: skip
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert code in (0, 1) and out["outcome"] in ("ok", "out_of_tolerance"), out


def test_cem_with_a_fixed_mode_is_refused_as_bad_usage(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(
        ["weigh", "--material", "NaCl", "--target-mg", "20", "--scoop-planner", "cem", "--mode", "fixed-high",
         "--db", str(tmp_path / "r.sqlite")]
    )  # fmt: skip
    assert code == 2 and "fixed stroke" in capsys.readouterr().err


def _greedy_for_plus_x(maps: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """A predictor that wants the stroke as far along +x and as long and deep as possible: the
    optimum presses against the wall, the floor and the safe zone."""
    mass: np.ndarray = 1000.0 + actions[:, 0] + actions[:, 5] + actions[:, 4]
    return mass


async def test_planned_strokes_stay_inside_the_walls_floor_and_safe_zone() -> None:
    station = LAB.locations.scoop_station
    # A safe zone that ends 10 mm past the container's axis: most of the +x half is out of bounds.
    zone = LAB.safe_zone.model_copy(update={"x_max_m": station.x_m + 0.010})
    lab = LAB.model_copy(update={"safe_zone": zone})
    controller, devices, _ = planned_controller("flour", _greedy_for_plus_x, lab=lab)
    planner = controller.scoop_planner
    assert planner is not None
    plans = [await planner.plan(2000.0, 0.0) for _ in range(5)]
    c = constraints_for(lab)
    limit = c.grid.inner_radius_mm - c.blade_half_length_mm
    for plan in plans:
        assert plan is not None
        end_x = plan.x_mm + plan.length_mm
        assert end_x <= 10.0 + 1e-9  # the safe zone's edge, container frame
        assert end_x > 10.0 - 3.0  # the greedy optimum is pressed against it, not far inside
        assert math.hypot(plan.x_mm, plan.y_mm) <= limit and math.hypot(end_x, plan.y_mm) <= limit
        floor_mm = (plan.start.z_m - LAB.container.bottom_z_m) * 1000.0 - plan.depth_mm
        assert floor_mm >= c.floor_clearance_mm - 1e-9
        # The controller's own checks (what the arm would be refused on) pass on the planned path.
        path = motions.scoop_path(plan.start, plan.pitch_deg, plan.depth_mm, plan.length_mm, LAB.scoop.waypoints)
        motions.check_scoop_in_container(path, lab.container, (station.x_m, station.y_m))
        motions.check_safe_zone(path, zone, "planned scoop")


def _at_most_5_mg(maps: np.ndarray, actions: np.ndarray) -> np.ndarray:
    return np.full(len(actions), 5.0)


@pytest.mark.parametrize(
    ("why", "predict", "fill_height_mm"),
    [
        ("no stroke is predicted to take the dose", _at_most_5_mg, None),
        ("the bed is below the shallowest feasible stroke", None, 2.0),
    ],
)
async def test_an_unreachable_payload_raises_depletion_without_a_stroke(
    why: str, predict: MassPredictor | None, fill_height_mm: float | None
) -> None:
    kwargs: dict[str, Any] = {} if fill_height_mm is None else {"fill_height_mm": fill_height_mm}
    controller, devices, seen = planned_controller("semolina", predict, **kwargs)
    world = devices.sim.world  # type: ignore[union-attr]
    before = world.bed.volume_mm3()  # type: ignore[union-attr]
    result = await controller.run_job(JobRequest("semolina", 15.0))
    assert result.outcome is Outcome.DEPLETED, why
    assert "scoop planner" in result.reason
    assert result.scoop_attempts == []
    assert not [e for e in world.events if e.kind == "scoop"]  # the blade never entered the bed
    assert world.bed.volume_mm3() == pytest.approx(before)  # type: ignore[union-attr]
    assert [d["reachable"] for k, d in seen if k == "scoop_plan"] == [False]
    assert any(k == "operator_alert" for k, _ in seen)


def test_fill_verdicts_move_the_goal_toward_the_band_and_no_further_than_the_step() -> None:
    planner = ScoopPlanner(LAB, SimBedSurface.__new__(SimBedSurface), _at_most_5_mg)
    s = LAB.scoop
    assert planner.initial_goal_mg(15.0) == pytest.approx(s.planner_load_factor * 15.0)
    up = planner.corrected_goal_mg(30.0, ScoopVerdict.UNDER, s.t_empty - 2.0)
    assert 30.0 < up <= 30.0 * s.planner_goal_step_max
    assert planner.corrected_goal_mg(30.0, ScoopVerdict.UNDER, 0.0) == pytest.approx(30.0 * s.planner_goal_step_max)
    down = planner.corrected_goal_mg(30.0, ScoopVerdict.OVER, s.t_clumps + 2.0)
    assert 30.0 / s.planner_goal_step_max <= down < 30.0
    # Nearer the band's middle, a smaller change.
    assert planner.corrected_goal_mg(30.0, ScoopVerdict.UNDER, s.t_empty - 1.0) < up
    assert planner.corrected_goal_mg(30.0, ScoopVerdict.ACCEPTED, 20.0) == 30.0


def test_scoopmodel_jobs_compares_the_methods_on_the_same_seed(tmp_path: Path) -> None:
    out = tmp_path / "jobs.json"
    assert main(["scoopmodel", "jobs", "--seeds", "1", "--only", "SiO2", "--json", "--out", str(out)]) == 0
    report = json.loads(out.read_text())
    rows = {r["method"]: r for r in report["summary"]}
    assert set(rows) == {"algorithm2", "algorithm2-bed", "cem"}
    assert all(r["jobs"] == 1 and r["mean_scoop_attempts"] >= 1 and r["mean_robot_s"] > 0 for r in rows.values())
    assert {j["seed"] for j in report["jobs"]} == {1}


def test_the_jobs_table_pools_each_method_over_powders_by_job_count() -> None:
    from powderbot.controller.research.experiments.scoop_planner_jobs import summary_markdown

    def row(material: str, jobs: int, attempts: float, error: float | None) -> dict[str, object]:
        return {"material": material, "method": "cem", "jobs": jobs, "mean_scoop_attempts": attempts,
                "mean_robot_s": 50.0, "mean_scoop_loop_s": 10.0, "ok": jobs - 1, "depleted": 1,
                "mean_abs_error_mg": error}

    table = summary_markdown([row("SiO2", 1, 1.0, 0.5), row("flour", 3, 3.0, 1.5), row("NaCl", 2, 1.0, None)])
    lines = table.splitlines()
    assert lines[0].startswith("| powder | method | jobs | scoop attempts |") and len(lines) == 2 + 3 + 1
    # 6 jobs: attempts (1 + 9 + 2) / 6; the error over the 4 jobs that have one: (0.5 + 4.5) / 4.
    assert lines[-1] == "| all | cem | 6 | 2.00 | 50.0 | 10.0 | 3/6 | 3 | 1.25 |"
    assert lines[4] == "| NaCl | cem | 2 | 1.00 | 50.0 | 10.0 | 1/2 | 1 | – |"


def test_the_lab_files_scoop_planner_setting_is_honoured(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    source = default_lab_text()
    assert 'planner = "cem"' in source  # the simulated lab plans its strokes
    lab_file = tmp_path / "lab.toml"
    lab_file.write_text(source.replace('planner = "cem"', 'planner = "algorithm2"'), encoding="utf-8")
    args = ["weigh", "--material", "NaCl", "--target-mg", "20", "--lab", str(lab_file), "--json", "--quiet",
            "--db", str(tmp_path / "r.sqlite")]  # fmt: skip
    assert main(args) in (0, 1)
    attempts = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["scoop_attempts"]
    assert (attempts[0]["pitch_deg"], attempts[0]["depth_mm"]) == (40.0, 15.0)  # Algorithm 2 from point A
    # A fixed mode on a planning lab scoops its fixed stroke; only the flag insists on the planner.
    fixed = ["weigh", "--material", "NaCl", "--target-mg", "20", "--mode", "fixed-high", "--quiet",
             "--db", str(tmp_path / "f.sqlite")]  # fmt: skip
    assert main(fixed) in (0, 1)
    assert main([*fixed, "--scoop-planner", "cem"]) == 2 and "fixed stroke" in capsys.readouterr().err


class _ContextRecorder:
    """The shipped policy, keeping every context the controller hands it."""

    def __init__(self) -> None:
        self.contexts: list[DispenseContext | None] = []

    def reset(self, context: DispenseContext | None = None) -> None:
        self.contexts.append(context)
        POLICY.reset(context)

    def act(self, w: float, pitch: float, goal: float) -> object:
        return POLICY.act(w, pitch, goal)


async def test_aiming_by_load_accepts_a_scoop_in_the_band_and_tells_the_policy_what_it_carries() -> None:
    controller, devices, seen = planned_controller("sugar")
    recorder = _ContextRecorder()
    controller.policy = recorder
    result = await controller.run_job(JobRequest("sugar", 15.0))
    band = next(d for k, d in seen if k == "load_band")
    assert band["lo_mg"] >= 15.0 * 1.25 and band["hi_mg"] > band["lo_mg"]
    accepted = result.scoop_attempts[-1]
    assert accepted.verdict == "accepted", result.summary()
    sugar = builtin_library().get("sugar")
    mass = accepted.p_fill / LAB.scoop.fill_percent_per_mm3 * sugar.bulk_density_g_per_cm3
    assert band["lo_mg"] <= mass <= band["hi_mg"]
    context = recorder.contexts[0]
    assert context is not None
    assert context.load_mg == pytest.approx(mass)  # nothing dispensed yet: the whole estimate
    assert context.angle_of_repose_deg == sugar.angle_of_repose_deg
    assert context.bulk_density_g_per_cm3 == sugar.bulk_density_g_per_cm3
    assert context.velocity == pytest.approx(LAB.velocity.factor(getattr(LAB.velocity, band["profile"])).velocity)
    assert result.dispense_velocity == band["profile"]
    # Every verdict of the loop is the mass rule's (not the global fill band).
    for a in result.scoop_attempts:
        m = a.p_fill / LAB.scoop.fill_percent_per_mm3 * sugar.bulk_density_g_per_cm3
        over = a.p_fill >= LAB.scoop.fill_saturation_percent or m > band["hi_mg"]
        assert a.verdict == ("under" if m < band["lo_mg"] else "over" if over else "accepted")


@pytest.mark.parametrize(
    ("history", "exhausted"),
    [(["under"], False), (["under", "under"], False), (["under", "under", "under"], True),
     (["under", "under", "over", "under", "under"], False), (["under", "accepted", "under"], False)],
)  # fmt: skip
def test_depletion_needs_the_planners_largest_stroke_to_under_scoop_again_and_again(
    history: list[str], exhausted: bool
) -> None:
    from powderbot.controller.scoop_loop import limit_unders

    count, done = 0, False
    for verdict in history:
        count, done = limit_unders(count, True, ScoopVerdict(verdict), LAB.scoop.depletion_confirmations)
    assert LAB.scoop.depletion_confirmations == 3 and done is exhausted
    assert limit_unders(2, False, ScoopVerdict.UNDER, 3) == (0, False)  # a stroke short of the limit: no count


@pytest.mark.parametrize(
    ("history", "dispensed"),
    [(["over"], False), (["over", "over"], True), (["over", "accepted"], False),
     (["over", "under", "over"], False), (["under", "under"], False)],
)  # fmt: skip
def test_an_over_scoop_at_the_goals_floor_is_dispensed_after_one_retry(history: list[str], dispensed: bool) -> None:
    from powderbot.controller.scoop_loop import floor_overs

    count, done = 0, False
    for verdict in history:
        count, done = floor_overs(count, True, ScoopVerdict(verdict), LAB.scoop.floor_over_confirmations)
    assert LAB.scoop.floor_over_confirmations == 2 and done is dispensed
    assert floor_overs(1, False, ScoopVerdict.OVER, 2) == (0, False)  # the goal can still go lower: no count


async def _light_world_job(
    material: str, target_mg: float, seed: int, lab: LabConfig = LAB, carry_scale: float = 1 / 3
) -> tuple[JobResult, list[tuple[str, dict[str, Any]]]]:
    """A job on a world whose spoon carries `carry_scale` of what the planner's model predicts, from a
    container 30 % full: the planner's largest stroke still under-scoops the band."""
    from powderbot.drivers.sim import physics
    from powderbot.drivers.sim.world import full_container_mass_g

    m = builtin_library().get(material)
    devices = build_devices(lab, m, LoopClock(), seed=seed, container_mass_g=0.3 * full_container_mass_g(lab, m),
                            physics_params=physics.DispenseParams(carry_scale=carry_scale))  # fmt: skip
    return await _recorded_job(lab, m, devices, target_mg, seed)


async def _recorded_job(
    lab: LabConfig, m: Material, devices: Devices, target_mg: float, seed: int
) -> tuple[JobResult, list[tuple[str, dict[str, Any]]]]:
    """One planned job on these devices, with every event it emitted."""
    seen: list[tuple[str, dict[str, Any]]] = []
    events = EventBus(log_events=False)
    original = events.emit

    def record(kind: str, **data: Any) -> Event:
        seen.append((kind, data))
        return original(kind, **data)

    events.emit = record  # type: ignore[method-assign]
    planner = build_scoop_planner(lab, m, devices, seed, None)
    controller = WeighingController(lab, devices, POLICY, events, scoop_planner=planner)
    try:
        result = await controller.run_job(JobRequest(m.name, target_mg, seed=seed))
    finally:
        await devices.close()
    return result, seen


async def test_a_spoon_that_carries_less_than_predicted_doses_from_short_scoops_and_tops_up() -> None:
    # A quarter of the predicted carry: no stroke reaches the band, yet the bed is far from spent.
    result, seen = await _light_world_job("SiO2", 30.0, 280649216, carry_scale=0.25)
    assert result.outcome is Outcome.OK, result.summary()
    kinds = [k for k, _ in seen if k in ("scoop_short_accepted", "spatula_short")]
    assert kinds == ["scoop_short_accepted", "spatula_short", "scoop_short_accepted"]
    first, topup = (d for k, d in seen if k == "scoop_short_accepted")
    short = next(d for k, d in seen if k == "spatula_short")
    assert LAB.scoop.short_load_fraction * 30.0 <= first["mass_mg"] < 30.0 and first["need_mg"] == 30.0
    assert short["vial"] == 0 and topup["need_mg"] == pytest.approx(30.0 - short["mass_mg"])  # only the rest
    assert all(a.verdict == "under" for a in result.scoop_attempts)  # judged short, dispensed all the same


async def test_a_short_scoop_below_the_share_of_the_dose_is_a_depletion_above_it_a_dose() -> None:
    # The same light-world 30 mg job: its largest stroke's scoop reads ~29 mg, so it is dispensed
    # when half the dose is enough, and the container is judged spent when the whole dose is asked.
    dosed, seen = await _light_world_job("SiO2", 30.0, 280649216)
    mass = next(d["mass_mg"] for k, d in seen if k == "scoop_short_accepted")
    assert 0.5 * 30.0 <= mass < 30.0 and dosed.outcome is Outcome.OK, dosed.summary()
    whole = LAB.model_copy(update={"scoop": LAB.scoop.model_copy(update={"short_load_fraction": 1.0})})
    refused, seen = await _light_world_job("SiO2", 30.0, 280649216, whole)
    assert refused.outcome is Outcome.DEPLETED and not [k for k, _ in seen if k == "scoop_short_accepted"]
    assert "under-scoop on the largest stroke the scoop planner finds" in refused.reason


def test_a_share_of_the_dose_counts_from_its_bound() -> None:
    from powderbot.controller.scoop_loop import carries_share

    assert carries_share(10.0, 20.0, 0.5) and not carries_share(9.99, 20.0, 0.5)


async def test_an_over_scoop_with_the_goal_at_the_bands_low_end_is_dispensed_not_repeated() -> None:
    # Pectin, 15 mg, seed 7: from the fourth scoop the goal is the band's low end, the plan is the
    # smallest stroke and its fill still reads over. A lower goal is refused, so the next plan is the
    # same stroke: after one retry the loop dispenses it (before, it repeated it to max_attempts, 20).
    result, seen = await _planned_job("pectin", 15.0, 7)
    band = next(d for k, d in seen if k == "load_band")
    plans = [d for k, d in seen if k == "scoop_plan"]
    assert [a.verdict for a in result.scoop_attempts] == ["under", "over", "over", "over", "over"], result.summary()
    assert [p["goal_mg"] == pytest.approx(band["lo_mg"]) for p in plans] == [False, False, False, True, True]
    assert result.outcome is Outcome.OK and result.dispense_steps


async def _planned_job(
    material: str, target_mg: float, seed: int
) -> tuple[JobResult, list[tuple[str, dict[str, Any]]]]:
    """One job on the shipped simulated lab, as `powderbot weigh --seed` runs it, with its events."""
    m = builtin_library().get(material)
    return await _recorded_job(LAB, m, build_devices(LAB, m, LoopClock(), seed=seed), target_mg, seed)
