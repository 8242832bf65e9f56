"""The weighing controller's decisions, pinned as behaviour (issue 22), on a bench of fakes.

Every job here runs on simulated time against scripted devices: the fill of each scoop, what each
shake pours and how the balance answers are set by the test, so nothing depends on the simulated
physics. The tests pin what the controller decides (outcomes, reasons, the order of its stages and
of the device calls, the events it emits), never milligrams of a simulated powder.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable, MutableMapping
from typing import Any

import pytest

from powderbot.controller.audio_settle import StepListener
from powderbot.controller.controller import RetreatIncomplete, WeighingController, validate_request
from powderbot.controller.lab.config import LabConfig
from powderbot.controller.results import JobRejected, JobRequest, JobResult, Outcome
from powderbot.controller.scoop_loop import ScoopParams, ScoopVerdict
from powderbot.drivers.errors import DeviceFault
from powderbot.drivers.protocols import (
    DynamicsFactor,
    ToolPose,
)
from powderbot.statecharts.model import WeighingEvent
from tests.controller.cell import LAB, SIM_LIMIT_S, Cell, ScriptedPolicy, lab_with

pytestmark = pytest.mark.simtime

DISPENSE = ["execute_dispense_prepare", "execute_dispense_step", "execute_dispense_settle"]
FIRST = ["execute_loadContainer", "execute_graspTool", "execute_scoopLoop_scoop", "execute_scoopLoop_measure"]


# --- refusing a job before anything moves -----------------------------------------------------------
def _rejected(request: JobRequest, lab: LabConfig = LAB) -> JobRejected:
    with pytest.raises(JobRejected) as info:
        validate_request(lab, request)
    return info.value


def test_a_target_that_is_not_a_finite_number_is_refused_naming_target_mg() -> None:
    for bad in (float("nan"), float("inf"), "15"):
        error = _rejected(JobRequest("sugar", bad))  # type: ignore[arg-type]
        assert error.field == "target_mg"
        assert str(error) == f"target_mg must be a finite number, got {bad!r}"


def test_a_target_outside_the_labs_range_is_refused_with_the_range_and_the_lab_file() -> None:
    for bad in (4.99, 50.01):
        error = _rejected(JobRequest("sugar", bad))
        assert error.field == "target_mg"
        assert str(error) == (
            f"target {bad} mg is outside this lab's range [5.0, 50.0] mg (<builtin sim_lab.toml>, [dispense])"
        )


def test_targets_exactly_at_the_labs_range_limits_are_accepted() -> None:
    validate_request(LAB, JobRequest("sugar", 5.0))
    validate_request(LAB, JobRequest("sugar", 50.0))
    validate_request(LAB, JobRequest("sugar", 7))  # an int is a number


def test_a_tolerance_must_be_positive_and_no_larger_than_the_target() -> None:
    for bad in (0.0, -1.0, 15.5):
        error = _rejected(JobRequest("sugar", 15.0, tolerance_mg=bad))
        assert error.field == "tolerance_mg"
        assert str(error) == f"tolerance_mg must be in (0, target_mg], got {bad}"
    validate_request(LAB, JobRequest("sugar", 15.0, tolerance_mg=15.0))
    validate_request(LAB, JobRequest("sugar", 15.0, tolerance_mg=0.1))
    validate_request(LAB, JobRequest("sugar", 15.0, tolerance_mg=None))


def test_an_unknown_mode_is_refused_naming_mode_and_the_known_ones() -> None:
    error = _rejected(JobRequest("sugar", 15.0, mode="turbo"))
    assert error.field == "mode"
    known = "adaptive-dual, adaptive-dual-pitch, adaptive-high"
    assert str(error).startswith(f"unknown mode 'turbo'; expected one of {known}")
    assert error.__cause__ is None and error.__suppress_context__


async def test_a_refused_job_moves_nothing_and_leaves_the_controller_off(make_cell: Callable[..., Cell]) -> None:
    cell = make_cell()
    with pytest.raises(JobRejected, match="target"):
        await cell.run(JobRequest("sugar", 500.0))
    assert cell.bench.calls == [] and cell.controller.state == "off"


def test_a_batch_needs_a_vial_and_no_more_vials_than_the_rack_holds(make_cell: Callable[..., Cell]) -> None:
    controller = make_cell().controller
    with pytest.raises(JobRejected, match="^a batch needs at least one vial$") as info:
        controller.validate_batch([])
    assert info.value.field == "vials"
    nine = [JobRequest("sugar", 10.0) for _ in range(9)]
    with pytest.raises(JobRejected) as info:
        controller.validate_batch(nine)
    assert info.value.field == "vials"
    assert str(info.value) == "9 vials asked for, the lab file lists 8 ([locations] vials, <builtin sim_lab.toml>)"
    controller.validate_batch(nine[:8])


def test_a_batch_doses_one_powder_in_one_mode_and_checks_every_target(make_cell: Callable[..., Cell]) -> None:
    controller = make_cell().controller
    for odd in (JobRequest("flour", 10.0), JobRequest("sugar", 10.0, mode="fixed-high")):
        with pytest.raises(JobRejected, match="^a batch doses one powder in one mode$") as info:
            controller.validate_batch([JobRequest("sugar", 10.0), odd])
        assert info.value.field == "vials"
    with pytest.raises(JobRejected) as info:
        controller.validate_batch([JobRequest("sugar", 10.0), JobRequest("sugar", 500.0)])
    assert info.value.field == "target_mg"


# --- a whole job -----------------------------------------------------------------------------------
async def test_power_on_connects_every_device_then_activates_and_opens_the_gripper(
    make_cell: Callable[..., Cell],
) -> None:
    cell = make_cell()
    await asyncio.wait_for(cell.controller.power_on_if_needed(), SIM_LIMIT_S)
    assert cell.controller.state == "idle"
    assert [c[0] for c in cell.bench.calls] == [
        "arm.connect",
        "gripper.connect",
        "scale.connect",
        "camera.connect",
        "gripper.activate",
        "gripper.open",
    ]
    await asyncio.wait_for(cell.controller.power_on_if_needed(), SIM_LIMIT_S)  # already on: nothing again
    assert len(cell.bench.calls) == 6


async def test_a_job_runs_the_stages_in_order_and_ends_ok_within_tolerance(make_cell: Callable[..., Cell]) -> None:
    cell = make_cell(pour_mg=5.0)  # 5, 10, 15 mg: on target after three steps
    result = await cell.run(JobRequest("sugar", 15.0, id="j1"))
    assert result.outcome is Outcome.OK and result.reason == ""
    assert (result.job_id, result.material, result.target_mg, result.mode) == ("j1", "sugar", 15.0, "adaptive-dual")
    assert result.tolerance_mg == LAB.dispense.tolerance_mg  # the lab's when the job names none
    assert result.state_trace == [
        *FIRST,
        "execute_transfer",
        *DISPENSE,
        "execute_dispense_step",
        "execute_dispense_settle",
        "execute_dispense_step",
        "execute_dispense_settle",
        "execute_unload",
        "complete",
        "idle",
    ]
    assert (result.final_mg, result.error_mg) == (15.0, 0.0)
    assert [s.reading_mg for s in result.dispense_steps] == [5.0, 10.0, 15.0]
    assert [s.error_mg for s in result.dispense_steps] == [-10.0, -5.0, 0.0]
    assert [s.index for s in result.dispense_steps] == [1, 2, 3]
    assert cell.controller.state == "idle" and cell.controller.job is None
    assert cell.controller.last_result is result
    assert cell.controller.events.job_id is None


async def test_a_job_records_robot_time_per_stage_and_in_total(make_cell: Callable[..., Cell]) -> None:
    cell = make_cell()
    result = await cell.run()
    stages = ["load_container", "grasp_tool", "scoop_loop", "transfer", "dispense", "unload"]
    assert list(result.durations_s) == stages
    assert all(result.durations_s[s] > 0.0 for s in stages)
    # The stages follow one another: their sum is the job's robot time up to the unload's end.
    assert sum(result.durations_s.values()) == pytest.approx(result.total_s, abs=1e-6)
    assert all(s.duration_s > 0.0 for s in result.dispense_steps)
    assert sum(s.duration_s for s in result.dispense_steps) < result.durations_s["dispense"]
    assert result.scoop_attempts[0].duration_s > 2.0  # the stroke and the 2 s measurement


async def test_the_procedure_moves_container_tool_vial_and_back_in_order(make_cell: Callable[..., Cell]) -> None:
    cell = make_cell()
    await cell.run()
    loc = LAB.locations
    grips = [c[1] for c in cell.bench.calls if c[0] in ("gripper.grip",)]
    opens = [c[1] for c in cell.bench.calls if c[0] == "gripper.open"][1:]  # after the power-on open
    assert grips == [
        loc.container_holder.pose().position(),
        loc.tool_holder.pose().position(),
        loc.scoop_station.pose().position(),
    ]
    assert opens == [
        loc.scoop_station.pose().position(),
        loc.tool_holder.pose().position(),
        loc.container_holder.pose().position(),
    ]
    assert cell.bench.pose.position() == loc.home.pose().position()
    assert not cell.controller.holding_tool and not cell.controller.container_at_station
    vial = loc.vials[0]
    dispensing = [p for p in cell.bench.moves() if (p.x_m, p.y_m, p.z_m) == (vial.x_m, vial.y_m, vial.z_m)]
    assert [p.pitch_deg for p in dispensing] == [0.0, 10.0, 12.0, 14.0, 16.0]  # level, θ_dispensing, +2° a step


async def test_each_dispense_step_inclines_then_shakes_at_the_jobs_dispensing_velocity(
    make_cell: Callable[..., Cell],
) -> None:
    cell = make_cell(fills=[22.0])  # accepted at θ = 40°: fast
    result = await cell.run()
    fast = LAB.velocity.factor(LAB.velocity.fast)
    shakes = [c for c in cell.bench.calls if c[0] == "shake"]
    assert [(amp, dyn) for _, amp, dyn in shakes] == [(0.005, fast)] * 3  # 5 mm, in metres
    assert result.dispense_velocity == "fast"
    assert [(s.raw_action, s.incline_deg, s.shake_mm) for s in result.dispense_steps] == [((0.25, -0.5), 2.0, 5.0)] * 3
    assert [s.pitch_deg for s in result.dispense_steps] == [12.0, 14.0, 16.0]
    assert cell.policy.resets == 1
    assert cell.policy.seen == [(0.0, 10.0, 15.0), (5.0, 12.0, 15.0), (10.0, 14.0, 15.0)]
    vial = LAB.locations.vials[0].pose().position()
    tilts = [(c[1].pitch_deg, c[2]) for c in cell.bench.calls if c[0] == "move" and c[1].position() == vial]
    assert tilts[1:] == [(10.0, fast), (12.0, fast), (14.0, fast), (16.0, fast)]  # to θ_dispensing, then each step


async def test_an_incline_past_the_labs_steepest_dispensing_pitch_is_skipped(make_cell: Callable[..., Cell]) -> None:
    result = await make_cell(lab_with(dispense={"pitch_max_deg": 13.0}), pour_mg=[5.0]).run()
    assert [s.pitch_deg for s in result.dispense_steps] == [12.0, 12.0, 12.0]


async def test_a_shake_under_a_millimetre_is_still_shaken(make_cell: Callable[..., Cell]) -> None:
    cell = make_cell(pour_mg=[15.0], policy=ScriptedPolicy(shake_mm=0.95))
    await cell.run()
    assert [c[1] for c in cell.bench.calls if c[0] == "shake"] == [pytest.approx(0.00095)]


async def test_a_step_whose_incline_would_leave_the_pitch_range_keeps_the_pitch_and_does_not_move(
    make_cell: Callable[..., Cell],
) -> None:
    policy = ScriptedPolicy(incline_deg=-11.0, shake_mm=0.0)  # 10° − 11° < θ_min = 0°; no shake
    cell = make_cell(pour_mg=5.0, policy=policy)
    result = await cell.run()
    assert [s.pitch_deg for s in result.dispense_steps] == [10.0] * LAB.dispense.episode_length
    assert not [c for c in cell.bench.calls if c[0] == "shake"]
    assert result.outcome is Outcome.OUT_OF_TOLERANCE and result.final_mg == 0.0
    vial = LAB.locations.vials[0]
    tilts = [p for p in cell.bench.moves() if (p.x_m, p.y_m, p.z_m) == (vial.x_m, vial.y_m, vial.z_m)]
    assert [p.pitch_deg for p in tilts] == [0.0, 10.0]  # level, θ_dispensing: no step moved


async def test_the_balance_is_tared_before_dispensing_and_its_reading_starts_the_count(
    make_cell: Callable[..., Cell],
) -> None:
    cell = make_cell()
    cell.bench.pan_mg = 123.0  # the empty vial
    result = await cell.run()
    assert result.final_mg == 15.0
    reading = cell.bus.of("scale_reading")
    assert reading == [{"mass_mg": 0.0, "stable": True, "why": "tare"}]
    tares = [c for c in cell.bench.calls if c[0] == "scale.tare"]
    assert tares == [("scale.tare", LAB.dispense.settle_timeout_s)]


async def test_the_tare_overlaps_the_transfer_and_is_sent_before_the_arm_moves(make_cell: Callable[..., Cell]) -> None:
    cell = make_cell()
    result = await cell.run()
    assert result.durations_s["transfer"] == pytest.approx(0.5)  # the fake arm's one move: the tare costs nothing
    names = [c[0] for c in cell.bench.calls]
    lift = max(i for i, c in enumerate(cell.bench.calls) if c[0] == "move" and c[3])  # the last lift
    assert names[lift + 1] == "scale.tare"  # sent first, then the arm travels while the balance tares
    assert names[lift + 2] == "move" and names.index("scale.tared") > lift + 2

    serial = make_cell(lab_with(throughput={"overlap_tare": False}))
    await serial.run()
    calls = serial.bench.calls
    tare = [c[0] for c in calls].index("scale.tare")
    vial = LAB.locations.vials[0]
    assert calls[tare - 1][0] == "move" and calls[tare - 1][1].position() == (vial.x_m, vial.y_m, vial.z_m)
    assert calls[tare] == ("scale.tare", LAB.dispense.settle_timeout_s)


async def test_a_stable_reading_is_confirmed_by_a_second_that_agrees(make_cell: Callable[..., Cell]) -> None:
    cell = make_cell(pour_mg=[15.0])
    # The first stable reading after the shake is 0.5 mg off, the next 0.15 mg: the second agrees.
    cell.bench.readings = [0.5, 0.0, 0.15]
    result = await cell.run()
    assert [s.reading_mg for s in result.dispense_steps] == [pytest.approx(15.15)]
    reads = [c for c in cell.bench.calls if c[0] == "scale.read_stable"]
    assert len(reads) == 3  # 15.5, then 0.2 s later 15.0 (0.5 off), then 15.15 (0.15 off: agrees)


async def test_confirmation_gives_up_after_twenty_readings_and_takes_the_last(make_cell: Callable[..., Cell]) -> None:
    cell = make_cell(pour_mg=[15.0])
    cell.bench.readings = [(-1) ** i * 0.3 * (i + 1) for i in range(30)]  # never two readings alike
    result = await cell.run()
    reads = [c for c in cell.bench.calls if c[0] == "scale.read_stable"]
    assert len(reads) == 21
    assert result.dispense_steps[0].reading_mg == pytest.approx(15.0 + (-1) ** 20 * 0.3 * 21)


async def test_without_confirm_stable_one_stable_reading_is_taken(make_cell: Callable[..., Cell]) -> None:
    cell = make_cell(lab_with(throughput={"confirm_stable": False}), pour_mg=[15.0])
    cell.bench.readings = [0.5]
    result = await cell.run()
    assert [s.reading_mg for s in result.dispense_steps] == [15.5]
    assert len([c for c in cell.bench.calls if c[0] == "scale.read_stable"]) == 1


async def test_readings_within_two_tenths_of_a_mg_agree(make_cell: Callable[..., Cell]) -> None:
    cell = make_cell(pour_mg=[15.0])
    cell.bench.readings = [0.0, 0.2]
    result = await cell.run()
    assert [s.reading_mg for s in result.dispense_steps] == [15.2]
    assert len([c for c in cell.bench.calls if c[0] == "scale.read_stable"]) == 2


# --- outcomes ---------------------------------------------------------------------------------------
async def test_an_error_exactly_at_the_tolerance_is_ok_and_beyond_it_out_of_tolerance(
    make_cell: Callable[..., Cell],
) -> None:
    at = await make_cell(pour_mg=[17.0]).run()  # overshoot by 2.0 mg = the tolerance: the loop stops, ok
    assert (at.error_mg, at.outcome) == (2.0, Outcome.OK)
    beyond = await make_cell(pour_mg=[17.5]).run()
    assert (beyond.error_mg, beyond.outcome) == (2.5, Outcome.OUT_OF_TOLERANCE)
    short = await make_cell(lab_with(dispense={"episode_length": 4}), pour_mg=[12.5, 0.0]).run()
    assert (short.error_mg, short.outcome) == (-2.5, Outcome.OUT_OF_TOLERANCE)  # short by 2.5 mg after the episode
    assert len(short.dispense_steps) == 4


async def test_the_jobs_own_tolerance_judges_it(make_cell: Callable[..., Cell]) -> None:
    result = await make_cell(pour_mg=[17.5]).run(JobRequest("sugar", 15.0, tolerance_mg=3.0))
    assert (result.tolerance_mg, result.outcome) == (3.0, Outcome.OK)


async def test_the_dispense_loop_stops_within_the_error_threshold_and_on_an_overshoot(
    make_cell: Callable[..., Cell],
) -> None:
    near = await make_cell(pour_mg=[14.5, 5.0]).run()  # 0.5 mg short: inside E_threshold, stop
    assert len(near.dispense_steps) == 1 and near.outcome is Outcome.OK
    over = await make_cell(pour_mg=[16.5, 5.0]).run()  # 1.5 mg over: cannot be taken back, stop
    assert len(over.dispense_steps) == 1 and over.outcome is Outcome.OK
    far = await make_cell(pour_mg=[13.5, 0.6, 5.0]).run()  # 1.5 mg short: go on
    assert len(far.dispense_steps) == 2


async def test_a_finished_job_emits_its_result_then_complete(make_cell: Callable[..., Cell]) -> None:
    cell = make_cell()
    result = await cell.run(JobRequest("sugar", 15.0, id="jobx"))
    assert cell.bus.of("job_started") == [
        {"material": "sugar", "target_mg": 15.0, "tolerance_mg": result.tolerance_mg, "mode": "adaptive-dual"}
    ]
    assert result.tolerance_mg == LAB.dispense.tolerance_mg  # the lab's, the request giving none
    assert cell.bus.of("job_result") == [
        {
            "outcome": "ok",
            "final_mg": 15.0,
            "error_mg": 0.0,
            "reason": "",
            "scoop_attempts": 1,
            "dispense_steps": 3,
            "vial": 0,
        }
    ]
    assert cell.bus.of("job_complete") == [{"final_mg": 15.0, "error_mg": 0.0}]
    kinds = cell.bus.kinds()
    assert kinds.index("job_complete") < kinds.index("job_result")  # the result closes the job at idle
    started = kinds.index("job_started")
    assert all(e.job_id == "jobx" for e in cell.bus.log[started : kinds.index("job_result") + 1])
    assert cell.bus.log[-1].kind == "job_result"
    transitions = cell.bus.of("transition")
    assert transitions[0] == {"state": "idle", "trigger": "power_on"}
    assert transitions[1] == {"state": "execute_loadContainer", "trigger": "start"}
    assert transitions[-1] == {"state": "idle", "trigger": "finish"}
    assert [t["state"] for t in transitions[1:]] == result.state_trace
    steps = cell.bus.of("dispense_step")
    assert [s["reading_mg"] for s in steps] == [5.0, 10.0, 15.0] and steps[0]["index"] == 1
    assert set(steps[0]) == {
        "index",
        "raw_action",
        "incline_deg",
        "pitch_deg",
        "shake_mm",
        "reading_mg",
        "error_mg",
        "duration_s",
    }


async def test_run_job_refuses_a_held_controller_and_says_so(make_cell: Callable[..., Cell]) -> None:
    cell = make_cell()
    await asyncio.wait_for(cell.controller.power_on_if_needed(), SIM_LIMIT_S)
    await cell.controller.fire(WeighingEvent.HOLD)
    assert (cell.controller.state, cell.controller.held_reason) == ("held", "operator hold")
    with pytest.raises(RuntimeError, match="^controller is held, not idle: clear it before starting a job$"):
        await cell.run()
    with pytest.raises(RuntimeError, match="^controller is held, not idle: clear it before starting a job$"):
        await cell.batch([JobRequest("sugar", 15.0)])
    assert cell.bench.grips == 0
    await cell.controller.clear_hold()
    assert cell.controller.state == "idle" and cell.controller.held_reason == ""
    assert cell.bus.of("hold") == [{"reason": "operator hold"}]
    assert cell.bus.of("fault_cleared") == [{"reason": "operator hold"}]
    await cell.controller.clear_hold()  # not held: nothing
    assert len(cell.bus.of("fault_cleared")) == 1
    assert (await cell.run()).outcome is Outcome.OK


async def test_a_hold_keeps_the_reason_it_was_given(make_cell: Callable[..., Cell]) -> None:
    cell = make_cell()
    await asyncio.wait_for(cell.controller.power_on_if_needed(), SIM_LIMIT_S)
    await cell.controller.fire(WeighingEvent.HOLD, reason="calibrating")
    assert cell.controller.held_reason == "calibrating"
    assert cell.bus.of("hold") == [{"reason": "calibrating"}]


async def test_a_job_that_does_not_start_is_an_error_not_a_hang(make_cell: Callable[..., Cell]) -> None:
    cell = make_cell()

    async def broken(event: Any) -> None:
        raise RuntimeError("no job for you")

    cell.controller.begin_job = broken  # type: ignore[method-assign]
    with pytest.raises(RuntimeError, match="did not start"):
        await cell.run(JobRequest("sugar", 15.0, id="nope"))


# --- the scoop loop ---------------------------------------------------------------------------------
async def test_each_scoop_attempt_is_recorded_with_its_stroke_fill_and_verdict(make_cell: Callable[..., Cell]) -> None:
    cell = make_cell(fills=[3.0, 50.0, 22.0])
    result = await cell.run()
    attempts = [(a.index, a.pitch_deg, a.depth_mm, a.length_mm, a.p_fill, a.verdict) for a in result.scoop_attempts]
    assert attempts == [
        (1, 40.0, 15.0, 25.0, 3.0, "under"),
        (2, 35.0, 15.0, 25.0, 50.0, "over"),
        (3, 40.0, 15.0, 25.0, 22.0, "accepted"),
    ]
    assert result.scoop_attempts[0].samples == [3.0, 4.0] and not result.scoop_attempts[0].low_confidence
    assert cell.bus.of("scoop_correction") == [
        {
            "verdict": "under",
            "pitch_deg": 35.0,
            "depth_mm": 15.0,
            "previous_pitch_deg": 40.0,
            "previous_depth_mm": 15.0,
        },
        {"verdict": "over", "pitch_deg": 40.0, "depth_mm": 15.0, "previous_pitch_deg": 35.0, "previous_depth_mm": 15.0},
    ]
    logged = cell.bus.of("scoop_attempt")
    assert [a["verdict"] for a in logged] == ["under", "over", "accepted"] and "samples" not in logged[0]
    assert set(logged[0]) == {
        "index",
        "pitch_deg",
        "depth_mm",
        "length_mm",
        "p_fill",
        "verdict",
        "low_confidence",
        "duration_s",
    }
    assert cell.bus.of("fill_sample")[:2] == [
        {"index": 0, "p_fill": 3.0, "low_confidence": False},
        {"index": 1, "p_fill": 4.0, "low_confidence": True},
    ]
    assert (
        result.state_trace[: 2 + 2 * 3]
        == ["execute_loadContainer", "execute_graspTool"]
        + [
            "execute_scoopLoop_scoop",
            "execute_scoopLoop_measure",
        ]
        * 3
    )
    scoops = [c for c in cell.bench.calls if c[0] == "move" and c[3]]
    assert {c[2] for c in scoops} == {DynamicsFactor(*LAB.velocity.transfer)}


async def test_the_fill_sampler_gets_the_labs_settings_and_thresholds(make_cell: Callable[..., Cell]) -> None:
    strict = lab_with(scoop={"t_empty": 10.0, "t_clumps": 30.0})
    cell = make_cell(strict)
    await cell.run()
    made = cell.fills.made[0]
    assert made["config"] is strict.fill and made["camera_config"] is strict.camera
    assert made["camera"] is cell.controller.devices.camera and made["clock"] is cell.controller.clock
    assert (made["t_empty"], made["t_clumps"]) == (10.0, 30.0)


async def test_the_verdict_uses_the_labs_thresholds(make_cell: Callable[..., Cell]) -> None:
    result = await make_cell(lab_with(scoop={"t_empty": 10.0, "t_clumps": 12.0}), fills=[11.0]).run()
    assert [a.verdict for a in result.scoop_attempts] == ["accepted"]
    result = await make_cell(lab_with(scoop={"t_empty": 12.0, "t_clumps": 14.0}), fills=[11.0, 13.0]).run()
    assert [a.verdict for a in result.scoop_attempts] == ["under", "accepted"]


async def test_a_fixed_mode_takes_the_first_scoop_whatever_its_fill_at_forty_degrees_fifteen_mm(
    make_cell: Callable[..., Cell],
) -> None:
    lab = lab_with(scoop={"pitch_init_deg": 30.0, "depth_init_mm": 13.0})
    for mode, velocity in (("fixed-high", "fast"), ("fixed-low", "slow")):
        cell = make_cell(lab, fills=[3.0])
        result = await cell.run(JobRequest("sugar", 15.0, mode=mode))
        assert [(a.pitch_deg, a.depth_mm, a.verdict) for a in result.scoop_attempts] == [(40.0, 15.0, "under")]
        assert result.dispense_velocity == velocity and result.mode == mode
        assert result.outcome is Outcome.OK
        assert cell.bus.of("scoop_correction") == []
    adaptive = await make_cell(lab, fills=[22.0]).run()
    assert [(a.pitch_deg, a.depth_mm) for a in adaptive.scoop_attempts] == [(30.0, 13.0)]  # the lab's θ, D


async def test_a_mode_passed_to_run_job_overrides_the_requests(make_cell: Callable[..., Cell]) -> None:
    from powderbot.controller.modes import Mode

    result = await make_cell(fills=[3.0]).run(JobRequest("sugar", 15.0), mode=Mode.FIXED_LOW)
    assert result.mode == "fixed-low" and len(result.scoop_attempts) == 1


async def test_dual_velocity_pours_slowly_below_forty_degrees_and_fast_from_forty(
    make_cell: Callable[..., Cell],
) -> None:
    slow = await make_cell(fills=[3.0, 22.0]).run()  # accepted at 35°
    assert (slow.scoop_attempts[-1].pitch_deg, slow.dispense_velocity) == (35.0, "slow")
    at = await make_cell(fills=[22.0]).run()  # accepted at exactly 40°
    assert at.dispense_velocity == "fast"
    high = await make_cell(fills=[3.0, 22.0]).run(JobRequest("sugar", 15.0, mode="adaptive-high"))
    assert high.dispense_velocity == "fast"
    cell = make_cell(fills=[3.0, 22.0])
    await cell.run()
    slow_factor = LAB.velocity.factor(LAB.velocity.slow)
    assert {c[2] for c in cell.bench.calls if c[0] == "shake"} == {slow_factor}


async def test_a_warm_start_begins_at_the_learned_stroke_only_when_adaptive_enabled_and_within_limits(
    make_cell: Callable[..., Cell],
) -> None:
    learned = ScoopParams(30.0, 16.0)
    used = await make_cell().run(start=learned)
    assert (used.scoop_attempts[0].pitch_deg, used.scoop_attempts[0].depth_mm) == (30.0, 16.0)
    off = await make_cell(lab_with(throughput={"warm_start": False})).run(start=learned)
    assert (off.scoop_attempts[0].pitch_deg, off.scoop_attempts[0].depth_mm) == (40.0, 15.0)
    outside = await make_cell().run(start=ScoopParams(30.0, 19.0))
    assert (outside.scoop_attempts[0].pitch_deg, outside.scoop_attempts[0].depth_mm) == (40.0, 15.0)
    fixed = await make_cell().run(JobRequest("sugar", 15.0, mode="fixed-high"), start=learned)
    assert (fixed.scoop_attempts[0].pitch_deg, fixed.scoop_attempts[0].depth_mm) == (40.0, 15.0)


async def test_under_scoops_at_the_most_aggressive_stroke_deplete_the_job_and_hold_the_cell(
    make_cell: Callable[..., Cell],
) -> None:
    lab = lab_with(scoop={"pitch_init_deg": 25.0, "depth_init_mm": 18.0})
    cell = make_cell(lab, fills=[3.0])
    result = await cell.run()
    assert [(a.pitch_deg, a.depth_mm) for a in result.scoop_attempts] == [(25.0, 18.0), (20.0, 18.0)]
    assert result.outcome is Outcome.DEPLETED
    reason = (
        "source container depleted: under-scoop at the most aggressive parameters (θ=20.0°, D=18.0 mm) after 2 attempts"
    )
    assert result.reason == reason
    assert cell.controller.state == "held" and cell.controller.held_reason == reason
    assert cell.bus.of("operator_alert") == [{"alert": "source_depleted", "message": reason}]
    assert result.state_trace[-4:] == ["execute_scoopLoop_measure", "retreat", "depleted", "held"]
    assert not result.dispense_steps and result.final_mg is None
    assert cell.bench.pose.position() == LAB.locations.home.pose().position()
    assert not cell.controller.holding_tool and not cell.controller.container_at_station
    assert cell.bus.of("job_result")[0]["outcome"] == "depleted"
    assert cell.bus.of("job_result")[0]["reason"] == reason


async def test_under_scoops_up_to_the_attempt_limit_deplete_naming_the_limit(make_cell: Callable[..., Cell]) -> None:
    lab = lab_with(scoop={"max_attempts": 2})
    result = await make_cell(lab, fills=[3.0]).run()
    assert len(result.scoop_attempts) == 2 and result.outcome is Outcome.DEPLETED
    assert result.reason == (
        "source container depleted: still under-scooping after 2 attempts "
        "(the limit, [scoop] max_attempts; last θ=35.0°, D=15.0 mm)"
    )


async def test_an_over_scoop_on_the_last_attempt_dispenses_and_an_accepted_one_after_unders_too(
    make_cell: Callable[..., Cell],
) -> None:
    lab = lab_with(scoop={"max_attempts": 2})
    over = await make_cell(lab, fills=[50.0]).run()
    assert [a.verdict for a in over.scoop_attempts] == ["over", "over"]
    assert over.dispense_steps and over.outcome is Outcome.OK
    late = await make_cell(lab, fills=[3.0, 22.0]).run()
    assert [a.verdict for a in late.scoop_attempts] == ["under", "accepted"] and late.outcome is Outcome.OK


async def test_over_scoops_until_the_depth_leaves_its_range_then_dispense(make_cell: Callable[..., Cell]) -> None:
    lab = lab_with(scoop={"pitch_init_deg": 60.0, "depth_init_mm": 13.0})
    result = await make_cell(lab, fills=[50.0]).run()
    assert [(a.pitch_deg, a.depth_mm) for a in result.scoop_attempts] == [(60.0, 13.0), (60.0, 12.0)]
    assert result.outcome is Outcome.OK and result.dispense_steps


# --- abort, fault and the safe retreat --------------------------------------------------------------
async def _abort_when(cell: Cell, state: str) -> JobResult:
    job = asyncio.create_task(cell.run())
    await cell.reach(state)
    await cell.controller.abort_job()
    return await job


async def test_an_abort_while_dispensing_stops_recovers_lifts_returns_everything_and_records_aborted(
    make_cell: Callable[..., Cell],
) -> None:
    cell = make_cell(pour_mg=1.0)
    result = await _abort_when(cell, "execute_dispense_step")
    assert result.outcome is Outcome.ABORTED and result.reason == "aborted by operator"
    assert result.state_trace[-3:] == ["retreat", "aborted", "idle"]
    calls = [c[0] for c in cell.bench.calls]
    stop = calls.index("arm.stop")
    assert calls[stop + 1] == "arm.recover"
    lift = cell.bench.calls[stop + 2]
    assert lift[0] == "move" and lift[1].z_m == LAB.locations.transit_z_m and lift[1].pitch_deg == 0.0
    vial = LAB.locations.vials[0]
    assert (lift[1].x_m, lift[1].y_m) == (vial.x_m, vial.y_m)  # straight up from where it stopped
    assert cell.bench.pose.position() == LAB.locations.home.pose().position()
    assert not cell.controller.holding_tool and not cell.controller.container_at_station
    assert cell.controller.state == "idle"
    kinds = cell.bus.kinds()
    assert kinds.index("abort_requested") < kinds.index("job_aborted")
    assert cell.bus.of("retreat") == [{"stage": "lifted"}, {"stage": "home"}]
    assert cell.bus.of("job_result")[0]["outcome"] == "aborted"


async def test_an_abort_above_the_transit_height_lifts_no_higher(make_cell: Callable[..., Cell]) -> None:
    cell = make_cell()
    job = asyncio.create_task(cell.run())
    await cell.reach("execute_loadContainer")
    await cell.controller.abort_job()
    result = await job
    assert result.outcome is Outcome.ABORTED
    stop = [c[0] for c in cell.bench.calls].index("arm.recover")
    lift = cell.bench.calls[stop + 1][1]
    assert lift.z_m >= LAB.locations.transit_z_m


async def test_an_abort_during_the_tare_cancels_it(make_cell: Callable[..., Cell]) -> None:
    cell = make_cell()
    job = asyncio.create_task(cell.run())
    await cell.reach("execute_transfer")
    await cell.controller.abort_job()
    result = await job
    assert result.outcome is Outcome.ABORTED
    assert cell.controller._tare_task is None
    assert "scale.tared" not in [c[0] for c in cell.bench.calls]  # cancelled before it answered


async def test_abort_when_no_job_runs_does_nothing(make_cell: Callable[..., Cell]) -> None:
    cell = make_cell()
    await asyncio.wait_for(cell.controller.power_on_if_needed(), SIM_LIMIT_S)
    await cell.controller.abort_job()
    assert cell.controller.state == "idle" and "abort_requested" not in cell.bus.kinds()


async def test_a_device_fault_while_dispensing_retreats_and_holds_with_the_reason(
    make_cell: Callable[..., Cell],
) -> None:
    cell = make_cell(pour_mg=1.0)
    job = asyncio.create_task(cell.run())
    await cell.reach("execute_dispense_settle")
    cell.bench.scale_fault = DeviceFault("fake scale", "no reply")
    result = await job
    reason = "DeviceFault: fake scale: no reply"
    assert result.outcome is Outcome.FAULT and result.reason == reason
    assert cell.controller.state == "held" and cell.controller.held_reason == reason
    assert result.state_trace[-2:] == ["retreat", "held"]
    assert cell.bus.of("fault")[0]["reason"] == reason
    assert cell.bus.of("fault")[0]["origin"] == "execute_dispense_settle"
    assert cell.bench.pose.position() == LAB.locations.home.pose().position()  # the retreat still returned all
    assert cell.bus.of("retreat") == [{"stage": "lifted"}, {"stage": "home"}]
    await cell.controller.clear_hold()
    assert cell.controller.state == "idle" and cell.controller.held_reason == ""
    assert cell.bus.of("fault_cleared") == [{"reason": reason}]


async def test_a_spatula_that_is_not_there_faults_the_job_naming_the_holder(make_cell: Callable[..., Cell]) -> None:
    cell = make_cell()
    cell.bench.grip_misses = {2}  # the container is grasped, the tool holder is empty
    result = await cell.run()
    assert result.outcome is Outcome.FAULT
    assert result.reason == "DeviceFault: fake gripper: closed on nothing at the tool holder"
    assert not cell.controller.holding_tool


async def test_an_abort_whose_retreat_cannot_put_the_tool_back_is_a_fault_naming_both(
    make_cell: Callable[..., Cell],
) -> None:
    cell = make_cell(pour_mg=1.0)
    job = asyncio.create_task(cell.run())
    await cell.reach("execute_dispense_step")
    cell.bench.open_fault = DeviceFault("fake gripper", "fingers jammed")
    await cell.controller.abort_job()
    result = await job
    assert result.outcome is Outcome.FAULT
    assert result.reason == (
        "aborted by operator; RetreatIncomplete: controller: retreat could not return the tool and container: "
        "fake gripper: fingers jammed"
    )
    assert cell.controller.state == "held" and cell.controller.holding_tool
    assert result.state_trace[-2:] == ["retreat", "held"]
    assert cell.bus.of("retreat") == [
        {"stage": "lifted"},
        {"stage": "stopped", "reason": "fake gripper: fingers jammed"},
    ]
    assert "job_aborted" not in cell.bus.kinds()


async def test_a_fault_whose_retreat_fails_keeps_both_reasons(make_cell: Callable[..., Cell]) -> None:
    cell = make_cell(pour_mg=1.0)
    job = asyncio.create_task(cell.run())
    await cell.reach("execute_dispense_settle")
    cell.bench.scale_fault = DeviceFault("fake scale", "no reply")
    cell.bench.open_fault = DeviceFault("fake gripper", "fingers jammed")
    result = await job
    assert result.outcome is Outcome.FAULT
    assert result.reason == (
        "DeviceFault: fake scale: no reply; RetreatIncomplete: controller: retreat could not return the tool and "
        "container: fake gripper: fingers jammed"
    )
    assert cell.controller.held_reason.startswith("RetreatIncomplete: ")


async def test_a_depletion_whose_retreat_fails_is_a_fault_not_depleted(make_cell: Callable[..., Cell]) -> None:
    lab = lab_with(scoop={"max_attempts": 1})
    cell = make_cell(lab, fills=[3.0])
    job = asyncio.create_task(cell.run())
    await cell.reach("execute_scoopLoop_measure")
    cell.bench.open_fault = DeviceFault("fake gripper", "fingers jammed")
    result = await job
    assert result.outcome is Outcome.FAULT
    assert result.reason == (
        "RetreatIncomplete: controller: retreat could not return the tool and container: fake gripper: fingers jammed"
    )
    assert cell.controller.state == "held"


def test_a_retreat_incomplete_is_a_device_fault_of_the_controller() -> None:
    error = RetreatIncomplete("stuck")
    assert isinstance(error, DeviceFault) and str(error) == "controller: stuck"


async def test_a_fault_with_no_error_is_recorded_as_fault(make_cell: Callable[..., Cell]) -> None:
    cell = make_cell()
    job = asyncio.create_task(cell.run())
    await cell.reach("execute_dispense_step")
    await cell.controller.fire(WeighingEvent.FAULT)
    result = await job
    assert (result.outcome, result.reason) == (Outcome.FAULT, "fault")
    assert cell.bus.of("fault")[0] == {"reason": "fault", "origin": None}


async def test_a_second_fault_does_not_replace_the_first_reason(make_cell: Callable[..., Cell]) -> None:
    cell = make_cell()
    ctl = cell.controller
    job = asyncio.create_task(cell.run())
    await cell.reach("execute_dispense_step")
    assert ctl.job is not None
    ctl.job.fault = "first"
    await ctl.fire(WeighingEvent.FAULT, error=ValueError("second"))
    result = await job
    assert result.reason == "first"
    assert ctl.held_reason == "ValueError: second"


# --- a batch: one trip, several vials -------------------------------------------------------------
def _batch(n: int, target: float = 10.0) -> list[JobRequest]:
    return [JobRequest("sugar", target, id=f"v{i}") for i in range(n)]


async def test_a_batch_doses_each_vial_in_rack_order_with_one_scoop_and_one_trip(
    make_cell: Callable[..., Cell],
) -> None:
    cell = make_cell(pour_mg=5.0)
    batch = await cell.batch(_batch(3))
    assert [r.job_id for r in batch.results] == ["v0", "v1", "v2"] and batch.queued == []
    assert [r.outcome for r in batch.results] == [Outcome.OK] * 3
    assert [r.final_mg for r in batch.results] == [10.0] * 3
    assert len(cell.fills.made) == 1  # one scoop for all three
    assert cell.bench.grips == 3  # container, tool, container back: once each
    assert [e["vial"] for e in cell.bus.of("job_result")] == [0, 1, 2]
    assert cell.bus.of("job_started")[1:] == [
        {"material": "sugar", "target_mg": 10.0, "tolerance_mg": LAB.dispense.tolerance_mg, "vial": 1},
        {"material": "sugar", "target_mg": 10.0, "tolerance_mg": LAB.dispense.tolerance_mg, "vial": 2},
    ]
    assert [e.job_id for e in cell.bus.log if e.kind == "job_result"] == ["v0", "v1", "v2"]
    tares = [c for c in cell.bench.calls if c[0] == "scale.tare"]
    assert len(tares) == 3
    vials = LAB.locations.vials
    for r, v in zip(batch.results, vials, strict=False):
        assert r.dispense_velocity == "fast" and r.tolerance_mg == LAB.dispense.tolerance_mg
        assert (r.material, r.mode, r.target_mg) == ("sugar", "adaptive-dual", 10.0)
        assert any(p.position() == (v.x_m, v.y_m, v.z_m) and p.pitch_deg == 10.0 for p in cell.bench.moves())
    later = batch.results[1]
    assert batch.results[0].state_trace[-1] == "execute_nextVial"
    assert later.state_trace[0] == "execute_transfer" and later.scoop_attempts == []
    assert later.started_at_s > batch.results[0].started_at_s
    assert cell.controller.last_batch is batch and cell.controller.last_result is batch.results[-1]
    assert cell.controller.state == "idle"
    # Vial to vial across the rack: straight, no climb to the transit height in between.
    across = next(c[4] for c in cell.bench.calls if c[0] == "move" and c[1].position() == vials[1].pose().position())
    assert [(p.position(), p.pitch_deg) for p in across] == [
        (vials[0].pose().position(), 0.0),
        (vials[1].pose().position(), 0.0),
    ]


async def test_a_batch_without_local_moves_climbs_between_vials(make_cell: Callable[..., Cell]) -> None:
    cell = make_cell(lab_with(throughput={"local_moves": False}), pour_mg=5.0)
    await cell.batch(_batch(2))
    vials = LAB.locations.vials
    path = next(c[4] for c in cell.bench.calls if c[0] == "move" and c[1].position() == vials[1].pose().position())
    assert LAB.locations.transit_z_m in [p.z_m for p in path]


async def test_a_later_vial_the_spatula_ran_short_on_is_topped_up_after_a_rescoop(
    make_cell: Callable[..., Cell],
) -> None:
    cell = make_cell(pour_mg=4.0, scoop_mg=14.0)  # 14 mg a scoop: vial 0 gets 10 (…12: stops at 12), vial 1 runs dry
    batch = await cell.batch(_batch(2))
    first, second = batch.results
    assert first.outcome is Outcome.OK
    assert second.outcome is Outcome.OK, second.summary()
    assert "spatula_short" in cell.bus.kinds()
    assert cell.bus.of("spatula_short")[0]["vial"] == 1 and cell.bus.of("spatula_short")[0]["target_mg"] == 10.0
    assert len(cell.fills.made) == 2  # the rescoop
    assert "top-up" in [r["why"] for r in cell.bus.of("scale_reading")]
    topup = [i for i, s in enumerate(second.state_trace) if s == "execute_scoopLoop_scoop"]
    assert topup and second.state_trace[topup[0] - 1] == "execute_dispense_settle"
    assert len([c for c in cell.bench.calls if c[0] == "scale.tare"]) == 2  # vial 1 is not tared again
    assert {c[1] for c in cell.bench.calls if c[0] == "scale.read_stable"} == {LAB.dispense.settle_timeout_s}


async def test_a_single_dose_that_runs_short_is_not_topped_up(make_cell: Callable[..., Cell]) -> None:
    cell = make_cell(pour_mg=4.0, scoop_mg=8.0)
    result = await cell.run()
    assert result.outcome is Outcome.OUT_OF_TOLERANCE and result.final_mg == 8.0
    assert len(cell.fills.made) == 1 and "spatula_short" not in cell.bus.kinds()


async def test_top_ups_stop_at_max_topups(make_cell: Callable[..., Cell]) -> None:
    lab = lab_with(throughput={"max_topups": 1})
    cell = make_cell(lab, pour_mg=3.0, scoop_mg=3.0)  # every scoop holds 3 mg
    batch = await cell.batch(_batch(2))
    assert len(cell.bus.of("spatula_short")) == 1
    assert batch.results[1].outcome is Outcome.OUT_OF_TOLERANCE
    none = make_cell(lab_with(throughput={"max_topups": 0}), pour_mg=3.0, scoop_mg=3.0)
    await none.batch(_batch(2))
    assert none.bus.of("spatula_short") == []


async def test_a_batch_in_a_fixed_mode_never_tops_up(make_cell: Callable[..., Cell]) -> None:
    cell = make_cell(pour_mg=3.0, scoop_mg=12.0)
    reqs = [JobRequest("sugar", 10.0, mode="fixed-high", id=f"f{i}") for i in range(2)]
    batch = await cell.batch(reqs)
    assert cell.bus.of("spatula_short") == [] and len(cell.fills.made) == 1
    assert batch.results[1].outcome is Outcome.OUT_OF_TOLERANCE


async def test_a_spent_load_is_rescooped_before_the_next_vial_when_what_is_left_will_not_dose_it(
    make_cell: Callable[..., Cell],
) -> None:
    # 12 mg a scoop: vial 0 takes 10 and stops, vial 1 runs short (a top-up teaches what a scoop
    # delivers), vial 2 starts with too little left on the blade: rescooped before it is dosed.
    cell = make_cell(pour_mg=5.0, scoop_mg=12.0)
    batch = await cell.batch(_batch(3))
    first, second, third = batch.results
    assert first.state_trace[-1] == "execute_nextVial" and second.state_trace[0] == "execute_transfer"
    assert second.state_trace[-1] == "execute_nextVial" and third.state_trace[0] == "execute_scoopLoop_scoop"
    assert [r.outcome for r in batch.results] == [Outcome.OK] * 3
    # Vial 1's top-up learned it from the first scoop: 10 + 2 mg out of a 22 % fill (nothing before it).
    assert len(cell.bus.of("spatula_short")) == 1
    assert cell.controller._spoon.mg_per_fill == pytest.approx(12.0 / 22.0)
    # Its two episodes and two trips to the scoop loop add up to its robot time.
    assert sum(second.durations_s.values()) == pytest.approx(second.total_s, abs=1e-6)
    assert second.durations_s["dispense"] > sum(s.duration_s for s in second.dispense_steps[:1])


async def test_a_depleted_batch_returns_the_vials_not_started_as_queued(make_cell: Callable[..., Cell]) -> None:
    lab = lab_with(scoop={"max_attempts": 1})
    cell = make_cell(lab, fills=[3.0])
    batch = await cell.batch(_batch(3))
    assert [r.outcome for r in batch.results] == [Outcome.DEPLETED]
    assert [q.id for q in batch.queued] == ["v1", "v2"]
    assert cell.controller._queue == [] and cell.controller._done == []


async def test_a_batch_that_does_not_start_is_an_error(make_cell: Callable[..., Cell]) -> None:
    cell = make_cell()

    async def broken(event: Any) -> None:
        raise RuntimeError("no")

    cell.controller.begin_job = broken  # type: ignore[method-assign]
    with pytest.raises(RuntimeError, match="^job v0 did not start"):
        await cell.batch(_batch(2))


# --- the verdict guards in isolation ----------------------------------------------------------------
async def test_the_scoop_verdict_guards(make_cell: Callable[..., Cell]) -> None:
    cell = make_cell()
    ctl = cell.controller
    from powderbot.controller.controller import _JobState
    from powderbot.controller.modes import Mode

    result = JobResult("g", "sugar", 15.0, 2.0, "adaptive-dual")
    ctl.job = _JobState(JobRequest("sugar", 15.0), Mode.ADAPTIVE_DUAL, result, ScoopParams(40.0, 15.0))
    job = ctl.job
    job.verdict = ScoopVerdict.OVER
    assert not ctl.is_scoop_accepted(None) and ctl.is_over_scoop(None) and not ctl.is_under_scoop(None)  # type: ignore[arg-type]
    job.exhausted = True
    assert ctl.is_scoop_accepted(None) and not ctl.is_source_depleted(None)  # type: ignore[arg-type]
    job.verdict = ScoopVerdict.UNDER
    assert ctl.is_source_depleted(None) and not ctl.is_scoop_accepted(None) and ctl.is_under_scoop(None)  # type: ignore[arg-type]
    job.exhausted = False
    assert not ctl.is_source_depleted(None)  # type: ignore[arg-type]
    job.plan_unreachable = True
    job.verdict = ScoopVerdict.ACCEPTED
    assert not ctl.is_scoop_accepted(None)  # type: ignore[arg-type]
    assert not ctl.was_aborted(None) and not ctl.was_depleted(None)  # type: ignore[arg-type]
    job.aborted = job.depleted = True
    assert ctl.was_aborted(None) and ctl.was_depleted(None)  # type: ignore[arg-type]
    ctl.job = None
    assert not ctl.was_aborted(None) and not ctl.was_depleted(None)  # type: ignore[arg-type]
    with pytest.raises(RuntimeError, match="^no job in progress$"):
        ctl.is_under_scoop(None)  # type: ignore[arg-type]


# --- the scoop planner (issue 16): a scripted planner ------------------------------------------------
class ScriptedPlanner:
    """Plans the scripted strokes in order (None: nothing feasible); goals ×2 on an under-scoop, ÷2 on an over."""

    def __init__(self, plans: list[Any], view: ToolPose | None = None) -> None:
        self.plans = plans
        self.view = view or ToolPose(0.5, 0.0, 0.25)
        self.asked: list[tuple[float, float]] = []
        self.corrections: list[tuple[float, ScoopVerdict, float]] = []

    def initial_goal_mg(self, target_mg: float) -> float:
        return 3.0 * target_mg

    def corrected_goal_mg(self, goal_mg: float, verdict: ScoopVerdict, p_fill: float) -> float:
        self.corrections.append((goal_mg, verdict, p_fill))
        return goal_mg * (2.0 if verdict is ScoopVerdict.UNDER else 0.5)

    async def plan(self, goal_mg: float, need_mg: float) -> Any:
        self.asked.append((goal_mg, need_mg))
        return self.plans[min(len(self.asked) - 1, len(self.plans) - 1)]

    def view_pose(self) -> ToolPose:
        return self.view


def _stroke(at_limit: bool = False, pitch: float = 35.0, depth: float = 14.0) -> Any:
    from powderbot.controller.scoop_planner import PlannedStroke

    a = LAB.locations.scoop_start.pose()
    start = ToolPose(a.x_m + 0.002, a.y_m - 0.001, a.z_m, a.roll_deg, pitch, a.yaw_deg)  # not the lab's point A
    return PlannedStroke(start, pitch, depth, 20.0, 45.0, 40.0, 1.5, -2.5, at_limit)


async def test_a_planned_job_strokes_the_plan_measures_it_at_the_view_pose_and_moves_the_goal(
    make_cell: Callable[..., Cell],
) -> None:
    planner = ScriptedPlanner([_stroke(), _stroke(pitch=30.0, depth=16.0)])
    cell = make_cell(fills=[3.0, 22.0], scoop_planner=planner)
    result = await cell.run()
    assert result.outcome is Outcome.OK
    assert planner.asked == [(45.0, 15.0), (90.0, 15.0)]  # 3 × the dose, then doubled; never less than the dose
    assert [(a.pitch_deg, a.depth_mm, a.length_mm) for a in result.scoop_attempts] == [
        (35.0, 14.0, 20.0),
        (30.0, 16.0, 20.0),
    ]
    assert cell.bus.of("scoop_plan")[0] == {
        "reachable": True,
        "goal_mg": 45.0,
        "predicted_mg": 40.0,
        "x_mm": 1.5,
        "y_mm": -2.5,
        "pitch_deg": 35.0,
        "depth_mm": 14.0,
        "length_mm": 20.0,
    }
    assert cell.bus.of("scoop_correction") == [
        {"verdict": "under", "goal_mg": 90.0, "previous_goal_mg": 45.0, "need_mg": 15.0}
    ]
    assert planner.corrections == [(45.0, ScoopVerdict.UNDER, 3.0)]  # the fill it saw
    start = _stroke().start
    assert any((p.x_m, p.y_m) == (start.x_m, start.y_m) for c in cell.bench.calls if c[0] == "move" for p in c[4])
    views = [c for c in cell.bench.calls if c[0] == "move" and c[1] == planner.view_pose()]
    assert len(views) == 2 and views[0][2] == DynamicsFactor(*LAB.velocity.transfer)
    assert result.dispense_velocity == "slow"  # accepted at 30°


async def test_when_the_planner_finds_no_stroke_the_job_depletes_without_scooping(
    make_cell: Callable[..., Cell],
) -> None:
    planner = ScriptedPlanner([None])
    cell = make_cell(scoop_planner=planner)
    result = await cell.run()
    assert result.outcome is Outcome.DEPLETED
    assert result.reason == (
        "source container depleted: the scoop planner finds no stroke predicted to take 15.0 mg anywhere in the "
        "container (goal 45.0 mg; 0 attempts before)"
    )
    assert result.scoop_attempts == [] and cell.fills.made == []
    assert cell.bus.of("scoop_plan") == [{"reachable": False, "goal_mg": 45.0, "need_mg": 15.0}]
    assert not [c for c in cell.bench.calls if c[0] == "move" and c[3]]  # no stroke


async def test_under_scoops_on_the_planners_largest_stroke_deplete_once_confirmed_saying_so(
    make_cell: Callable[..., Cell],
) -> None:
    assert LAB.scoop.depletion_confirmations == 3
    planner = ScriptedPlanner([_stroke(at_limit=True)])
    result = await make_cell(fills=[3.0], scoop_planner=planner).run()
    assert result.outcome is Outcome.DEPLETED and len(result.scoop_attempts) == 3  # not after one low reading
    assert result.reason == (
        "source container depleted: under-scoop on the largest stroke the scoop planner finds "
        "(40.0 mg predicted for a goal of 45.0 mg) after 3 attempts"
    )
    once = LAB.model_copy(update={"scoop": LAB.scoop.model_copy(update={"depletion_confirmations": 1})})
    first = await make_cell(lab=once, fills=[3.0], scoop_planner=ScriptedPlanner([_stroke(at_limit=True)])).run()
    assert first.outcome is Outcome.DEPLETED and len(first.scoop_attempts) == 1


async def test_the_planners_largest_stroke_is_dispensed_when_its_fill_is_accepted_or_over(
    make_cell: Callable[..., Cell],
) -> None:
    accepted = await make_cell(fills=[22.0], scoop_planner=ScriptedPlanner([_stroke(at_limit=True)])).run()
    assert accepted.outcome is Outcome.OK and len(accepted.scoop_attempts) == 1
    planner = ScriptedPlanner([_stroke(at_limit=True)])
    over = await make_cell(fills=[50.0, 22.0], scoop_planner=planner).run()
    assert [a.verdict for a in over.scoop_attempts] == ["over", "accepted"]
    assert planner.asked == [(45.0, 15.0), (22.5, 15.0)]


async def test_a_fixed_mode_job_ignores_the_planner(make_cell: Callable[..., Cell]) -> None:
    planner = ScriptedPlanner([_stroke()])
    cell = make_cell(fills=[3.0], scoop_planner=planner)
    result = await cell.run(JobRequest("sugar", 15.0, mode="fixed-high"))
    assert planner.asked == [] and result.scoop_attempts[0].pitch_deg == 40.0
    assert result.scoop_attempts[0].length_mm == LAB.scoop.length_mm
    assert cell.bus.of("scoop_plan") == []


# --- listening to the dispense (issue 17): a scripted step listener -----------------------------------
class FakeMicrophone:
    name = "fake microphone"
    sample_rate_hz = 16000

    async def connect(self) -> None: ...
    async def close(self) -> None: ...


class ScriptedListener:
    """What the microphone heard in each step, in order; nothing (None) after a pause until caught up."""

    made: list[tuple[Any, ...]] = []

    def __init__(self, microphone: Any, heard: list[float]) -> None:
        self.microphone = microphone
        self.heard = heard
        self.aligned = False
        self.log: list[str] = []

    async def heard_mg(self) -> float | None:
        if not self.aligned:
            self.log.append("heard None")
            return None
        value = self.heard.pop(0) if self.heard else 0.0
        self.log.append(f"heard {value}")
        return value

    async def caught_up(self) -> None:
        self.aligned = True
        self.log.append("caught_up")

    def pause(self) -> None:
        self.aligned = False
        self.log.append("pause")


def _listening(
    make_cell: Callable[..., Cell], monkeypatch: pytest.MonkeyPatch, settle: str, heard: list[float], **kw: Any
) -> tuple[Cell, list[ScriptedListener]]:
    listeners: list[ScriptedListener] = []

    def for_model(microphone: Any, config: Any, clock: Any, lab_dir: Any = None) -> ScriptedListener:
        listener = ScriptedListener(microphone, heard)
        listener.built_with = (config, clock, lab_dir)  # type: ignore[attr-defined]
        listeners.append(listener)
        return listener

    monkeypatch.setattr(StepListener, "for_model", staticmethod(for_model))  # the class the controller uses
    cell = make_cell(kw.pop("lab", None) or lab_with(audio={"settle": settle}), **kw)
    cell.controller.devices.microphone = FakeMicrophone()  # type: ignore[assignment]
    return cell, listeners


async def test_a_step_the_microphone_heard_nothing_fall_in_skips_its_settle(
    make_cell: Callable[..., Cell], monkeypatch: pytest.MonkeyPatch
) -> None:
    # Step 1 (a new episode: not heard) pours 5 mg, step 2 nothing (heard 0.5 mg), steps 3-4 5 mg each.
    cell, listeners = _listening(make_cell, monkeypatch, "skip", [0.5, 5.0, 5.0], pour_mg=[5.0, 0.0, 5.0, 5.0])
    result = await cell.run()
    assert [s.reading_mg for s in result.dispense_steps] == [5.0, 5.0, 10.0, 15.0]
    settles = cell.bus.of("audio_settle")
    assert [s["settle"] for s in settles] == ["skipped", "full", "full"]
    assert settles[0] == {"heard_mg": 0.5, "settle": "skipped", "mass_mg": 5.0}
    assert settles[1] == {"heard_mg": 5.0, "settle": "full", "mass_mg": 10.0}
    assert len(listeners) == 1 and listeners[0].log[:3] == ["pause", "heard None", "caught_up"]
    reads = [c for c in cell.bench.calls if c[0] == "scale.read_stable"]
    assert len(reads) == 2 * 3  # three settles, each confirmed; the skipped one read nothing
    assert result.outcome is Outcome.OK


async def test_a_quiet_step_that_would_end_the_dose_is_weighed_not_skipped(
    make_cell: Callable[..., Cell], monkeypatch: pytest.MonkeyPatch
) -> None:
    cell, _ = _listening(make_cell, monkeypatch, "skip", [5.0, 0.0], pour_mg=[14.5, 0.0])
    lab_episode = LAB.dispense.episode_length
    result = await cell.run()
    # 14.5 mg after step 1 is already within E_threshold: the loop stops there, weighed in full.
    assert len(result.dispense_steps) == 1 and cell.bus.of("audio_settle") == []
    cell, _ = _listening(make_cell, monkeypatch, "skip", [0.0] * 20, pour_mg=[5.0, 0.0])
    result = await cell.run()
    settles = [s["settle"] for s in cell.bus.of("audio_settle")]
    assert len(result.dispense_steps) == lab_episode
    assert settles[:-1] == ["skipped"] * (lab_episode - 2) and settles[-1] != "skipped"  # the last step is weighed
    reads = [c for c in cell.bench.calls if c[0] == "scale.read_stable"]
    assert len(reads) == 2 + 2


async def test_a_quiet_step_is_weighed_once_unconfirmed_when_settle_is_shorten(
    make_cell: Callable[..., Cell], monkeypatch: pytest.MonkeyPatch
) -> None:
    cell, _ = _listening(make_cell, monkeypatch, "shorten", [2.0, 5.0, 5.0], pour_mg=[5.0, 0.0, 5.0, 5.0])
    result = await cell.run()
    assert [s["settle"] for s in cell.bus.of("audio_settle")] == ["shortened", "full", "full"]
    assert cell.bus.of("audio_settle")[0] == {"heard_mg": 2.0, "settle": "shortened", "mass_mg": 5.0}
    reads = [c for c in cell.bench.calls if c[0] == "scale.read_stable"]
    assert len(reads) == 2 + 1 + 2 + 2  # the first, unheard step and the loud ones confirmed
    assert result.outcome is Outcome.OK


async def test_a_step_heard_at_the_nothing_fell_threshold_counts_as_heard(
    make_cell: Callable[..., Cell], monkeypatch: pytest.MonkeyPatch
) -> None:
    at = LAB.audio.nothing_fell_mg
    cell, _ = _listening(make_cell, monkeypatch, "skip", [at] * 10, pour_mg=[5.0, 0.0, 5.0, 5.0])
    await cell.run()
    assert "skipped" not in [s["settle"] for s in cell.bus.of("audio_settle")]


async def test_without_audio_settle_or_a_microphone_nothing_listens(
    make_cell: Callable[..., Cell], monkeypatch: pytest.MonkeyPatch
) -> None:
    cell, listeners = _listening(make_cell, monkeypatch, "off", [0.0])
    await cell.run()
    assert listeners == [] and cell.bus.of("audio_settle") == []
    cell, listeners = _listening(make_cell, monkeypatch, "skip", [0.0])
    cell.controller.devices.microphone = None
    await cell.run()
    assert listeners == [] and cell.bus.of("audio_settle") == []


async def test_the_listener_is_built_once_per_microphone(
    make_cell: Callable[..., Cell], monkeypatch: pytest.MonkeyPatch
) -> None:
    cell, listeners = _listening(make_cell, monkeypatch, "skip", [5.0] * 10)
    await cell.run()
    assert len(listeners) == 1
    await cell.run()
    assert len(listeners) == 1
    cell.controller.devices.microphone = FakeMicrophone()  # type: ignore[assignment]
    await cell.run()
    assert len(listeners) == 2 and listeners[1].microphone is cell.controller.devices.microphone


def test_a_lab_that_asks_for_the_cem_planner_without_one_runs_algorithm_2(make_cell: Callable[..., Cell]) -> None:
    cell = make_cell(lab_with(scoop={"planner": "cem"}))
    assert cell.controller.scoop_planner is None


# --- more of the procedure's edges ------------------------------------------------------------------
async def test_a_batch_starts_at_the_learned_stroke_too(make_cell: Callable[..., Cell]) -> None:
    cell = make_cell(pour_mg=5.0)
    batch = await cell.batch(_batch(2), start=ScoopParams(30.0, 16.0))
    first = batch.results[0].scoop_attempts[0]
    assert (first.pitch_deg, first.depth_mm) == (30.0, 16.0)


async def test_a_job_or_batch_that_ends_without_a_result_is_an_error_naming_it(make_cell: Callable[..., Cell]) -> None:
    for run in ("job", "batch"):
        cell = make_cell()
        ctl = cell.controller

        def lose_the_result(ctl: WeighingController = ctl) -> None:
            ctl.job = None

        ctl._finish_job = lose_the_result  # type: ignore[method-assign]
        if run == "job":
            with pytest.raises(RuntimeError, match="^job j ended in idle without a result$"):
                await cell.run(JobRequest("sugar", 15.0, id="j"))
        else:
            with pytest.raises(RuntimeError, match="^batch v0 ended in idle without a result$"):
                await cell.batch(_batch(2))


async def test_a_retreat_that_would_leave_the_safe_zone_does_not_move_and_holds_naming_the_lift(
    make_cell: Callable[..., Cell],
) -> None:
    cell = make_cell(pour_mg=0.5)
    job = asyncio.create_task(cell.run())
    await cell.reach("execute_dispense_step")
    cell.bench.pose = ToolPose(0.8, 0.18, 0.16)  # pushed beyond x_max = 0.75 m
    await cell.controller.abort_job()
    result = await job
    assert result.outcome is Outcome.FAULT and cell.controller.state == "held"
    assert result.reason.startswith(
        "SafetyViolation: controller: retreat lift: waypoint 0 at (0.8000, 0.1800, 0.3000) m is outside the safe zone"
    )
    assert [c[0] for c in cell.bench.calls][-2:] == ["arm.stop", "arm.recover"]  # nothing moved after


async def test_a_view_pose_outside_the_safe_zone_faults_naming_the_move(make_cell: Callable[..., Cell]) -> None:
    planner = ScriptedPlanner([_stroke()], view=ToolPose(0.8, 0.0, 0.25))
    result = await make_cell(scoop_planner=planner).run()
    assert result.outcome is Outcome.FAULT
    assert result.reason.startswith("SafetyViolation: controller: into the camera's view: waypoint 0 at (0.8000, ")


async def test_an_abort_after_the_overlapped_tare_failed_still_retreats_to_aborted(
    make_cell: Callable[..., Cell],
) -> None:
    cell = make_cell()
    cell.bench.tare_fault = DeviceFault("fake scale", "tare refused")
    job = asyncio.create_task(cell.run())
    await cell.reach("execute_transfer")
    await asyncio.sleep(0.3)  # the tare has failed; the arm is still travelling
    assert cell.controller.state == "execute_transfer"
    await cell.controller.abort_job()
    result = await job
    assert result.outcome is Outcome.ABORTED and cell.controller.state == "idle"


async def test_a_tare_that_fails_while_the_arm_travels_faults_the_job_at_the_vial(
    make_cell: Callable[..., Cell],
) -> None:
    cell = make_cell()
    cell.bench.tare_fault = DeviceFault("fake scale", "tare refused")
    result = await cell.run()
    assert (result.outcome, result.reason) == (Outcome.FAULT, "DeviceFault: fake scale: tare refused")
    assert cell.bus.of("fault")[0]["origin"] == "execute_dispense_prepare"


async def test_a_later_vial_is_topped_up_at_most_max_topups_times(make_cell: Callable[..., Cell]) -> None:
    cell = make_cell(lab_with(throughput={"max_topups": 2}), pour_mg=3.0, scoop_mg=3.0)
    batch = await cell.batch(_batch(2))
    assert [e["vial"] for e in cell.bus.of("spatula_short")] == [1, 1]
    assert batch.results[1].final_mg == 6.0  # what the two rescoops held


async def test_each_vial_of_a_batch_records_its_own_stage_times(make_cell: Callable[..., Cell]) -> None:
    batch = await make_cell(pour_mg=5.0).batch(_batch(2))
    for result in batch.results:
        assert sum(result.durations_s.values()) == pytest.approx(result.total_s, abs=1e-6)
    assert set(batch.results[1].durations_s) == {"transfer", "dispense", "unload"}


async def test_a_planned_batch_plans_each_vials_scoop_for_that_vial(make_cell: Callable[..., Cell]) -> None:
    planner = ScriptedPlanner([_stroke()])
    cell = make_cell(pour_mg=5.0, scoop_planner=planner)
    batch = await cell.batch(_batch(2))
    assert [r.outcome for r in batch.results] == [Outcome.OK, Outcome.OK]
    assert planner.asked == [(30.0, 10.0)]


# --- the spatula's load in a batch, decided from the dispense record ---------------------------------
def _dosing(
    cell: Cell, steps: list[tuple[float, float]], *, flow: float | None = 12.0, vial: int = 1, target: float = 10.0
) -> Any:
    """Put the controller mid-dose of a later vial: its steps (reading, pitch) so far."""
    from powderbot.controller.controller import _JobState
    from powderbot.controller.modes import Mode
    from powderbot.controller.results import DispenseStep

    result = JobResult("d", "sugar", target, 2.0, "adaptive-dual")
    result.dispense_steps = [
        DispenseStep(i + 1, (0.0, 0.0), 2.0, pitch, 5.0, reading, reading - target, 1.0)
        for i, (reading, pitch) in enumerate(steps)
    ]
    job = _JobState(JobRequest("sugar", target), Mode.ADAPTIVE_DUAL, result, ScoopParams(40.0, 15.0), vial=vial)
    job.w_current_mg = steps[-1][0] if steps else 0.0
    job.pending_action = ((0.0, 0.0), 2.0, steps[-1][1] if steps else 10.0, 5.0)
    cell.controller.job = job
    cell.controller._spoon.flow_pitch_deg = flow
    return job


@pytest.mark.parametrize(
    ("steps", "spent"),
    [
        ([(5.0, 12.0), (5.2, 14.0), (5.4, 16.0), (5.6, 18.0)], True),  # three steeper steps, 0.2 mg each
        ([(5.2, 14.0), (5.4, 16.0), (5.6, 18.0)], False),  # only three steps so far
        ([(0.0, 10.0), (5.0, 12.0), (5.2, 14.0), (5.4, 16.0), (5.6, 18.0)], True),  # what came before does not count
        ([(5.0, 12.0), (5.1, 14.0), (5.2, 16.0), (8.0, 18.0), (8.1, 20.0)], False),  # it poured 2.8 mg two steps ago
        ([(0.0, 12.0), (0.3, 14.0), (0.3, 16.0), (0.3, 18.0)], False),  # 0.3 mg is a pour, not a stall
        ([(5.0, 12.0), (5.0, 12.0), (5.0, 12.0), (5.0, 12.0)], False),  # nothing fell, but no steeper than it poured
        ([(5.0, 12.0), (5.0, 13.0), (5.0, 14.0), (5.0, 15.0)], False),  # the first stalled step only 1° steeper
        ([(5.0, 12.0), (5.0, 13.5), (5.0, 14.0), (5.0, 15.0)], True),  # 1.5° steeper is steeper
        ([(5.0, 12.0), (5.0, 12.0), (5.0, 16.0), (5.0, 18.0)], False),  # the first stalled step not steeper
    ],
)
def test_a_load_is_spent_when_three_steps_steeper_than_it_last_poured_add_under_three_tenths_of_a_mg(
    make_cell: Callable[..., Cell], steps: list[tuple[float, float]], spent: bool
) -> None:
    cell = make_cell()
    _dosing(cell, steps)
    assert cell.controller._ran_dry() is spent


def test_a_load_that_never_poured_is_not_spent(make_cell: Callable[..., Cell]) -> None:
    cell = make_cell()
    _dosing(cell, [(5.0, 12.0), (5.0, 14.0), (5.0, 16.0), (5.0, 18.0)], flow=None)
    assert not cell.controller._ran_dry()


def test_a_spent_load_ends_a_later_vials_episode_and_asks_for_a_top_up(make_cell: Callable[..., Cell]) -> None:
    cell = make_cell()
    _dosing(cell, [(5.0, 12.0), (5.2, 14.0), (5.4, 16.0), (5.6, 18.0)])
    assert cell.controller.is_dispense_finished(None)  # type: ignore[arg-type]
    assert cell.controller.is_spatula_short(None)  # type: ignore[arg-type]
    first = make_cell()
    _dosing(first, [(5.0, 12.0), (5.2, 14.0), (5.4, 16.0), (5.6, 18.0)], vial=0)  # the first vial never tops up
    assert not first.controller.is_dispense_finished(None)  # type: ignore[arg-type]
    assert not first.controller.is_spatula_short(None)  # type: ignore[arg-type]


def test_a_spent_load_within_the_error_threshold_is_not_topped_up(make_cell: Callable[..., Cell]) -> None:
    cell = make_cell()
    _dosing(cell, [(9.0, 12.0), (9.1, 14.0), (9.2, 16.0), (9.3, 18.0)])  # 0.7 mg short: within E_threshold
    assert not cell.controller.is_spatula_short(None)  # type: ignore[arg-type]
    _dosing(cell, [(8.0, 12.0), (8.1, 14.0), (8.2, 16.0), (8.4, 18.0)])  # 1.6 mg short, spent
    assert cell.controller.is_spatula_short(None)  # type: ignore[arg-type]
    _dosing(cell, [(7.0, 12.0), (7.1, 14.0), (7.2, 16.0), (7.9, 18.0)])  # 2.1 mg short, not spent: past tolerance
    assert cell.controller.is_spatula_short(None)  # type: ignore[arg-type]
    _dosing(cell, [(8.0, 12.0), (8.1, 14.0), (8.2, 16.0), (8.9, 18.0)])  # 1.1 mg short, still pouring
    assert not cell.controller.is_spatula_short(None)  # type: ignore[arg-type]
    _dosing(cell, [(8.4, 12.0), (8.6, 14.0), (8.8, 16.0), (9.0, 18.0)])  # spent exactly E_threshold short
    assert not cell.controller.is_spatula_short(None)  # type: ignore[arg-type]
    _dosing(cell, [(7.0, 12.0), (7.1, 14.0), (7.2, 16.0), (8.0, 18.0)])  # exactly the tolerance short, pouring
    assert not cell.controller.is_spatula_short(None)  # type: ignore[arg-type]


async def test_asking_whether_a_quiet_step_would_end_the_dose_leaves_the_record_as_it_was(
    make_cell: Callable[..., Cell],
) -> None:
    cell = make_cell()
    job = _dosing(cell, [(5.0, 12.0), (5.2, 14.0), (5.4, 16.0)])
    assert cell.controller._would_finish_at(5.4, None)  # type: ignore[arg-type]  # a fourth stalled step: spent
    assert len(job.result.dispense_steps) == 3
    assert not cell.controller._would_finish_at(6.0, None)  # type: ignore[arg-type]
    assert len(job.result.dispense_steps) == 3


def test_whats_left_on_the_spatula_decides_a_rescoop_before_the_next_vial(make_cell: Callable[..., Cell]) -> None:
    cell = make_cell()
    _dosing(cell, [(5.0, 12.0)], target=10.0)
    spoon = cell.controller._spoon
    spoon.fill, spoon.dispensed_mg, spoon.mg_per_fill = 20.0, 10.0, None
    assert not cell.controller.needs_rescoop(None)  # type: ignore[arg-type]  # nothing learned: dose on
    spoon.mg_per_fill = 1.0  # 20 mg on a full scoop, 10 dispensed: exactly the next target left
    assert not cell.controller.needs_rescoop(None)  # type: ignore[arg-type]
    spoon.dispensed_mg = 10.5
    assert cell.controller.needs_rescoop(None)  # type: ignore[arg-type]


async def test_a_top_up_learns_what_a_percent_of_fill_delivers_only_from_a_scoop_that_delivered(
    make_cell: Callable[..., Cell],
) -> None:
    cell = make_cell()
    job = _dosing(cell, [(6.5, 12.0)])
    spoon = cell.controller._spoon
    for fill, dispensed, learned in ((0.5, 2.0, 4.0), (20.0, 0.5, 0.025), (0.0, 2.0, None), (20.0, 0.0, None)):
        spoon.fill, spoon.dispensed_mg, spoon.mg_per_fill = fill, dispensed, None
        await cell.controller.record_topup(None)  # type: ignore[arg-type]
        assert spoon.mg_per_fill == learned
    assert job.topups == 4
    assert cell.bus.of("spatula_short")[0] == {"vial": 1, "mass_mg": 6.5, "target_mg": 10.0}


async def test_the_listener_runs_the_labs_audio_model_on_the_cells_clock_relative_to_the_lab_file(
    make_cell: Callable[..., Cell], monkeypatch: pytest.MonkeyPatch, tmp_path: Any
) -> None:
    cell, listeners = _listening(make_cell, monkeypatch, "skip", [5.0] * 10)
    await cell.run()
    lab = cell.controller.lab
    assert listeners[0].built_with == (lab.audio, cell.controller.clock, None)  # type: ignore[attr-defined]
    (tmp_path / "lab.toml").write_text("")
    on_disk = lab_with(audio={"settle": "skip"}).model_copy(update={"source": str(tmp_path / "lab.toml")})
    cell, listeners = _listening(make_cell, monkeypatch, "skip", [5.0] * 10, lab=on_disk)
    await cell.run()
    assert listeners[0].built_with[2] == tmp_path  # type: ignore[attr-defined]


async def test_every_stable_reading_waits_up_to_the_settle_timeout(make_cell: Callable[..., Cell]) -> None:
    cell = make_cell(lab_with(dispense={"settle_timeout_s": 7.5}), pour_mg=[15.0])
    cell.bench.readings = [0.5, 0.0]  # the first reading is confirmed by a second one
    await cell.run()
    reads = [c for c in cell.bench.calls if c[0] == "scale.read_stable"]
    assert reads == [("scale.read_stable", 7.5)] * 3
    assert [c for c in cell.bench.calls if c[0] == "scale.tare"] == [("scale.tare", 7.5)]


async def test_readings_exactly_two_tenths_of_a_mg_apart_agree(make_cell: Callable[..., Cell]) -> None:
    cell = make_cell(pour_mg=[0.0, 15.0])
    cell.bench.readings = [0.5, 0.3]  # 0.5 then 0.3 mg: 0.2 apart, exactly
    result = await cell.run()
    assert result.dispense_steps[0].reading_mg == 0.3


async def test_a_step_that_pours_three_tenths_of_a_mg_marks_the_pitch_the_load_pours_at(
    make_cell: Callable[..., Cell],
) -> None:
    cell = make_cell(pour_mg=[0.3, 0.0])  # step 1 at 12° pours 0.3 mg, then nothing
    await cell.run()
    assert cell.controller._spoon.flow_pitch_deg == 12.0
    less = make_cell(pour_mg=[0.25, 0.0])
    await less.run()
    assert less.controller._spoon.flow_pitch_deg is None
    flat = make_cell(lab_with(dispense={"pitch_start_deg": 0.5}), pour_mg=[0.3, 0.0], policy=ScriptedPolicy(0.0))
    await flat.run()
    assert flat.controller._spoon.flow_pitch_deg == 0.5  # a pitch below 1° is a pitch too


async def test_a_low_confidence_measurement_is_recorded_as_such_and_attempts_add_up_to_the_scoop_loop(
    make_cell: Callable[..., Cell],
) -> None:
    cell = make_cell(fills=[3.0, 22.0])
    cell.fills.low_confidence = True
    result = await cell.run()
    assert [a.low_confidence for a in result.scoop_attempts] == [True, True]
    assert [a["low_confidence"] for a in cell.bus.of("scoop_attempt")] == [True, True]
    assert sum(a.duration_s for a in result.scoop_attempts) <= result.durations_s["scoop_loop"] + 1e-9
    plain = await make_cell().run()
    assert plain.scoop_attempts[0].low_confidence is False


# --- the transfer: straight across only from close by, level or above --------------------------------
def _at(x: float, y: float, z: float) -> Any:
    from powderbot.drivers.lab.geometry import PoseConfig

    return PoseConfig(x_m=x, y_m=y, z_m=z)


def _rack(*vials: Any) -> LabConfig:
    return LAB.model_copy(
        update={"locations": LAB.locations.model_copy(update={"vial": vials[0], "vials": list(vials)})}
    )


async def _transfer_path(make_cell: Callable[..., Cell], lab: LabConfig, vial: int = 0, n: int = 1) -> list[ToolPose]:
    """The waypoints of the move that brought the spatula over `vial` (level)."""
    cell = make_cell(lab, pour_mg=5.0)
    if n == 1:
        await cell.run(JobRequest("sugar", 10.0))
    else:
        await cell.batch(_batch(n))
    target = lab.locations.vials[vial].pose().position()
    waypoints: list[ToolPose] = next(
        c[4] for c in cell.bench.calls if c[0] == "move" and c[1].position() == target and c[1].pitch_deg == 0.0
    )
    return waypoints


async def test_a_transfer_climbs_unless_it_starts_within_ten_cm_of_the_vial_and_no_lower(
    make_cell: Callable[..., Cell],
) -> None:
    probe = make_cell()
    await probe.run()
    lift = next(c[1] for c in reversed(probe.bench.calls) if c[0] == "move" and c[3])  # the blade in view
    transit = LAB.locations.transit_z_m
    cases = [
        ((lift.x_m + 0.1375, lift.y_m + 0.05, lift.z_m - 0.01), True),  # 14.6 cm away (5 cm in y)
        ((lift.x_m + 0.0075, lift.y_m + 0.18, lift.z_m - 0.01), True),  # 18 cm away (0.75 cm in x)
        ((lift.x_m + 0.0375, lift.y_m + 0.05, lift.z_m + 0.05), True),  # 6 cm away, but below the vial
        ((lift.x_m + 0.0375, lift.y_m + 0.05, lift.z_m - 0.01), False),  # 6 cm away, above it: straight across
    ]
    for (x, y, z), climbs in cases:
        path = await _transfer_path(make_cell, _rack(_at(x, y, z)))
        assert (transit in [p.z_m for p in path]) is climbs, (x, y, z)


async def test_vial_to_vial_exactly_ten_cm_apart_is_still_across_the_rack(make_cell: Callable[..., Cell]) -> None:
    path = await _transfer_path(make_cell, _rack(_at(0.6, -0.05, 0.16), _at(0.6, 0.05, 0.16)), vial=1, n=2)
    assert [p.position() for p in path] == [(0.6, -0.05, 0.16), (0.6, 0.05, 0.16)]


async def test_a_vial_outside_the_safe_zone_is_refused_naming_the_transfer(make_cell: Callable[..., Cell]) -> None:
    result = await make_cell(_rack(_at(0.76, 0.18, 0.16))).run()
    assert result.outcome is Outcome.FAULT
    assert result.reason.startswith("SafetyViolation: controller: transfer to vial 1: waypoint ")
    batch = await make_cell(_rack(_at(0.74, 0.18, 0.16), _at(0.76, 0.18, 0.16)), pour_mg=5.0).batch(_batch(2))
    assert [r.outcome for r in batch.results] == [Outcome.OK, Outcome.FAULT]
    assert batch.results[1].reason.startswith(
        "SafetyViolation: controller: across the rack to vial 2: waypoint 1 at (0.7600, 0.1800, 0.1600) m"
    )


async def test_an_empty_spatula_travels_unladen_and_a_loaded_one_at_the_transfer_dynamics(
    make_cell: Callable[..., Cell],
) -> None:
    cell = make_cell()
    await cell.run()
    unladen, transfer = DynamicsFactor(*LAB.throughput.unladen), DynamicsFactor(*LAB.velocity.transfer)  # type: ignore[misc]
    calls = cell.bench.calls
    tool = LAB.locations.tool_holder.pose().position()
    gripped = next(i for i, c in enumerate(calls) if c[0] == "gripper.grip" and c[1] == tool)
    stroke = next(i for i, c in enumerate(calls) if c[0] == "move" and c[3])
    carrying_the_empty_tool = [c[2] for c in calls[gripped:stroke] if c[0] == "move"]
    assert carrying_the_empty_tool and set(carrying_the_empty_tool) == {unladen}
    vial = LAB.locations.vials[0].pose().position()
    to_the_vial = next(c[2] for c in calls if c[0] == "move" and c[1].position() == vial)
    assert to_the_vial == transfer
    put_back = max(i for i, c in enumerate(calls) if c[0] == "gripper.open" and c[1] == tool)
    after_the_tool = [c[2] for c in calls[put_back:] if c[0] == "move"][1:]  # after leaving the holder
    assert after_the_tool and set(after_the_tool) == {unladen}  # the spatula is parked: nothing rides along


# --- the cell's clock, watchdogs, power-on and start-up warnings --------------------------------------
class FastClock:
    """A clock whose robot time runs `speedup` times faster than the event loop's."""

    def __init__(self, speedup: float) -> None:
        self.speedup = speedup

    def now(self) -> float:
        return asyncio.get_running_loop().time() * self.speedup

    async def sleep(self, seconds: float) -> None:
        await asyncio.sleep(seconds / self.speedup)

    def timeout(self, seconds: float) -> Any:
        return asyncio.timeout(seconds / self.speedup)


