"""The FLIP action mapping and stop rule, pinned at their bounds (issue 22): what a policy output
means in robot units decides how much powder falls, and the stop rule decides when dosing ends."""

from __future__ import annotations

import math

import numpy as np
import pytest

from powderbot.models.flip_actions import (
    NO_ACTION,
    apply_incline,
    check_observation,
    incline_deg,
    is_done,
    memory_input,
    observation,
    shake_mm,
    step_reward,
    to_physical,
)


@pytest.mark.parametrize(
    ("a1", "expected"), [(-1.0, -3.0), (0.0, 0.0), (1.0, 3.0), (0.5, 1.5), (-2.0, -3.0), (7.0, 3.0)]
)
def test_incline_spans_minus_to_plus_3_degrees_and_clips_outside_the_action_box(a1: float, expected: float) -> None:
    assert incline_deg(a1) == pytest.approx(expected)


@pytest.mark.parametrize(
    ("a2", "expected"),
    [(-1.0, 0.0), (1.0, 1000.0 / 65.0), (0.0, 500.0 / 65.0), (3.0, 1000.0 / 65.0), (-5.0, 0.0)],
)
def test_shake_spans_0_to_15_4_mm_and_clips_outside_the_action_box(a2: float, expected: float) -> None:
    assert shake_mm(a2) == pytest.approx(expected)


def test_a_shake_under_0_9_mm_is_skipped_and_one_of_exactly_0_9_mm_is_made() -> None:
    at_minimum = 2.0 * 0.9 * 65.0 / 1000.0 - 1.0  # the a₂ whose amplitude is 0.9 mm
    assert shake_mm(at_minimum) == pytest.approx(0.9)
    assert shake_mm(at_minimum - 1e-6) == 0.0
    assert shake_mm(np.nextafter(at_minimum, 2.0)) > 0.9


def test_to_physical_keeps_the_raw_action() -> None:
    action = to_physical(1.0, -1.0)
    assert (action.incline_deg, action.shake_mm, action.raw) == (pytest.approx(3.0), 0.0, (1.0, -1.0))


@pytest.mark.parametrize(
    ("pitch", "incline", "expected"),
    [(10.0, 3.0, 13.0), (1.0, -1.0, 0.0), (44.0, 1.0, 45.0), (1.0, -1.5, 1.0), (44.0, 1.5, 44.0)],
)
def test_an_incline_that_would_leave_0_to_45_degrees_is_skipped_but_the_bounds_are_reachable(
    pitch: float, incline: float, expected: float
) -> None:
    assert apply_incline(pitch, incline) == pytest.approx(expected)


def test_the_stop_rule_within_1_mg_on_overshoot_or_after_10_steps() -> None:
    assert is_done(15.5, 15.0, 1) and is_done(14.01, 15.0, 1)  # within 1 mg
    assert is_done(16.01, 15.0, 1)  # more than 1 mg over: cannot be taken back
    assert not is_done(14.0, 15.0, 1)  # exactly 1 mg short: keep dosing
    assert not is_done(16.0, 15.0, 1)  # exactly 1 mg over is neither within nor beyond
    assert not is_done(10.0, 15.0, 9) and is_done(10.0, 15.0, 10)  # the tenth step ends it
    assert not is_done(10.0, 15.0, 2, threshold_mg=4.0) and is_done(11.5, 15.0, 2, threshold_mg=4.0)
    assert is_done(10.0, 15.0, 3, episode_length=3)


def test_the_reward_gains_the_bonus_only_strictly_within_1_mg_and_grows_until_step_10() -> None:
    assert step_reward(15.5, 15.0, 0) == pytest.approx(0.5)
    assert step_reward(16.0, 15.0, 0) == pytest.approx(-1.0)  # exactly 1 mg off: no bonus
    assert step_reward(13.0, 15.0, 2) == pytest.approx(-2.0 * 1.1**2)
    assert step_reward(13.0, 15.0, 25) == pytest.approx(-2.0 * 1.1**10)  # capped at the episode length


def test_the_observation_is_float32_halved_masses_and_five_times_the_pitch_in_radians() -> None:
    obs = observation(10.0, 30.0, 15.0)
    assert obs.dtype == np.float32
    assert obs.tolist() == pytest.approx([5.0, 5.0 * math.radians(30.0), 7.5])


def test_the_memory_input_repeats_the_first_observation_and_starts_from_no_action() -> None:
    obs = observation(2.0, 10.0, 15.0)
    first = memory_input(obs, None, None)
    assert first.dtype == np.float32 and first.shape == (8,)
    assert first[:3].tolist() == first[3:6].tolist() == obs.tolist()
    assert first[6:].tolist() == list(NO_ACTION)
    later = memory_input(obs, observation(1.0, 12.0, 15.0), (0.25, 0.5))
    assert later[3:6].tolist() == pytest.approx(observation(1.0, 12.0, 15.0).tolist())
    assert later[6:].tolist() == [0.25, 0.5] and later.dtype == np.float32


def test_check_observation_refuses_a_wrong_length_or_a_non_finite_value_with_the_values() -> None:
    check_observation(observation(1.0, 2.0, 3.0))
    check_observation(np.zeros((4, 3), dtype=np.float32))  # a batch: the last axis counts
    with pytest.raises(ValueError, match=r"3 values, got shape \(3, 4\)"):
        check_observation(np.zeros((3, 4), dtype=np.float32))
    with pytest.raises(ValueError, match=r"NaN or inf: \[1.0, nan, 3.0\]"):
        check_observation(np.array([1.0, float("nan"), 3.0], dtype=np.float32))
