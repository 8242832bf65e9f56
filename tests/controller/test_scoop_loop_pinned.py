"""Algorithm 2's scoop correction, pinned as behaviour (issue 22), the over-scoop side above all:
θ climbs to exactly θ_max, at θ_max the stroke gets shallower (never deeper), and an over-scoop at
the limit goes on to dispense instead of looping until the watchdog. Boundaries of P_fill too."""

from __future__ import annotations

from typing import Any

import pytest

from powderbot.controller.controller import DispensePolicy, WeighingController
from powderbot.controller.events import EventBus
from powderbot.controller.fill_sampler import FillMeasurement, FillSampler
from powderbot.controller.lab.config import LabConfig, ScoopConfig, load_lab
from powderbot.controller.lab.devices import build_devices
from powderbot.controller.results import JobRequest, JobResult, Outcome
from powderbot.controller.scoop_loop import (
    ScoopParams,
    ScoopVerdict,
    classify,
    corrected,
    initial_params,
    is_most_aggressive,
)
from powderbot.drivers.clock import LoopClock
from powderbot.drivers.lab.materials import builtin_library

CFG = ScoopConfig()  # θ 40° in [20°, 60°] by 5°, D 15 mm in [12, 18] by 1 mm, t_empty 16 %, t_clumps 28 %
OVER, UNDER, OK = ScoopVerdict.OVER, ScoopVerdict.UNDER, ScoopVerdict.ACCEPTED


# --- reading P_fill ----------------------------------------------------------------------------
def test_p_fill_exactly_at_either_threshold_is_accepted() -> None:
    assert classify(16.0, 16.0, 28.0) is OK
    assert classify(28.0, 16.0, 28.0) is OK
    assert classify(100.0 * 792 / 4950, 16.0, 28.0) is OK  # 792 px of the 90×55 ROI: exactly 16.0 %


def test_p_fill_just_outside_the_thresholds_is_under_or_over() -> None:
    assert classify(15.99, 16.0, 28.0) is UNDER
    assert classify(0.0, 16.0, 28.0) is UNDER
    assert classify(28.01, 16.0, 28.0) is OVER
    assert classify(100.0, 16.0, 28.0) is OVER
    assert classify(22.0, 16.0, 28.0) is OK


# --- the over-scoop side -----------------------------------------------------------------------
def test_an_over_scoop_raises_the_pitch_by_one_step_keeping_the_depth() -> None:
    assert corrected(ScoopParams(40.0, 15.0), OVER, CFG) == ScoopParams(45.0, 15.0)


def test_over_scoops_raise_theta_to_exactly_theta_max() -> None:
    assert corrected(ScoopParams(55.0, 15.0), OVER, CFG) == ScoopParams(60.0, 15.0)


def test_at_theta_max_an_over_scoop_makes_the_stroke_shallower_not_deeper() -> None:
    after = corrected(ScoopParams(60.0, 15.0), OVER, CFG)
    assert after == ScoopParams(60.0, 14.0)
    assert after.depth_mm < 15.0


def test_a_pitch_step_that_would_pass_theta_max_by_less_than_a_degree_changes_depth_instead() -> None:
    cfg = ScoopConfig(pitch_step_deg=0.5)
    assert corrected(ScoopParams(59.75, 15.0), OVER, cfg) == ScoopParams(59.75, 14.0)
    assert corrected(ScoopParams(59.5, 15.0), OVER, cfg) == ScoopParams(60.0, 15.0)


def test_repeated_over_scoops_walk_theta_up_then_depth_down_until_d_leaves_its_range() -> None:
    params, seen = initial_params(CFG), []
    while params.within(CFG):
        seen.append((params.pitch_deg, params.depth_mm))
        params = corrected(params, OVER, CFG)
    assert seen == [(40, 15), (45, 15), (50, 15), (55, 15), (60, 15), (60, 14), (60, 13), (60, 12)]
    assert params == ScoopParams(60.0, 11.0)


