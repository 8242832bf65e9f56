"""The weighing machine driven by an in-test model: no hardware, only the contract in docs/statechart.md."""

from __future__ import annotations

import asyncio
from typing import Any

import pytest
import structlog.testing
from transitions import MachineError
from transitions.core import EventData

from powderbot.controller.lab.config import WatchdogConfig
from powderbot.statecharts.factory import NoTransitionTaken, WatchdogExpired, build_machine
from powderbot.statecharts.weighing import WEIGHING, Statechart, StateSpec, TransitionSpec, validate

WAIT_S = 2.0  # bound on robot time for a whole job of the in-test model, whose callbacks take none

# On simulated time (a FastForwardLoop) a watchdog of 10 robot-ms fires after exactly 10 ms of the
# loop's clock, never early because the machine was busy: on a wall clock, a loaded machine let a
# scaled-down watchdog expire before the scripted hang was reached.
pytestmark = pytest.mark.simtime


class RecordingModel:
    """Implements every name of the contract; scripted verdicts, optional hang or failure points."""

    def __init__(
        self,
        verdicts: list[str] | None = None,
        steps_to_finish: int = 1,
        hang_in: str | None = None,
        fail_in: str | None = None,
        hang_on_call: int = 1,
    ) -> None:
        self.verdicts = list(verdicts or ["ok"])  # per measure: ok | under | over | depleted | none
        self.steps_to_finish = steps_to_finish
        self.hang_in = hang_in
        self.hang_on_call = hang_on_call  # the n-th call of hang_in hangs; earlier ones return
        self.fail_in = fail_in
        self.calls: list[str] = []
        self.trace: list[str] = []
        self.verdict = ""
        self.steps = 0
        self.stop_reason: str | None = None
        self.fault_error: BaseException | None = None
        self.job: object = None

    async def _work(self, name: str) -> None:
        self.calls.append(name)
        if name == self.fail_in:
            raise RuntimeError(f"{name} broke")
        if name == self.hang_in and self.calls.count(name) == self.hang_on_call:
            try:
                await asyncio.Event().wait()
            except asyncio.CancelledError:
                self.calls.append(f"cancelled:{name}")
                raise
        await asyncio.sleep(0)

    # activities -------------------------------------------------------------------------------
    async def do_load_container(self, event: EventData) -> None:
        await self._work("do_load_container")

    async def do_grasp_tool(self, event: EventData) -> None:
        await self._work("do_grasp_tool")

    async def do_scoop(self, event: EventData) -> None:
        await self._work("do_scoop")

    async def do_measure(self, event: EventData) -> None:
        await self._work("do_measure")
        self.verdict = self.verdicts.pop(0)

    async def do_transfer(self, event: EventData) -> None:
        await self._work("do_transfer")

    async def do_prepare_dispense(self, event: EventData) -> None:
        await self._work("do_prepare_dispense")

    async def do_dispense_step(self, event: EventData) -> None:
        await self._work("do_dispense_step")
        self.steps += 1

    async def do_settle(self, event: EventData) -> None:
        await self._work("do_settle")

    async def do_next_vial(self, event: EventData) -> None:
        await self._work("do_next_vial")

    async def do_unload(self, event: EventData) -> None:
        await self._work("do_unload")

    async def do_report_complete(self, event: EventData) -> None:
        await self._work("do_report_complete")

    async def do_retreat(self, event: EventData) -> None:
        await self._work("do_retreat")

    async def do_report_aborted(self, event: EventData) -> None:
        await self._work("do_report_aborted")

    async def do_alert_depleted(self, event: EventData) -> None:
        await self._work("do_alert_depleted")

    # guards -----------------------------------------------------------------------------------
    def is_scoop_accepted(self, event: EventData) -> bool:
        if self.verdict == "explode":
            raise ValueError("guard exploded")
        return self.verdict == "ok"

    def is_source_depleted(self, event: EventData) -> bool:
        return self.verdict == "depleted"

    def is_under_scoop(self, event: EventData) -> bool:
        return self.verdict == "under"

    def is_over_scoop(self, event: EventData) -> bool:
        return self.verdict == "over"

    def is_dispense_finished(self, event: EventData) -> bool:
        return self.steps >= self.steps_to_finish

    def is_spatula_short(self, event: EventData) -> bool:
        return False

    def has_next_vial(self, event: EventData) -> bool:
        return False

    def needs_rescoop(self, event: EventData) -> bool:
        return False

    def was_aborted(self, event: EventData) -> bool:
        return self.stop_reason == "abort"

    def was_depleted(self, event: EventData) -> bool:
        return self.stop_reason == "depleted"

    # actions ----------------------------------------------------------------------------------
    async def connect_devices(self, event: EventData) -> None:
        self.calls.append("connect_devices")

    def begin_job(self, event: EventData) -> None:
        self.calls.append("begin_job")
        self.job = event.kwargs.get("job")
        self.stop_reason = None

    def raise_aggression(self, event: EventData) -> None:
        self.calls.append("raise_aggression")

    def record_topup(self, event: EventData) -> None:
        self.calls.append("record_topup")

    def lower_aggression(self, event: EventData) -> None:
        self.calls.append("lower_aggression")

    def record_depleted(self, event: EventData) -> None:
        self.calls.append("record_depleted")
        self.stop_reason = "depleted"

    def record_abort(self, event: EventData) -> None:
        self.calls.append("record_abort")
        self.stop_reason = "abort"

    def record_fault(self, event: EventData) -> None:
        self.calls.append("record_fault")
        self.stop_reason = "fault"
        self.fault_error = event.kwargs.get("error")

    def clear_fault(self, event: EventData) -> None:
        self.calls.append("clear_fault")
        self.fault_error = None

    def record_hold(self, event: EventData) -> None:
        self.calls.append("record_hold")
        self.stop_reason = event.kwargs.get("reason", "hold")

    def record_transition(self, event: EventData) -> None:
        self.trace.append(self.state)

    state: str  # set by the machine


