"""The statechart declaration, pinned as behaviour (issue 22): how full names are formed, which leaf a
target enters, which edges explain a recorded step, and every malformed declaration `validate`
refuses, each with its own message."""

from __future__ import annotations

import pytest

from powderbot.statecharts.weighing import WEIGHING, Statechart, StateSpec, TransitionSpec, validate


def _chart(
    states: tuple[StateSpec, ...], transitions: tuple[TransitionSpec, ...] = (), **kwargs: object
) -> Statechart:
    return Statechart(name="tiny", initial=states[0].name, states=states, transitions=transitions, **kwargs)  # type: ignore[arg-type]


TINY = _chart(
    (
        StateSpec("idle"),
        StateSpec(
            "run",
            initial="second",
            on_enter=("enter_run",),
            on_exit=("leave_run",),
            children=(
                StateSpec("first", activity="do_first", done="firstDone"),
                StateSpec("second", children=(StateSpec("deep", activity="do_deep", done="deepDone"),)),
            ),
        ),
    ),
    (
        TransitionSpec("go", "idle", "run", conditions=("may_go_now",), before=("prepare",)),
        TransitionSpec("deepDone", "run_second_deep", "run_first", unless=("is_blocked",), after=("note",)),
        TransitionSpec("stop", "run", "idle"),
    ),
    after_state_change=("log_change",),
)


def test_full_names_join_parents_and_children_with_an_underscore_parents_first() -> None:
    assert TINY.state_names() == ["idle", "run", "run_first", "run_second", "run_second_deep"]
    assert TINY.state("run_second_deep").activity == "do_deep"


def test_an_unknown_state_is_a_key_error_naming_it_and_the_chart() -> None:
    with pytest.raises(KeyError, match="'nowhere'.*'tiny'"):
        TINY.state("nowhere")


def test_a_target_enters_its_initial_children_down_to_a_leaf() -> None:
    assert TINY.leaf("run") == "run_second_deep"  # `initial` wins over the first child
    assert TINY.leaf("run_first") == "run_first"
    assert TINY.leaf("idle") == "idle"
    assert WEIGHING.leaf("execute") == "execute_loadContainer"
    assert WEIGHING.leaf("execute_dispense") == "execute_dispense_prepare"


def test_the_names_the_model_must_provide_include_every_kind_of_callback() -> None:
    assert TINY.events() == ["go", "deepDone", "stop", "firstDone"]
    assert TINY.guards() == ["may_go_now", "is_blocked"]
    assert TINY.actions() == ["prepare", "note", "enter_run", "leave_run", "log_change"]
    assert TINY.activities() == ["do_first", "do_deep"]
    assert set(TINY.callback_names()) == {*TINY.guards(), *TINY.actions(), *TINY.activities()}


def test_the_edges_between_two_leaves_are_those_whose_source_and_target_contain_them() -> None:
    assert [t.trigger for t in TINY.edges_between("idle", "run_second_deep")] == ["go"]
    assert [t.trigger for t in TINY.edges_between("run_second_deep", "idle")] == ["stop"]  # from a nested leaf
    assert [t.trigger for t in TINY.edges_between("run_second_deep", "run_first")] == ["deepDone"]
    # into a compound target: any leaf inside it (its initial leaf may already have moved on)
    assert [t.trigger for t in TINY.edges_between("idle", "run_first")] == ["go"]
    assert TINY.edges_between("idle", "idle") == []
    assert TINY.edges_between("run_first", "run_second_deep") == []  # no edge leaves run_first
    # a state name that merely starts like another is not inside it
    prefix = _chart((StateSpec("run"), StateSpec("runner")), (TransitionSpec("x", "run", "runner"),))
    assert prefix.edges_between("runner", "run") == []
    assert [t.trigger for t in prefix.edges_between("run", "runner")] == ["x"]


def test_the_weighing_chart_explains_a_fault_mid_dispense_as_the_fault_edge() -> None:
    edges = WEIGHING.edges_between("execute_dispense_step", "retreat")
    assert [(t.trigger, t.source) for t in edges] == [("abort", "execute"), ("fault", "execute")]


@pytest.mark.parametrize(
    ("chart", "message"),
    [
        (_chart((StateSpec("Bad"),)), "state name 'Bad' must be camelCase"),
        (_chart((StateSpec("a_b"),)), "state name 'a_b' must be camelCase"),
        (_chart((StateSpec("a"), StateSpec("p", children=(StateSpec("a"),)))), r"unique across the chart: \['a'\]"),
        (
            Statechart(name="tiny", initial="nowhere", states=(StateSpec("a"),), transitions=()),
            "initial state 'nowhere' is not declared",
        ),
        (_chart((StateSpec("p", initial="z", children=(StateSpec("c"),)),)), "p: initial 'z' is not a child"),
        (_chart((StateSpec("a", done="ended"),)), "a: a done event needs an activity"),
        (
            _chart((StateSpec("p", activity="do_p", children=(StateSpec("c"),)),)),
            "p: compound states take no activity",
        ),
        (_chart((StateSpec("a"),), (TransitionSpec("go", "a", "b"),)), "transition go: unknown state 'b'"),
        (_chart((StateSpec("a"),), (TransitionSpec("go", "zz", "a"),)), "transition go: unknown state 'zz'"),
        (
            _chart((StateSpec("a"),), (TransitionSpec("go", "a", "a", conditions=("is_a",)),)),
            r"clash with attributes transitions adds to the model: \['is_a'\]",
        ),
        (
            _chart((StateSpec("a"),), (TransitionSpec("go", "a", "a", before=("may_go",)),)),
            r"clash .*\['may_go'\]",
        ),
        (_chart((StateSpec("a"),), (TransitionSpec("go", "a", "a", after=("trigger",)),)), r"clash .*\['trigger'\]"),
        (_chart((StateSpec("a"),), (TransitionSpec("go", "a", "a", unless=("go",)),)), r"clash .*\['go'\]"),
        (_chart((StateSpec("a"),), (TransitionSpec("go", "a", "a", before=("state",)),)), r"clash .*\['state'\]"),
        (
            _chart((StateSpec("a"),), (TransitionSpec("go", "a", "a", before=("get_graph",)),)),
            r"clash .*\['get_graph'\]",
        ),
    ],
)
def test_validate_names_each_malformed_declaration(chart: Statechart, message: str) -> None:
    with pytest.raises(ValueError, match=f"statechart 'tiny': .*{message}"):
        validate(chart)


def test_validate_reports_every_problem_at_once_and_passes_a_good_chart() -> None:
    chart = _chart((StateSpec("Bad", done="x"), StateSpec("b")), (TransitionSpec("go", "b", "c"),))
    with pytest.raises(ValueError) as info:
        validate(chart)
    assert str(info.value) == (
        "statechart 'tiny': state name 'Bad' must be camelCase letters/digits (no '_'); "
        "Bad: a done event needs an activity; transition go: unknown state 'c'"
    )
    validate(TINY)
    validate(WEIGHING)