class PlainClock(FastClock):
    """A clock that says nothing of a speedup (a real-time clock)."""

    def __init__(self) -> None:
        pass

    def now(self) -> float:
        return asyncio.get_running_loop().time()

    async def sleep(self, seconds: float) -> None:
        await asyncio.sleep(seconds)

    def timeout(self, seconds: float) -> Any:
        return asyncio.timeout(seconds)


def _clocked(make_cell: Callable[..., Cell], clock: Any, load_container_s: float) -> Cell:
    cell = make_cell(lab_with(watchdogs={"load_container_s": load_container_s}))
    cell.controller.devices.clock = clock
    controller = WeighingController(cell.controller.lab, cell.controller.devices, cell.policy, cell.bus)
    return Cell(controller, cell.bench, cell.bus, cell.policy, cell.fills)


async def test_a_stage_that_outlives_its_watchdog_faults_the_job_naming_it(make_cell: Callable[..., Cell]) -> None:
    # Loading the container is six moves of the fake arm: 3 s.
    result = await make_cell(lab_with(watchdogs={"load_container_s": 1.0})).run()
    assert result.outcome is Outcome.FAULT
    assert "execute_loadContainer took longer than 1 s (robot time)" in result.reason


async def test_watchdogs_count_robot_time_on_a_clock_faster_than_the_loop(make_cell: Callable[..., Cell]) -> None:
    fast = await _clocked(make_cell, FastClock(4.0), 8.0).run()  # 8 robot s = 2 loop s < the 3 s load
    assert fast.outcome is Outcome.FAULT and "took longer than 8 s" in fast.reason
    plain = await _clocked(make_cell, PlainClock(), 5.0).run()  # no speedup: robot time is loop time
    assert plain.outcome is Outcome.OK


