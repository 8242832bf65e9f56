"""The chart's callbacks and events as types: `WeighingModel` has exactly the callbacks the chart
names, `WeighingEvent` exactly its triggers, and the controller implements the model."""

from __future__ import annotations

import dataclasses
import inspect

from powderbot.controller.controller import WeighingController
from powderbot.statecharts.model import WeighingEvent, WeighingModel
from powderbot.statecharts.weighing import WEIGHING, Statechart


def protocol_members(protocol: type) -> set[str]:
    return {name for name, value in vars(protocol).items() if callable(value) and not name.startswith("_")}


def drift(chart: Statechart) -> tuple[set[str], set[str]]:
    """Callback names the chart has and the protocol lacks, and the other way round."""
    declared, named = protocol_members(WeighingModel), set(chart.callback_names())
    return named - declared, declared - named


def test_the_model_protocol_is_exactly_the_charts_callbacks() -> None:
    assert drift(WEIGHING) == (set(), set())


def test_guards_are_plain_and_actions_and_activities_are_coroutines() -> None:
    for name in WEIGHING.guards():
        assert not inspect.iscoroutinefunction(getattr(WeighingModel, name)), name
    for name in WEIGHING.actions() + WEIGHING.activities():
        assert inspect.iscoroutinefunction(getattr(WeighingModel, name)), name


def test_a_renamed_guard_is_caught() -> None:
    def rename(guards: tuple[str, ...]) -> tuple[str, ...]:
        return tuple("is_underscooped" if g == "is_under_scoop" else g for g in guards)

    transitions = tuple(dataclasses.replace(t, conditions=rename(t.conditions)) for t in WEIGHING.transitions)
    renamed = dataclasses.replace(WEIGHING, transitions=transitions)
    assert drift(renamed) == ({"is_underscooped"}, {"is_under_scoop"})


def test_the_event_enum_is_exactly_the_charts_triggers() -> None:
    assert [e.value for e in WeighingEvent] == WEIGHING.events()


def test_the_controller_has_each_callback_as_the_model_declares_it() -> None:
    for name in protocol_members(WeighingModel):
        declared, implemented = getattr(WeighingModel, name), getattr(WeighingController, name)
        assert inspect.iscoroutinefunction(implemented) == inspect.iscoroutinefunction(declared), name
        assert list(inspect.signature(implemented).parameters) == ["self", "event"], name