def make(model: RecordingModel, **kwargs: Any) -> Any:
    return build_machine(model, kwargs.pop("watchdogs", WatchdogConfig()).model_dump(), **kwargs)


async def run_job(model: RecordingModel, machine: Any, *until: str) -> str:
    await model.power_on()  # type: ignore[attr-defined]
    await model.start(job="job-1")  # type: ignore[attr-defined]
    state: str = await asyncio.wait_for(machine.wait_for(*until), WAIT_S)
    return state


PROCEDURE_HEAD = ["execute_loadContainer", "execute_graspTool"]
PROCEDURE_TAIL = ["execute_unload", "complete", "idle"]


async def test_happy_path_trace() -> None:
    model = RecordingModel(steps_to_finish=2)
    machine = make(model)
    assert model.state == "off" and model.calls == []  # initial state is set, not entered
    reached = await run_job(model, machine, "complete")
    assert reached == "complete"
    await asyncio.wait_for(machine.wait_for("idle"), WAIT_S)
    assert model.trace == [
        "idle",
        *PROCEDURE_HEAD,
        "execute_scoopLoop_scoop",
        "execute_scoopLoop_measure",
        "execute_transfer",
        "execute_dispense_prepare",
        "execute_dispense_step",
        "execute_dispense_settle",
        "execute_dispense_step",
        "execute_dispense_settle",
        *PROCEDURE_TAIL,
    ]
    assert model.job == "job-1"
    assert model.calls[:3] == ["connect_devices", "begin_job", "do_load_container"]
    assert model.calls[-2:] == ["do_unload", "do_report_complete"]
    assert model.fault_error is None


async def test_trigger_returns_once_next_activity_started() -> None:
    model = RecordingModel(hang_in="do_load_container")
    machine = make(model)
    await model.power_on()  # type: ignore[attr-defined]
    assert await model.start(job="j") is True  # type: ignore[attr-defined]
    assert model.state == "execute_loadContainer"
    await asyncio.sleep(0)
    assert model.calls[-1] == "do_load_container"
    await model.abort()  # type: ignore[attr-defined]
    await asyncio.wait_for(machine.wait_for("idle"), WAIT_S)


async def test_under_and_over_scoops_loop_with_adjustments() -> None:
    model = RecordingModel(verdicts=["under", "over", "under", "ok"])
    machine = make(model)
    await run_job(model, machine, "idle")
    loop = [s for s in model.trace if s.startswith("execute_scoopLoop")]
    assert loop == ["execute_scoopLoop_scoop", "execute_scoopLoop_measure"] * 4
    # each adjustment runs as the before-action between a measurement and the next scoop
    sequence = [c for c in model.calls if c in {"do_scoop", "do_measure"} or c.endswith("_aggression")]
    assert sequence == [
        *("do_scoop", "do_measure", "raise_aggression"),  # under: lower pitch, else deeper
        *("do_scoop", "do_measure", "lower_aggression"),  # over: higher pitch, else shallower
        *("do_scoop", "do_measure", "raise_aggression"),
        *("do_scoop", "do_measure"),
    ]


async def test_depleted_retreats_alerts_and_holds() -> None:
    model = RecordingModel(verdicts=["under", "depleted"])
    machine = make(model)
    assert await run_job(model, machine, "held") == "held"
    assert model.trace[-3:] == ["retreat", "depleted", "held"]
    assert "execute_transfer" not in model.trace
    assert model.calls[-3:] == ["record_depleted", "do_retreat", "do_alert_depleted"]
    await model.clear()  # type: ignore[attr-defined]
    assert model.state == "idle"