# --- the under-scoop side ----------------------------------------------------------------------
def test_an_under_scoop_lowers_the_pitch_then_deepens_at_theta_min() -> None:
    assert corrected(ScoopParams(40.0, 15.0), UNDER, CFG) == ScoopParams(35.0, 15.0)
    assert corrected(ScoopParams(25.0, 15.0), UNDER, CFG) == ScoopParams(20.0, 15.0)
    assert corrected(ScoopParams(20.0, 15.0), UNDER, CFG) == ScoopParams(20.0, 16.0)


def test_a_pitch_step_that_would_pass_theta_min_by_less_than_a_degree_deepens_instead() -> None:
    cfg = ScoopConfig(pitch_step_deg=0.5)
    assert corrected(ScoopParams(20.25, 15.0), UNDER, cfg) == ScoopParams(20.25, 16.0)


def test_float_noise_of_repeated_small_steps_still_reaches_theta_min() -> None:
    cfg = ScoopConfig(pitch_step_deg=0.1, pitch_init_deg=20.3)
    params = initial_params(cfg)
    for _ in range(3):
        params = corrected(params, UNDER, cfg)
    assert params.pitch_deg == pytest.approx(20.0) and params.depth_mm == 15.0  # 19.999999999999996 counts
    assert corrected(params, UNDER, cfg).depth_mm == 16.0


def test_an_accepted_scoop_keeps_its_parameters() -> None:
    assert corrected(ScoopParams(45.0, 13.0), OK, CFG) == ScoopParams(45.0, 13.0)


# --- limits -------------------------------------------------------------------------------------
def test_depth_exactly_at_its_limits_is_within_and_beyond_by_half_a_mm_is_not() -> None:
    assert ScoopParams(40.0, 12.0).within(CFG) and ScoopParams(40.0, 18.0).within(CFG)
    assert not ScoopParams(40.0, 11.5).within(CFG)
    assert not ScoopParams(40.0, 18.5).within(CFG)
    assert ScoopParams(40.0, 18.0 + 1e-12).within(CFG) and ScoopParams(40.0, 12.0 - 1e-12).within(CFG)


def test_most_aggressive_needs_both_theta_min_and_d_max() -> None:
    assert is_most_aggressive(ScoopParams(20.0, 18.0), CFG)
    assert is_most_aggressive(ScoopParams(20.0 + 1e-12, 18.0 - 1e-12), CFG)
    assert not is_most_aggressive(ScoopParams(20.5, 18.0), CFG)
    assert not is_most_aggressive(ScoopParams(20.0, 17.5), CFG)


def test_initial_parameters_are_the_configured_ones() -> None:
    assert initial_params(ScoopConfig(pitch_init_deg=33.0, depth_init_mm=13.0)) == ScoopParams(33.0, 13.0)


# --- the controller at the limit (scripted fill measurements on the simulated lab) --------------


@pytest.fixture(scope="module")
def lab() -> LabConfig:
    # Algorithm 2's scoop loop of one dose, judged by the paper's fill band (t_empty/t_clumps, not the
    # shipped lab's load bands): no top-up rescoop after the dispense (issue 18's addition).
    shipped = load_lab()
    return shipped.model_copy(update={
        "throughput": shipped.throughput.model_copy(update={"max_topups": 0}),
        "scoop": shipped.scoop.model_copy(update={"planner": "algorithm2", "aim": "fill"}),
    })  # fmt: skip


def _scripted_fill(monkeypatch: pytest.MonkeyPatch, p_fill: float) -> None:
    async def measure(self: object) -> FillMeasurement:
        return FillMeasurement(p_fill, (), "mean", 0, False, None)

    monkeypatch.setattr(FillSampler, "measure", measure)  # the class the controller uses


async def _run(
    lab: LabConfig, policy: DispensePolicy, material: str = "sugar"
) -> tuple[JobResult, list[dict[str, Any]]]:
    devices = build_devices(lab, builtin_library().get(material), LoopClock(), seed=1)
    controller = WeighingController(lab, devices, policy, EventBus(None, log_events=False))
    queue = controller.events.subscribe()
    result = await controller.run_job(JobRequest(material, 15.0))
    events = []
    while not queue.empty():
        event = queue.get_nowait()
        if event.kind == "scoop_correction":
            events.append(event.data)
    return result, events


