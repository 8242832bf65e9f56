"""The statechart factory, pinned as behaviour on a tiny chart (issue 22): enter/exit callbacks, the
fault path's error and origin, the watchdog's and the stuck done event's messages, the cancel reason
an activity sees, the queue, the background tasks and waiters it cleans up, and the diagram."""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable
from typing import Any

import pytest
from transitions.core import EventData

from powderbot.statecharts.factory import (
    NoTransitionTaken,
    PowderbotGraphMachine,
    PowderbotMachine,
    WatchdogExpired,
    build_machine,
)
from powderbot.statecharts.weighing import Statechart, StateSpec, TransitionSpec

WAIT_S = 2.0

TINY = Statechart(
    name="tiny chart",
    initial="idle",
    states=(
        StateSpec("idle", on_enter=("entered_idle",), on_exit=("left_idle",)),
        StateSpec("work", activity="do_work", done="worked", watchdog="work_s"),
        StateSpec("held"),
    ),
    transitions=(
        TransitionSpec("start", "idle", "work", before=("chain_ping",)),
        TransitionSpec("ping", "work", "work"),
        TransitionSpec("worked", "work", "idle", conditions=("is_good",)),
        TransitionSpec("abort", "work", "idle"),
        TransitionSpec("fault", "work", "held", before=("record_fault",)),
        TransitionSpec("fault", "idle", "held", before=("record_fault",)),
    ),
)


class Model:
    # Bound by the state machine at run time: its trigger and one method per event.
    trigger: Callable[..., Awaitable[bool]]
    start: Callable[[], Awaitable[bool]]
    abort: Callable[[], Awaitable[bool]]

    def __init__(self, *, good: bool = True, fail: bool = False, hang: bool = False) -> None:
        self.good, self.fail, self.hang = good, fail, hang
        self.calls: list[str] = []
        self.fault_kwargs: dict[str, Any] = {}
        self.cancel_reason: str | None = None
        self.chain = False
        self.fault_breaks = False
        self.state = "idle"  # set by transitions

    def entered_idle(self, event: EventData) -> None:
        self.calls.append("enter idle")

    def left_idle(self, event: EventData) -> None:
        self.calls.append("exit idle")

    async def chain_ping(self, event: EventData) -> None:
        if self.chain:  # fired inside a callback: queued behind this transition, not nested in it
            self.calls.append("before start")
            await self.trigger("ping")
            self.calls.append("after ping fired")

    def is_good(self, event: EventData) -> bool:
        return self.good

    async def do_work(self, event: EventData) -> None:
        self.calls.append("work")
        if self.fail:
            raise RuntimeError("the work broke")
        if self.hang:
            try:
                await asyncio.Event().wait()
            except asyncio.CancelledError as cancel:
                self.cancel_reason = str(cancel.args[0]) if cancel.args else None
                raise

    def record_fault(self, event: EventData) -> None:
        self.fault_kwargs = dict(event.kwargs)
        self.calls.append("record_fault")
        if self.fault_breaks:
            raise RuntimeError("the fault path broke")


async def _until(cond: Any, what: str) -> None:
    """Poll `cond` (wall time): the machine's background tasks run between the polls."""
    for _ in range(int(WAIT_S / 0.001)):
        if cond():
            return
        await asyncio.sleep(0.001)
    raise AssertionError(f"timed out waiting for {what}")


def _machine(model: Model, **kwargs: Any) -> Any:
    return build_machine(model, {"work_s": 10.0}, chart=TINY, **kwargs)


async def test_enter_and_exit_callbacks_of_a_state_run() -> None:
    model = Model()
    machine = _machine(model)
    await model.start()
    async with asyncio.timeout(WAIT_S):
        await machine.wait_for("idle")
    assert model.calls == ["exit idle", "work", "enter idle"]
    assert not hasattr(model, "to_idle") and not hasattr(model, "to_work")


async def test_an_activity_that_raises_faults_with_its_error_and_its_state_as_origin() -> None:
    model = Model(fail=True)
    machine = _machine(model)
    await model.start()
    async with asyncio.timeout(WAIT_S):
        await machine.wait_for("held")
    assert str(model.fault_kwargs["error"]) == "the work broke"
    assert model.fault_kwargs["origin"] == "work"