async def test_a_device_that_fails_at_power_on_holds_the_controller_with_its_error(
    make_cell: Callable[..., Cell],
) -> None:
    cell = make_cell()
    cell.bench.open_fault = DeviceFault("fake gripper", "not responding")
    await asyncio.wait_for(cell.controller.power_on_if_needed(), SIM_LIMIT_S)
    assert cell.controller.state == "held"
    assert cell.controller.held_reason == "DeviceFault: fake gripper: not responding"


async def test_a_lab_that_asks_for_the_cem_planner_warns_once_when_an_adaptive_job_has_none(
    make_cell: Callable[..., Cell],
) -> None:
    from structlog.testing import capture_logs

    cem = lab_with(scoop={"planner": "cem"})

    async def warnings(modes: list[str], **kw: Any) -> list[MutableMapping[str, Any]]:
        with capture_logs() as logs:
            cell = make_cell(**kw)
            for mode in modes:
                await cell.run(JobRequest("sugar", 15.0, mode=mode))
        return [e for e in logs if e["event"] == "scoop_planner_not_built"]

    warned = await warnings(["adaptive-dual", "adaptive-dual"], lab=cem)
    assert len(warned) == 1 and warned[0]["lab"] == "<builtin sim_lab.toml>"  # once per controller
    assert await warnings(["fixed-high"], lab=cem) == []  # a fixed mode plans no stroke
    assert await warnings(["adaptive-dual"], lab=cem, scoop_planner=ScriptedPlanner([None])) == []  # one built
    assert await warnings(["adaptive-dual"], lab=LAB) == []  # Algorithm 2 asked for