@pytest.mark.simtime
async def test_an_over_scoop_at_the_limit_goes_on_to_dispense_instead_of_looping(
    lab: LabConfig, policy: DispensePolicy, monkeypatch: pytest.MonkeyPatch
) -> None:
    _scripted_fill(monkeypatch, 45.0)  # every scoop is a clump
    result, corrections = await _run(lab, policy)
    attempts = [(a.pitch_deg, a.depth_mm, a.verdict) for a in result.scoop_attempts]
    strokes = [(40, 15), (45, 15), (50, 15), (55, 15), (60, 15), (60, 14), (60, 13), (60, 12)]
    assert attempts == [(p, d, "over") for p, d in strokes]
    assert [(c["previous_depth_mm"], c["depth_mm"]) for c in corrections if c["pitch_deg"] == 60.0][-3:] == [
        (15.0, 14.0),
        (14.0, 13.0),
        (13.0, 12.0),
    ]
    assert result.outcome in (Outcome.OK, Outcome.OUT_OF_TOLERANCE), result.summary()
    assert "execute_transfer" in result.state_trace and "execute_dispense_step" in result.state_trace
    assert result.dispense_steps


@pytest.mark.simtime
async def test_an_over_scoop_on_the_last_allowed_attempt_dispenses(
    lab: LabConfig, policy: DispensePolicy, monkeypatch: pytest.MonkeyPatch
) -> None:
    _scripted_fill(monkeypatch, 45.0)
    short = lab.model_copy(update={"scoop": lab.scoop.model_copy(update={"max_attempts": 3})})
    result, _ = await _run(short, policy)
    assert [a.pitch_deg for a in result.scoop_attempts] == [40.0, 45.0, 50.0]
    assert result.outcome in (Outcome.OK, Outcome.OUT_OF_TOLERANCE), result.summary()
    assert result.dispense_steps


@pytest.mark.simtime
async def test_an_under_scoop_on_the_last_allowed_attempt_ends_depleted_naming_the_limit(
    lab: LabConfig, policy: DispensePolicy, monkeypatch: pytest.MonkeyPatch
) -> None:
    _scripted_fill(monkeypatch, 3.0)
    short = lab.model_copy(update={"scoop": lab.scoop.model_copy(update={"max_attempts": 3})})
    result, _ = await _run(short, policy)
    assert [a.pitch_deg for a in result.scoop_attempts] == [40.0, 35.0, 30.0]
    assert result.outcome is Outcome.DEPLETED
    assert result.reason == (
        "source container depleted: still under-scooping after 3 attempts "
        "(the limit, [scoop] max_attempts; last θ=30.0°, D=15.0 mm)"
    )
    assert not result.dispense_steps


@pytest.mark.simtime
async def test_an_under_scoop_at_the_most_aggressive_stroke_ends_depleted_saying_so(
    lab: LabConfig, policy: DispensePolicy, monkeypatch: pytest.MonkeyPatch
) -> None:
    _scripted_fill(monkeypatch, 3.0)
    result, _ = await _run(lab, policy)
    last = result.scoop_attempts[-1]
    assert (last.pitch_deg, last.depth_mm) == (20.0, 18.0)
    assert len(result.scoop_attempts) == 8  # 40 35 30 25 20 at 15 mm, then 16, 17, 18 mm
    assert result.outcome is Outcome.DEPLETED
    assert result.reason == (
        "source container depleted: under-scoop at the most aggressive parameters "
        "(θ=20.0°, D=18.0 mm) after 8 attempts"
    )


@pytest.mark.simtime
async def test_a_scoop_exactly_at_t_empty_is_accepted_first_time(
    lab: LabConfig, policy: DispensePolicy, monkeypatch: pytest.MonkeyPatch
) -> None:
    _scripted_fill(monkeypatch, lab.scoop.t_empty)
    result, corrections = await _run(lab, policy)
    assert [a.verdict for a in result.scoop_attempts] == ["accepted"]
    assert corrections == []
    assert result.outcome in (Outcome.OK, Outcome.OUT_OF_TOLERANCE)
