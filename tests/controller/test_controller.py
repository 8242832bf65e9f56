"""Whole weighing jobs on the simulated lab, on simulated time (no real-time sleeps)."""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

import pytest

from powderbot.controller.controller import DispensePolicy, WeighingController
from powderbot.controller.events import EventBus
from powderbot.controller.lab.config import LabConfig, load_lab
from powderbot.controller.lab.devices import build_devices
from powderbot.controller.results import JobRejected, JobRequest, JobResult, Outcome
from powderbot.controller.service.store import JobStore
from powderbot.drivers.clock import LoopClock
from powderbot.drivers.devices import Devices
from powderbot.drivers.lab.materials import builtin_library
from powderbot.drivers.protocols import GripperStatus
from powderbot.drivers.sim.world import Place
from powderbot.statecharts.weighing import WEIGHING

pytestmark = pytest.mark.simtime

POWDERS = ["SiO2", "sugar", "NaCl", "semolina", "NaHCO3", "pectin", "flour"]


@pytest.fixture(scope="module")
def lab() -> LabConfig:
    """The paper's procedure: Algorithm 2 from point A, judged by the global fill band (`aim = "fill"`);
    the aimed loop of the shipped lab is pinned in tests/controller/test_scoop_planner.py and test_load_aim.py."""
    shipped = load_lab()
    paper = shipped.scoop.model_copy(update={"planner": "algorithm2", "aim": "fill"})
    return shipped.model_copy(update={"scoop": paper})


def make_controller(
    lab: LabConfig,
    policy: DispensePolicy,
    material: str,
    *,
    seed: int = 0,
    fill_height_mm: float | None = None,
    store: JobStore | None = None,
) -> tuple[WeighingController, Devices]:
    devices = build_devices(
        lab, builtin_library().get(material), LoopClock(), seed=seed, fill_height_mm=fill_height_mm
    )
    return WeighingController(lab, devices, policy, EventBus(store, log_events=False)), devices


async def weigh(
    lab: LabConfig, policy: DispensePolicy, material: str, target_mg: float = 15.0, **kwargs: Any
) -> JobResult:
    controller, _ = make_controller(lab, policy, material, **kwargs)
    return await controller.run_job(JobRequest(material, target_mg))


@pytest.mark.parametrize("material", POWDERS)
async def test_full_job_ends_judged_by_its_tolerance(lab: LabConfig, policy: DispensePolicy, material: str) -> None:
    result = await weigh(lab, policy, material, 15.0, seed=3)
    assert result.outcome in (Outcome.OK, Outcome.OUT_OF_TOLERANCE), result.summary()
    assert result.error_mg is not None and result.final_mg is not None
    assert (result.outcome is Outcome.OK) == (abs(result.error_mg) <= result.tolerance_mg), result.summary()
    # Nothing ran away: every step but the last was short of the goal by at least E_threshold (1 mg).
    band = lab.dispense.error_threshold_mg
    assert all(s.error_mg <= -band + 1e-9 for s in result.dispense_steps[:-1]), result.summary()
    # The scoop that was dispensed: accepted, or an over-scoop the loop could not correct (Algorithm 2).
    dispensed = result.scoop_attempts[-1]
    assert dispensed.verdict in ("accepted", "over"), result.summary()
    # Dual velocity (Section 3.4): slow when that scoop's pitch is below the threshold.
    slow = dispensed.pitch_deg < lab.velocity.dual_threshold_pitch_deg
    assert result.dispense_velocity == ("slow" if slow else "fast"), result.summary()


async def test_state_trace_follows_the_statechart(lab: LabConfig, policy: DispensePolicy) -> None:
    result = await weigh(lab, policy, "NaCl", seed=1)
    trace = ["off", "idle", *result.state_trace]
    for before, after in zip(trace, trace[1:], strict=False):
        assert WEIGHING.edges_between(before, after), f"no declared transition {before} -> {after}"
    assert trace[-3:] == ["execute_unload", "complete", "idle"]


async def test_under_scoop_lowers_pitch_then_deepens(lab: LabConfig, policy: DispensePolicy) -> None:
    # A container filled only 7 mm deep: the central stroke barely dips into the powder.
    result = await weigh(lab, policy, "sugar", seed=1, fill_height_mm=7.0)
    attempts = [(a.pitch_deg, a.depth_mm, a.verdict) for a in result.scoop_attempts]
    assert attempts[0] == (40.0, 15.0, "under")
    pitches = [a[0] for a in attempts]
    assert pitches[:5] == [40.0, 35.0, 30.0, 25.0, 20.0]  # lower pitch first …
    assert attempts[5][:2] == (20.0, 16.0)  # … then a deeper stroke once θ would fall below θ_min
    assert attempts[-1][2] == "accepted"
    assert result.outcome in (Outcome.OK, Outcome.OUT_OF_TOLERANCE)
    assert "execute_scoopLoop_scoop" in result.state_trace


async def test_over_scoop_of_cohesive_powder_raises_pitch(lab: LabConfig, policy: DispensePolicy) -> None:
    # Thresholds that call any visible load an over-scoop, so the first stroke is one whatever the seed.
    strict = lab.model_copy(update={"scoop": lab.scoop.model_copy(update={"t_empty": 1.0, "t_clumps": 2.0})})
    result = await weigh(strict, policy, "flour", seed=2)
    first, second = result.scoop_attempts[:2]
    assert (first.pitch_deg, first.verdict) == (40.0, "over")
    assert second.pitch_deg == 45.0 and second.depth_mm == first.depth_mm


