"""Issue 18's savings: still-detected fill sampling, joint-speed-capped motion, warm start, and the
whole dose against today's method on the same simulated lab."""

from __future__ import annotations

from typing import Any, cast

import numpy as np
import pytest

from powderbot.controller.controller import WeighingController
from powderbot.controller.events import EventBus
from powderbot.controller.fill_sampler import FillMeasurement, FillSampler, image_shift_px
from powderbot.controller.lab.config import LabConfig, ScoopConfig, load_lab
from powderbot.controller.lab.devices import build_devices
from powderbot.controller.policies import load_policy
from powderbot.controller.results import JobRequest, JobResult
from powderbot.controller.scoop_loop import ScoopParams
from powderbot.controller.scoop_memory import learned_start
from powderbot.drivers.clock import LoopClock
from powderbot.drivers.kinematics import DQ_MAX_RAD_S
from powderbot.drivers.lab.materials import builtin_library
from powderbot.drivers.sim import arm as sim_arm
from powderbot.drivers.sim import world as sim_world
from powderbot.drivers.sim.arm import SimArm
from powderbot.drivers.sim.world import PowderWorld

LAB = load_lab()
# Algorithm 2's warm start, on the paper's procedure (judged by fill): sugar under-scoops at 40° there.
PAPER = LAB.model_copy(update={"scoop": LAB.scoop.model_copy(update={"planner": "algorithm2", "aim": "fill"})})


def test_image_shift_measures_a_known_displacement() -> None:
    rng = np.random.default_rng(3)
    base = cv2_blur(rng.uniform(0, 255, (55, 90)).astype(np.float32))
    moved = np.roll(base, 3, axis=1)
    assert image_shift_px(base, base) < 0.1
    assert image_shift_px(base, moved) == pytest.approx(3.0, abs=0.5)