async def test_operator_hold_from_idle_then_resume_returns_to_idle() -> None:
    model = RecordingModel()
    make(model)
    await model.power_on()  # type: ignore[attr-defined]
    await model.hold(reason="restock")  # type: ignore[attr-defined]
    assert model.state == "held" and model.stop_reason == "restock"
    assert await model.may_start() is False  # type: ignore[attr-defined]
    await model.resume()  # type: ignore[attr-defined]
    assert model.state == "idle"
    assert model.calls[-2:] == ["record_hold", "clear_fault"]


async def test_abort_cancels_long_dispense_step_and_reaches_aborted() -> None:
    model = RecordingModel(hang_in="do_dispense_step")
    machine = make(model)
    await run_job(model, machine, "execute_dispense_step")
    await asyncio.sleep(0)  # let the step activity start its (endless) work
    assert model.calls[-1] == "do_dispense_step"
    assert await model.abort() is True  # type: ignore[attr-defined]
    await asyncio.wait_for(machine.wait_for("idle"), WAIT_S)
    # the before-action records why, leaving the state cancels the step, and the step has
    # unwound before the retreat starts moving the arm
    assert model.calls[-4:] == [
        "record_abort",
        "cancelled:do_dispense_step",
        "do_retreat",
        "do_report_aborted",
    ]
    assert model.trace[-4:] == ["execute_dispense_step", "retreat", "aborted", "idle"]
    assert model.fault_error is None


async def test_exception_in_activity_faults_into_retreat_then_held() -> None:
    model = RecordingModel(fail_in="do_transfer")
    machine = make(model)
    assert await run_job(model, machine, "held") == "held"
    assert model.trace[-3:] == ["execute_transfer", "retreat", "held"]
    assert isinstance(model.fault_error, RuntimeError)
    assert "do_prepare_dispense" not in model.calls
    await model.clear()  # type: ignore[attr-defined]
    assert model.state == "idle" and model.fault_error is None


async def test_exception_in_guard_is_scheduled_as_fault() -> None:
    model = RecordingModel(verdicts=["explode"])
    machine = make(model)
    assert await run_job(model, machine, "held") == "held"
    assert isinstance(model.fault_error, ValueError)
    assert model.trace[-3:] == ["execute_scoopLoop_measure", "retreat", "held"]


async def test_fault_during_retreat_goes_straight_to_held() -> None:
    model = RecordingModel(fail_in="do_retreat")
    machine = make(model)
    await run_job(model, machine, "execute_graspTool")
    await model.abort()  # type: ignore[attr-defined]
    assert await asyncio.wait_for(machine.wait_for("held"), WAIT_S) == "held"
    assert model.trace[-2:] == ["retreat", "held"]
    assert isinstance(model.fault_error, RuntimeError)


async def test_watchdog_timeout_fires_fault() -> None:
    model = RecordingModel(hang_in="do_transfer")
    # 5 robot seconds at 1000x speed-up: the watchdog fires after 5 ms of wall time
    machine = make(model, watchdogs=WatchdogConfig(transfer_s=5.0), time_scale=1e-3)
    assert await run_job(model, machine, "held") == "held"
    assert isinstance(model.fault_error, WatchdogExpired)
    assert model.fault_error.state == "execute_transfer" and model.fault_error.limit_s == 5.0
    assert "cancelled:do_transfer" in model.calls
    assert model.trace[-3:] == ["execute_transfer", "retreat", "held"]


async def test_compound_watchdog_spans_nested_states() -> None:
    model = RecordingModel(verdicts=["under", "over"], hang_in="do_measure", hang_on_call=3)
    machine = make(model, watchdogs=WatchdogConfig(scoop_loop_s=10.0), time_scale=1e-3)
    assert await run_job(model, machine, "held") == "held"
    assert isinstance(model.fault_error, WatchdogExpired)
    assert model.fault_error.state == "execute_scoopLoop"  # not restarted by scoop <-> measure
    assert model.calls.count("do_measure") == 3 and "cancelled:do_measure" in model.calls
    assert model.trace[-3:] == ["execute_scoopLoop_measure", "retreat", "held"]


async def test_watchdog_timers_are_cancelled_when_states_are_left() -> None:
    model = RecordingModel()
    machine = make(model)
    await run_job(model, machine, "idle")
    await asyncio.sleep(0)
    timers = [
        task
        for name, spec in WEIGHING.walk()
        if spec.watchdog
        for task in machine.get_state(name).runner.values()
    ]
    assert len(timers) == 6  # every watched state of the job ran once; retreat never did
    assert all(t.done() for t in timers)  # AsyncTimeout swallows its own cancellation
    assert model.fault_error is None


