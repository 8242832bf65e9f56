"""Issue 19: fault injection (drivers/faults.py) and the plausibility guard on every scale reading."""

from __future__ import annotations

import math
from typing import Any

import pytest

from powderbot.controller.controller import WeighingController
from powderbot.controller.lab.config import load_lab
from powderbot.controller.lab.devices import build_devices
from powderbot.controller.policies import load_policy
from powderbot.controller.results import JobRequest, Outcome
from powderbot.drivers.clock import LoopClock
from powderbot.drivers.errors import ConfigError, DeviceFault, DeviceTimeout, ProtocolError
from powderbot.drivers.faults import FaultsConfig, parse_faults
from powderbot.drivers.lab.materials import builtin_library

pytestmark = pytest.mark.simtime

LAB = load_lab()
SUGAR = builtin_library().get("sugar")
POLICY = load_policy(LAB.dispense.policy_model)


def _devices(seed: int = 1, **rates: Any) -> Any:
    return build_devices(LAB, SUGAR, LoopClock(), seed=seed, faults=FaultsConfig(**rates))


async def _job(seed: int = 1, **rates: Any) -> Any:
    devices = _devices(seed, **rates)
    controller = WeighingController(LAB, devices, POLICY)
    try:
        return await controller.run_job(JobRequest("sugar", 15.0)), devices
    finally:
        await devices.close()


def test_the_fault_option_parses_kinds_and_names_a_wrong_one() -> None:
    assert parse_faults("random").active
    assert not parse_faults("none").active
    config = parse_faults("scale_nan=0.5, glitch_mg=200, seed=4")
    assert (config.scale_nan, config.glitch_mg, config.seed) == (0.5, 200.0, 4)
    with pytest.raises(ConfigError, match="unknown fault kind 'scale_explodes'"):
        parse_faults("scale_explodes=0.1")
    with pytest.raises(ConfigError, match="scale_nan"):
        parse_faults("scale_nan=2")


async def test_a_silent_scale_times_out_and_stays_silent() -> None:
    devices = _devices(scale_silent=1.0)
    await devices.scale.connect()
    for _ in range(2):
        with pytest.raises(DeviceTimeout, match="silent scale"):
            await devices.scale.read()


async def test_garbled_replies_are_protocol_errors() -> None:
    devices = _devices(scale_garbled=1.0)
    await devices.scale.connect()
    with pytest.raises(ProtocolError, match="garbled"):
        await devices.scale.read()


async def test_a_nan_reading_is_a_fault_never_a_weight() -> None:
    devices = _devices(scale_nan=1.0)
    await devices.scale.connect()
    with pytest.raises(DeviceFault, match="not a number"):
        await devices.scale.read()


async def test_a_glitch_of_1000_mg_after_tare_is_flagged_not_weighed() -> None:
    devices = _devices(scale_glitch=1.0)  # every reading glitches; tare is not a reading
    await devices.connect()
    await devices.scale.tare(15.0)
    with pytest.raises(DeviceFault, match="more than the spoon can hold"):
        await devices.scale.read_stable(15.0)


async def test_readings_that_never_settle_time_out() -> None:
    devices = _devices(scale_unsettled=1.0)
    await devices.scale.connect()
    with pytest.raises(DeviceTimeout, match="never settles"):
        await devices.scale.read_stable(5.0)


async def test_gripper_fault_at_power_on_ends_the_job_held_with_the_devices_error() -> None:
    devices = _devices(gripper_fault=1.0)
    controller = WeighingController(LAB, devices, POLICY)
    await controller.power_on_if_needed()
    assert controller.state == "held" and "injected" in controller.held_reason
    await devices.close()


@pytest.mark.parametrize(
    "kind, words",
    [("arm_reflex", "cartesian_reflex"), ("arm_control_error", "communication_constraints_violation")],
)
async def test_an_arm_error_mid_job_is_a_fault_with_its_message(kind: str, words: str) -> None:
    rates: dict[str, Any] = {kind: 0.2}
    result, devices = await _job(**rates)
    assert result.outcome is Outcome.FAULT and words in result.reason
    assert kind in devices.injected_faults


async def test_a_camera_stall_faults_the_job_and_dropped_frames_are_retried() -> None:
    stalled, _ = await _job(camera_stall=1.0)
    assert stalled.outcome is Outcome.FAULT and "no frame" in stalled.reason
    dropped, devices = await _job(camera_drop=0.2)
    assert "camera_drop" in devices.injected_faults
    assert dropped.outcome in (Outcome.OK, Outcome.OUT_OF_TOLERANCE)  # retries absorb a dropped frame


async def test_injected_depletion_ends_the_job_depleted() -> None:
    result, _ = await _job(depletion=1.0)
    assert result.outcome is Outcome.DEPLETED


async def test_injection_is_seeded_the_same_seed_gives_the_same_faults() -> None:
    first = await _job(seed=5, camera_drop=0.1, scale_garbled=0.02)
    second = await _job(seed=5, camera_drop=0.1, scale_garbled=0.02)
    assert first[1].injected_faults == second[1].injected_faults
    assert first[0].outcome is second[0].outcome and first[0].final_mg == second[0].final_mg


def test_no_nan_survives_into_a_stored_result() -> None:
    from powderbot.controller.service.store import JobStore

    store = JobStore(":memory:")
    store.add(JobRequest("sugar", 15.0, id="j"))
    from powderbot.controller.results import JobResult

    store.record_result(JobResult("j", "sugar", 15.0, 2.0, "adaptive-dual", final_mg=math.nan), "done")
    assert store.get("j")["result"]["final_mg"] is None  # type: ignore[index]
    store.append_event("j", "scale_reading", {"mass_mg": math.inf})
    assert store.events("j")[-1]["data"]["mass_mg"] is None