async def test_the_first_stage_is_timed_from_the_jobs_start_not_the_clocks(make_cell: Callable[..., Cell]) -> None:
    cell = make_cell()
    cell.controller.clock.now()  # the clock starts here, before the power-on's second
    result = await cell.run()
    assert result.started_at_s >= 1.0
    assert sum(result.durations_s.values()) == pytest.approx(result.total_s, abs=1e-6)


async def test_an_empty_container_holder_or_a_station_outside_the_zone_is_named_in_the_fault(
    make_cell: Callable[..., Cell],
) -> None:
    cell = make_cell()
    cell.bench.grip_misses = {1}  # nothing in the container holder
    result = await cell.run()
    assert result.reason == "DeviceFault: fake gripper: closed on nothing at the container holder"
    station = LAB.locations.scoop_station.model_copy(update={"x_m": 0.76})
    far = LAB.model_copy(update={"locations": LAB.locations.model_copy(update={"scoop_station": station})})
    result = await make_cell(far).run()
    assert result.reason.startswith("SafetyViolation: controller: approach scoop station: waypoint ")


async def test_a_container_gone_from_the_station_or_a_home_outside_the_zone_is_named_at_the_unload(
    make_cell: Callable[..., Cell],
) -> None:
    cell = make_cell()
    cell.bench.grip_misses = {3}  # container holder, tool holder, then nothing at the scoop station
    result = await cell.run()
    assert result.reason == "DeviceFault: fake gripper: closed on nothing at the scoop station"
    home = LAB.locations.home.model_copy(update={"z_m": 0.65})  # above z_max = 0.60
    high = LAB.model_copy(update={"locations": LAB.locations.model_copy(update={"home": home})})
    cell = make_cell(high)
    cell.bench.pose = LAB.locations.home.pose()  # the arm starts where it can be
    result = await cell.run()
    assert result.outcome is Outcome.FAULT and "SafetyViolation: controller: home: waypoint " in result.reason