async def test_done_event_matching_no_guard_faults() -> None:
    model = RecordingModel(verdicts=["none"])
    machine = make(model)
    assert await run_job(model, machine, "held") == "held"
    assert isinstance(model.fault_error, NoTransitionTaken)
    assert model.fault_error.event == "measured"


async def test_settle_guard_repeats_steps_until_finished() -> None:
    model = RecordingModel(steps_to_finish=3)
    machine = make(model)
    await run_job(model, machine, "idle")
    assert model.calls.count("do_dispense_step") == 3
    assert model.calls.count("do_settle") == 3


async def test_stale_activity_event_is_dropped() -> None:
    model = RecordingModel()
    machine = make(model)
    await model.power_on()  # type: ignore[attr-defined]
    with structlog.testing.capture_logs() as logs:
        await machine.fire(model, "stepped", origin="execute_dispense_step")  # no MachineError
    assert model.state == "idle" and model.fault_error is None
    assert [e["event"] for e in logs] == ["statechart.stale_event_dropped"]


async def test_invalid_trigger_raises_and_does_not_fault() -> None:
    model = RecordingModel()
    machine = make(model)
    with pytest.raises(MachineError):
        await model.start(job="too early")  # type: ignore[attr-defined]
    await asyncio.sleep(0)
    assert model.state == "off" and model.fault_error is None
    assert await model.may_power_on() is True  # type: ignore[attr-defined]
    assert await model.may_abort() is False  # type: ignore[attr-defined]
    assert machine.chart is WEIGHING


async def test_activity_ignoring_cancel_is_abandoned_after_grace() -> None:
    release = asyncio.Event()

    class Stubborn(RecordingModel):
        async def do_grasp_tool(self, event: EventData) -> None:
            self.calls.append("do_grasp_tool")
            while not release.is_set():
                try:
                    await release.wait()
                except asyncio.CancelledError:
                    self.calls.append("ignored cancel")

    model = Stubborn()
    machine = make(model, time_scale=1e-3, cancel_grace_s=2.0)
    await run_job(model, machine, "execute_graspTool")
    await asyncio.sleep(0)
    await model.abort()  # type: ignore[attr-defined]
    assert await asyncio.wait_for(machine.wait_for("idle"), WAIT_S) == "idle"
    assert "ignored cancel" in model.calls
    release.set()
    await asyncio.sleep(0)


async def test_callback_lists_run_sequentially() -> None:
    order: list[str] = []

    class Pair:
        async def first(self, event: EventData) -> None:
            order.append("first:start")
            await asyncio.sleep(0.001)
            order.append("first:end")

        async def second(self, event: EventData) -> None:
            order.append("second")

    chart = Statechart(
        name="pair",
        initial="a",
        states=(StateSpec("a"), StateSpec("b")),
        transitions=(TransitionSpec("go", "a", "b", before=("first", "second")),),
    )
    model = Pair()
    build_machine(model, chart=chart)
    await model.go()  # type: ignore[attr-defined]
    assert order == ["first:start", "first:end", "second"]


async def test_graph_machine_runs_the_same_chart() -> None:
    model = RecordingModel()
    machine = make(model, graph=True)
    await run_job(model, machine, "idle")
    assert model.trace[-1] == "idle"
    assert "execute_scoopLoop_measure" in model.get_graph().source  # type: ignore[attr-defined]


def test_contract_names_are_all_implemented_by_the_reference_model() -> None:
    missing = [n for n in WEIGHING.callback_names() if not callable(getattr(RecordingModel, n, None))]
    assert missing == []


@pytest.mark.parametrize(
    ("states", "transitions", "message"),
    [
        ((StateSpec("load_container"),), (), "camelCase"),
        ((StateSpec("a", children=(StateSpec("a"),)),), (), "unique"),
        ((StateSpec("a"),), (TransitionSpec("go", "a", "nowhere"),), "unknown state"),
        ((StateSpec("a"),), (TransitionSpec("go", "a", "a", conditions=("is_a",)),), "clash"),
        ((StateSpec("a", done="x"),), (), "needs an activity"),
    ],
)
def test_validate_rejects_malformed_charts(
    states: tuple[StateSpec, ...], transitions: tuple[TransitionSpec, ...], message: str
) -> None:
    with pytest.raises(ValueError, match=message):
        validate(Statechart(name="bad", initial=states[0].name, states=states, transitions=transitions))


def test_time_scale_must_be_positive() -> None:
    with pytest.raises(ValueError, match="time_scale"):
        build_machine(RecordingModel(), time_scale=0)


def test_watchdog_fields_exist_in_config() -> None:
    fields = set(WatchdogConfig.model_fields)
    used = {spec.watchdog for _, spec in WEIGHING.walk() if spec.watchdog}
    assert used == fields