def cv2_blur(image: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.GaussianBlur(image, (0, 0), 2.0)


async def _lift_then_measure(lab: LabConfig) -> tuple[float, float, tuple[PowderWorld, FillMeasurement]]:
    """Grasp, scoop, lift (as the controller does) and measure; returns (lift end, first sample, world)."""
    devices = build_devices(lab, builtin_library().get("NaCl"), LoopClock(), seed=2)
    controller = WeighingController(lab, devices, load_policy(lab.dispense.policy_model), EventBus(log_events=False))
    await controller.power_on_if_needed()
    loc = lab.locations
    await controller.hands.pick(loc.container_holder, "container")
    await controller.hands.place(loc.scoop_station, "station")
    await controller.hands.pick(loc.tool_holder, "tool")
    await controller.hands.scoop(40.0, 15.0, lab.scoop.length_mm)
    world = cast(SimArm, devices.arm).world  # the simulated lab's arm
    assert world.last_motion is not None
    lifted_at = world.last_motion.ended_at_s
    sampler = FillSampler(devices.camera, devices.clock, lab.fill, lab.camera)
    measurement = await sampler.measure()
    return lifted_at, measurement.samples[0].timestamp_s, (world, measurement)


@pytest.mark.simtime
async def test_still_sampling_waits_for_the_ringing_seen_in_the_pixels() -> None:
    lifted_at, first, (world, m) = await _lift_then_measure(LAB)
    waited = first - lifted_at
    assert m.still and len(m.samples) == LAB.fill.samples
    # Not before the blade's ringing has died down, and far sooner than one 2 s Δt_update.
    envelope_mm = sim_world.TOOL_VIBRATION_MM * np.exp(-waited / sim_world.TOOL_VIBRATION_TAU_S)
    assert envelope_mm < 0.25
    assert waited < 1.5
    # Consecutive frames: 30 fps.
    gaps = np.diff([s.timestamp_s for s in m.samples])
    assert np.allclose(gaps, 1.0 / 30.0, atol=1e-6)


@pytest.mark.simtime
async def test_a_longer_ringing_makes_the_sampler_wait_longer(monkeypatch: pytest.MonkeyPatch) -> None:
    """The wait comes from the frames, not from a fixed delay: a slower-decaying arm is waited out."""
    lifted_at, first, _ = await _lift_then_measure(LAB)
    monkeypatch.setattr(sim_world, "TOOL_VIBRATION_TAU_S", 0.8)
    lifted_slow, first_slow, (_, m) = await _lift_then_measure(LAB)
    assert m.still
    assert first_slow - lifted_slow > (first - lifted_at) + 0.5


def test_joint_speed_is_capped_at_the_fr3_limits_times_the_velocity_factor() -> None:
    q0 = np.zeros(7)
    q1 = np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # 1 rad on joint 1 in what Cartesian time calls 0.1 s
    durations = sim_arm._joint_limited([0.05, 0.05], [1], [q1], q0, velocity=0.5)
    speeds = sim_arm.joint_speeds_rad_s(durations, [1], [q1], q0)
    assert np.all(speeds <= DQ_MAX_RAD_S * 0.5 + 1e-9)
    assert sum(durations) == pytest.approx(1.0 / (DQ_MAX_RAD_S[0] * 0.5))
    # A slow Cartesian plan is left alone.
    assert sim_arm._joint_limited([2.0], [0], [q1], q0, velocity=0.5) == [2.0]


def _row(material: str, mode: str, attempts: list[tuple[float, float, str]]) -> dict[str, Any]:
    return {
        "result": {
            "material": material,
            "mode": mode,
            "scoop_attempts": [{"pitch_deg": p, "depth_mm": d, "verdict": v} for p, d, v in attempts],
        }
    }


def test_warm_start_is_the_newest_accepted_adaptive_scoop_of_that_powder() -> None:
    config = ScoopConfig()
    rows = [
        _row("flour", "adaptive-dual", [(40.0, 15.0, "over"), (45.0, 15.0, "accepted")]),
        _row("sugar", "adaptive-dual", [(30.0, 15.0, "accepted")]),
        _row("flour", "adaptive-dual", [(50.0, 14.0, "accepted"), (55.0, 14.0, "over")]),
        _row("flour", "fixed-fast", [(40.0, 15.0, "accepted")]),
        _row("flour", "adaptive-dual", [(45.0, 25.0, "accepted")]),  # outside this lab's D limits
        {"result": None},
    ]
    assert learned_start(rows, "flour", config) == ScoopParams(50.0, 14.0)
    assert learned_start(rows, "sugar", config) == ScoopParams(30.0, 15.0)
    assert learned_start(rows, "NaCl", config) is None


async def _dose(lab: LabConfig, material: str, start: ScoopParams | None = None) -> JobResult:
    devices = build_devices(lab, builtin_library().get(material), LoopClock(), seed=4)
    controller = WeighingController(lab, devices, load_policy(lab.dispense.policy_model), EventBus(log_events=False))
    try:
        return await controller.run_job(JobRequest(material, 15.0), start=start)
    finally:
        await devices.close()


@pytest.mark.simtime
async def test_a_dose_takes_far_less_robot_time_than_the_baseline_and_still_lands() -> None:
    today = await _dose(LAB.baseline(), "NaCl")
    now = await _dose(LAB, "NaCl")
    assert today.outcome.value == now.outcome.value == "ok"
    assert now.total_s < 0.65 * today.total_s
    for stage in ("load_container", "grasp_tool", "unload"):
        assert now.durations_s[stage] < 0.7 * today.durations_s[stage]


@pytest.mark.simtime
async def test_warm_start_skips_the_corrections_the_initial_scoop_needs() -> None:
    cold = await _dose(PAPER, "sugar")
    accepted = [a for a in cold.scoop_attempts if a.verdict == "accepted"][-1]
    assert len(cold.scoop_attempts) > 1  # sugar is under-scooped at the initial 40°
    warm = await _dose(PAPER, "sugar", start=ScoopParams(accepted.pitch_deg, accepted.depth_mm))
    assert (warm.scoop_attempts[0].pitch_deg, warm.scoop_attempts[0].depth_mm) == (
        accepted.pitch_deg,
        accepted.depth_mm,
    )
    # It skips the corrections: none of the cold start's rejected settings is tried again. (Whether the
    # hint is then accepted at once is a draw: on the bounded scoop model sugar's fill at 35° sits
    # within a few points of t_empty, so "fewer attempts" is not a property of the warm start.)
    rejected = {(a.pitch_deg, a.depth_mm) for a in cold.scoop_attempts if a.verdict != "accepted"}
    assert not rejected & {(a.pitch_deg, a.depth_mm) for a in warm.scoop_attempts}
    # The baseline ignores the hint.
    base = await _dose(LAB.baseline(), "sugar", start=ScoopParams(accepted.pitch_deg, accepted.depth_mm))
    assert base.scoop_attempts[0].pitch_deg == LAB.scoop.pitch_init_deg
