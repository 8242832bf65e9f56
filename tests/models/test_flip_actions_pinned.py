"""The FLIP action mapping and stop rule, pinned at their bounds (issue 22): what a policy output
means in robot units decides how much powder falls, and the stop rule decides when dosing ends."""

from __future__ import annotations

import math

import numpy as np
import pytest

from powderbot.drivers.lab.materials import builtin_library
from powderbot.models.flip_actions import (
    NO_ACTION,
    OBS_DIM,
    SCALING_METADATA,
    DispenseContext,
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

# 120 mg on the spoon, AoR 45°, 0.8 g/cm³, 100 µm, the authors' default profile (velocity 0.25).
CONTEXT = DispenseContext(120.0, 45.0, 0.8, 100.0, 0.25)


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
    assert action.incline_deg == pytest.approx(3.0)
    assert (action.shake_mm, action.raw) == (0.0, (1.0, -1.0))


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
    obs = observation(10.0, 30.0, 15.0, CONTEXT)
    assert obs.dtype == np.float32 and obs.shape == (OBS_DIM,) == (8,)
    assert obs[:3].tolist() == pytest.approx([5.0, 5.0 * math.radians(30.0), 7.5])


def test_each_feature_is_scaled_as_the_metadata_says() -> None:
    """The formula written into the ONNX file, evaluated by hand, is what `observation` computes."""
    assert SCALING_METADATA["flip.observation"] == (
        "[w_current_mg*0.5, pitch_rad*5.0, w_goal_mg*0.5, load_left_mg*0.05, (aor_deg-40)/10, "
        "bulk_density_g_cm3, log10(particle_size_um)-2, velocity/0.25]; "
        "load_left_mg = max(0, load_mg - (w_current_mg - start_mg))"
    )
    w, pitch, goal = 6.0, 20.0, 18.0
    c = DispenseContext(150.0, 32.0, 1.3, 500.0, 0.1, start_mg=2.0)
    load_left = max(0.0, 150.0 - (w - 2.0))
    expected = [
        w * 0.5,
        math.radians(pitch) * 5.0,
        goal * 0.5,
        load_left * 0.05,
        (32.0 - 40.0) / 10.0,
        1.3,
        math.log10(500.0) - 2.0,
        0.1 / 0.25,
    ]
    assert observation(w, pitch, goal, c).tolist() == pytest.approx(expected, rel=1e-6)
    assert expected[3:] == pytest.approx([7.3, -0.8, 1.3, math.log10(5.0), 0.4])


def test_the_context_of_a_library_powder_carries_its_table_features() -> None:
    sand = builtin_library().get("sand")
    c = DispenseContext.for_material(sand, 90.0, 0.5, start_mg=3.0)
    assert (c.load_mg, c.velocity, c.start_mg) == (90.0, 0.5, 3.0)
    assert (c.angle_of_repose_deg, c.bulk_density_g_per_cm3, c.particle_size_um) == (
        sand.angle_of_repose_deg,
        sand.bulk_density_g_per_cm3,
        sand.particle_size_um,
    )
    obs = observation(3.0, 10.0, 15.0, c)
    assert obs[4:].tolist() == pytest.approx(
        [
            (sand.angle_of_repose_deg - 40.0) / 10.0,
            sand.bulk_density_g_per_cm3,
            math.log10(sand.particle_size_um) - 2.0,
            2.0,
        ],
        rel=1e-6,
    )


def test_load_left_falls_as_the_reading_rises_and_never_goes_below_zero() -> None:
    c = DispenseContext(20.0, 40.0, 1.0, 100.0, 0.25)
    readings = [0.0, 5.0, 10.0, 19.0, 20.0, 25.0, 60.0]
    left = [c.load_left_mg(w) for w in readings]
    assert left == pytest.approx([20.0, 15.0, 10.0, 1.0, 0.0, 0.0, 0.0])
    features = [float(observation(w, 10.0, 15.0, c)[3]) for w in readings]
    assert features == pytest.approx([x * 0.05 for x in left], abs=1e-6)
    assert all(a >= b for a, b in zip(features[:-1], features[1:], strict=True))  # never rises as powder arrives
    assert min(features) == 0.0  # more on the balance than was loaded (noise, a misestimate): 0, not negative


def test_a_top_up_counts_only_what_left_the_spoon_since_its_start() -> None:
    """A second episode on the same dose starts at the reading so far: that powder came off an earlier load."""
    c = DispenseContext(40.0, 40.0, 1.0, 100.0, 0.25, start_mg=12.0)
    assert c.load_left_mg(12.0) == 40.0  # nothing dispensed yet in this episode
    assert c.load_left_mg(17.0) == 35.0
    assert c.load_left_mg(60.0) == 0.0
    fresh = DispenseContext(40.0, 40.0, 1.0, 100.0, 0.25)  # the same load after a tare
    assert fresh.load_left_mg(17.0) == 23.0
    assert observation(17.0, 10.0, 20.0, c)[3] == pytest.approx(35.0 * 0.05)


def test_the_memory_input_repeats_the_first_observation_and_starts_from_no_action() -> None:
    d = OBS_DIM
    obs = observation(2.0, 10.0, 15.0, CONTEXT)
    first = memory_input(obs, None, None)
    assert first.dtype == np.float32 and first.shape == (2 * d + 2,) == (18,)
    assert first[:d].tolist() == first[d : 2 * d].tolist() == obs.tolist()
    assert first[2 * d :].tolist() == list(NO_ACTION)
    earlier = observation(1.0, 12.0, 15.0, CONTEXT)
    later = memory_input(obs, earlier, (0.25, 0.5))
    assert later[d : 2 * d].tolist() == pytest.approx(earlier.tolist())
    assert later[2 * d :].tolist() == [0.25, 0.5] and later.dtype == np.float32


def test_check_observation_refuses_a_wrong_length_or_a_non_finite_value_with_the_values() -> None:
    check_observation(observation(1.0, 2.0, 3.0, CONTEXT))
    check_observation(np.zeros((4, 8), dtype=np.float32))  # a batch: the last axis counts
    with pytest.raises(ValueError, match=r"8 values, got shape \(8, 3\)"):
        check_observation(np.zeros((8, 3), dtype=np.float32))  # the authors' 3-value observation
    with pytest.raises(ValueError, match=r"3 values, got shape \(3, 4\)"):
        check_observation(np.zeros((3, 4), dtype=np.float32), dim=3)
    with pytest.raises(ValueError, match=r"NaN or inf: \[1.0, nan, 3.0\]"):
        check_observation(np.array([1.0, float("nan"), 3.0], dtype=np.float32), dim=3)
    bad = observation(1.0, 2.0, 3.0, CONTEXT)
    bad[5] = np.inf  # a broken density in the material table
    with pytest.raises(ValueError, match="NaN or inf"):
        check_observation(bad)