async def test_a_done_event_no_guard_allows_faults_naming_the_state_and_event() -> None:
    model = Model(good=False)
    machine = _machine(model)
    await model.start()
    async with asyncio.timeout(WAIT_S):
        await machine.wait_for("held")
    error = model.fault_kwargs["error"]
    assert isinstance(error, NoTransitionTaken) and (error.state, error.event) == ("work", "worked")
    assert str(error) == "'worked' in work: every guard was false, no transition taken"
    assert model.fault_kwargs["origin"] == "work"


async def test_the_watchdog_faults_with_the_state_its_limit_and_the_origin() -> None:
    model = Model(hang=True)
    machine = build_machine(model, {"work_s": 0.02}, chart=TINY)
    await model.start()
    async with asyncio.timeout(WAIT_S):
        await machine.wait_for("held")
    error = model.fault_kwargs["error"]
    assert isinstance(error, WatchdogExpired) and (error.state, error.limit_s) == ("work", 0.02)
    assert str(error) == "watchdog: work took longer than 0.02 s (robot time)"
    assert model.fault_kwargs["origin"] == "work"
    assert model.cancel_reason == "left work on fault"


async def test_leaving_a_state_cancels_its_activity_with_the_reason() -> None:
    model = Model(hang=True)
    machine = _machine(model)
    await model.start()
    await _until(lambda: "work" in model.calls, "the activity to run")
    await model.abort()
    async with asyncio.timeout(WAIT_S):
        await machine.wait_for("idle")
    await _until(lambda: not machine._background, "the cancelled activity's task to be let go")
    assert model.cancel_reason == "left work on abort"


async def test_a_fault_path_that_fails_is_not_faulted_again() -> None:
    model = Model(fail=True)
    model.fault_breaks = True
    _machine(model)
    await model.start()
    await _until(lambda: "record_fault" in model.calls, "the fault path")
    for _ in range(20):  # a re-fault would loop: give it the loop turns to show itself
        await asyncio.sleep(0)
    assert model.calls.count("record_fault") == 1


def test_a_watchdog_key_missing_from_the_limits_is_named_with_its_state() -> None:
    with pytest.raises(KeyError, match="no watchdog limit 'work_s' for state work"):
        build_machine(Model(), {"other_s": 1.0}, chart=TINY)


async def test_an_event_fired_inside_a_callback_runs_after_the_transition_not_inside_it() -> None:
    model = Model(hang=True)
    model.chain = True
    machine = _machine(model)
    await model.start()
    await _until(lambda: "work" in model.calls, "the activity to run")
    # queued: `ping` (work → work) waited for `start` to finish, so the activity ran, was left, re-ran
    assert model.calls[:3] == ["before start", "after ping fired", "exit idle"]
    await model.abort()
    async with asyncio.timeout(WAIT_S):
        await machine.wait_for("idle")


async def test_background_tasks_and_waiters_are_let_go_when_they_end() -> None:
    model = Model()
    machine = _machine(model)
    await model.start()
    async with asyncio.timeout(WAIT_S):
        assert await machine.wait_for("idle") == "idle"
    await _until(lambda: not machine._background, "the background tasks to end")
    assert machine._waiters == [] and machine._background == set()


def test_the_default_machine_draws_nothing_and_the_graph_machine_draws_the_chart() -> None:
    plain = _machine(Model())
    assert type(plain) is PowderbotMachine
    model = Model()
    graph = _machine(model, graph=True)
    assert type(graph) is PowderbotGraphMachine
    source = model.get_graph().source  # type: ignore[attr-defined]  # graphviz's Digraph
    assert "tiny chart" in source  # the chart's name is the diagram's title
    assert "[is_good]" in source  # the guards are shown on the edges


def test_the_default_time_scale_and_grace_are_robot_seconds() -> None:
    machine = build_machine(Model(), chart=TINY)
    assert machine.cancel_grace_wall_s == 5.0
    assert build_machine(Model(), chart=TINY, time_scale=0.5).cancel_grace_wall_s == 2.5