async def test_depleted_container_ends_depleted_with_alert(lab: LabConfig, policy: DispensePolicy) -> None:
    controller, devices = make_controller(lab, policy, "sugar", fill_height_mm=2.0)
    alerts = []
    queue = controller.events.subscribe()
    result = await controller.run_job(JobRequest("sugar", 15.0))
    while not queue.empty():
        event = queue.get_nowait()
        if event.kind == "operator_alert":
            alerts.append(event.data)
    assert result.outcome is Outcome.DEPLETED
    assert alerts and alerts[0]["alert"] == "source_depleted"
    assert controller.state == "held"
    last = result.scoop_attempts[-1]
    assert (last.pitch_deg, last.depth_mm, last.verdict) == (20.0, 18.0, "under")
    assert devices.sim is not None and devices.sim.world.tool_place is Place.HOLDER  # put back safely


async def test_abort_during_dispensing_retreats_and_records_aborted(lab: LabConfig, policy: DispensePolicy) -> None:
    controller, devices = make_controller(lab, policy, "semolina", seed=4)
    job = asyncio.create_task(controller.run_job(JobRequest("semolina", 15.0)))
    await controller.machine.wait_for("execute_dispense_step")
    await controller.abort_job()
    result = await job
    assert result.outcome is Outcome.ABORTED
    assert "retreat" in result.state_trace and result.state_trace[-2:] == ["aborted", "idle"]
    world = devices.sim.world if devices.sim else None
    assert world is not None
    assert world.tool_place is Place.HOLDER and world.container_place is Place.HOLDER
    home = lab.locations.home
    assert world.tcp.position() == pytest.approx((home.x_m, home.y_m, home.z_m), abs=1e-6)


async def test_scale_that_stops_answering_mid_dispense_ends_in_fault(
    lab: LabConfig, policy: DispensePolicy, tmp_path: Path
) -> None:
    store = JobStore(tmp_path / "results.sqlite")
    controller, devices = make_controller(lab, policy, "NaCl", seed=1, store=store)
    request = JobRequest("NaCl", 15.0)
    store.add(request, status="running")
    job = asyncio.create_task(controller.run_job(request))
    await controller.machine.wait_for("execute_dispense_step")
    assert devices.sim is not None
    devices.sim.scale.stalled = True
    result = await job
    store.record_result(result, "failed")
    assert result.outcome is Outcome.FAULT
    assert "sim scale" in result.reason and "no reply" in result.reason
    assert controller.state == "held"
    assert devices.sim.world.tool_place is Place.HOLDER  # the retreat still returned the tool
    saved = store.get(request.id)
    assert saved is not None and saved["outcome"] == "fault"
    assert any(e["kind"] == "fault" for e in store.events(request.id))


@pytest.mark.parametrize("target_mg", [0.5, 500.0, float("nan")])
async def test_target_outside_the_configured_range_is_refused_before_anything_moves(
    lab: LabConfig,
    policy: DispensePolicy,
    target_mg: float,
) -> None:
    controller, devices = make_controller(lab, policy, "sugar")
    with pytest.raises(JobRejected, match="target"):
        await controller.run_job(JobRequest("sugar", target_mg))
    assert devices.sim is not None and devices.sim.arm.path_log == []
    assert controller.state == "off"


async def test_fixed_mode_takes_the_first_scoop_without_correction(lab: LabConfig, policy: DispensePolicy) -> None:
    controller, _ = make_controller(lab, policy, "flour", seed=2)
    result = await controller.run_job(JobRequest("flour", 15.0, mode="fixed-high"))
    assert len(result.scoop_attempts) == 1
    assert (result.scoop_attempts[0].pitch_deg, result.scoop_attempts[0].depth_mm) == (40.0, 15.0)
    assert result.dispense_velocity == "fast"


async def test_dual_velocity_is_slow_below_40_degrees(lab: LabConfig, policy: DispensePolicy) -> None:
    result = await weigh(lab, policy, "sugar", seed=1, fill_height_mm=7.0)  # ends at θ = 20°
    assert result.scoop_attempts[-1].pitch_deg < 40.0
    assert result.dispense_velocity == "slow"


async def test_abort_whose_retreat_cannot_put_the_tool_back_holds_for_the_operator(
    lab: LabConfig, policy: DispensePolicy
) -> None:
    from powderbot.drivers.errors import DeviceFault

    controller, devices = make_controller(lab, policy, "semolina", seed=4)
    job = asyncio.create_task(controller.run_job(JobRequest("semolina", 15.0)))
    await controller.machine.wait_for("execute_dispense_step")

    async def jammed_open(speed: int = 255, force: int = 128) -> GripperStatus:
        raise DeviceFault("sim gripper", "fingers jammed")

    devices.gripper.open = jammed_open  # type: ignore[method-assign]
    await controller.abort_job()
    result = await job
    assert result.outcome is Outcome.FAULT
    assert "aborted by operator" in result.reason and "fingers jammed" in result.reason
    assert controller.state == "held"  # never on to idle and the next job with the tool in hand
    assert controller.holding_tool


async def test_depleted_reason_says_why(lab: LabConfig, policy: DispensePolicy) -> None:
    result = await weigh(lab, policy, "sugar", fill_height_mm=2.0)
    assert "most aggressive parameters (θ=20.0°, D=18.0 mm)" in result.reason
