"""The weighing statechart, declared once as plain data.

This declaration is the single source of truth: `factory.build_machine` turns it into a running
`transitions` machine and `diagram` draws it, so the picture cannot drift from the behaviour.

Vocabulary (see docs/statechart.md for the model's side of the contract):

* A state's **activity** is a coroutine method of the model that does the state's work while the
  machine sits in that state (UML "do-activity"). The factory runs it as its own task after the
  state's `on_enter` callbacks and cancels it when the state is left (abort, fault, watchdog).
* When the activity returns, the factory fires the state's **done** event. Decisions are never made
  inside an activity: guards on the done event's transitions pick the next state, so every branch
  is visible in the diagram.
* A **watchdog** names a `WatchdogConfig` field: the longest robot time the state (and everything
  nested in it) may take before `fault` fires.

State names are camelCase without underscores, unique across the chart: transitions joins nested
names with `_` (`execute_scoopLoop_measure`), and unique local names keep logs and diagrams readable.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from dataclasses import dataclass

SEP = "_"  # transitions' nested-state separator; state names themselves never contain it
_NAME = re.compile(r"^[a-z][A-Za-z0-9]*$")


@dataclass(frozen=True)
class StateSpec:
    """One state; `children` make it compound, entered through `initial` (default: first child)."""

    name: str
    children: tuple[StateSpec, ...] = ()
    initial: str | None = None
    on_enter: tuple[str, ...] = ()
    on_exit: tuple[str, ...] = ()
    activity: str | None = None
    done: str | None = None
    watchdog: str | None = None
    doc: str = ""

    @property
    def initial_child(self) -> str | None:
        if not self.children:
            return None
        return self.initial or self.children[0].name


@dataclass(frozen=True)
class TransitionSpec:
    """One edge: `trigger` takes `source` (or any state nested in it) to `dest` when guards allow.

    Transitions of one trigger and source are tried in declaration order; the first whose
    `conditions` are all true and `unless` all false is taken.
    """

    trigger: str
    source: str
    dest: str
    conditions: tuple[str, ...] = ()
    unless: tuple[str, ...] = ()
    before: tuple[str, ...] = ()
    after: tuple[str, ...] = ()


@dataclass(frozen=True)
class Statechart:
    """States, transitions and machine-wide callbacks (all model method names)."""

    name: str
    initial: str
    states: tuple[StateSpec, ...]
    transitions: tuple[TransitionSpec, ...]
    after_state_change: tuple[str, ...] = ()
    fault_event: str = "fault"

    def walk(self) -> Iterator[tuple[str, StateSpec]]:
        """Every state with its full (separator-joined) name, parents before children."""

        def visit(prefix: str, states: tuple[StateSpec, ...]) -> Iterator[tuple[str, StateSpec]]:
            for state in states:
                full = f"{prefix}{SEP}{state.name}" if prefix else state.name
                yield full, state
                yield from visit(full, state.children)

        return visit("", self.states)

    def state(self, full_name: str) -> StateSpec:
        for name, spec in self.walk():
            if name == full_name:
                return spec
        raise KeyError(f"no state {full_name!r} in statechart {self.name!r}")

    def state_names(self) -> list[str]:
        return [name for name, _ in self.walk()]

    def leaf(self, full_name: str) -> str:
        """The state actually entered when `full_name` is the target (follows initial children)."""
        spec = self.state(full_name)
        while spec.initial_child is not None:
            full_name = f"{full_name}{SEP}{spec.initial_child}"
            spec = self.state(full_name)
        return full_name

    def events(self) -> list[str]:
        """Every trigger the machine knows, in first-use order (done events included)."""
        names = [t.trigger for t in self.transitions] + [s.done for _, s in self.walk() if s.done]
        return list(dict.fromkeys(names))

    def guards(self) -> list[str]:
        names = [g for t in self.transitions for g in (*t.conditions, *t.unless)]
        return list(dict.fromkeys(names))

    def actions(self) -> list[str]:
        """Transition actions, state enter/exit callbacks and machine-wide callbacks."""
        names = [a for t in self.transitions for a in (*t.before, *t.after)]
        names += [c for _, s in self.walk() for c in (*s.on_enter, *s.on_exit)]
        names += list(self.after_state_change)
        return list(dict.fromkeys(names))

    def activities(self) -> list[str]:
        return [s.activity for _, s in self.walk() if s.activity]

    def callback_names(self) -> list[str]:
        """Every model attribute the machine resolves by name."""
        return list(dict.fromkeys(self.guards() + self.actions() + self.activities()))

    def edges_between(self, before: str, after: str) -> list[TransitionSpec]:
        """Declared transitions that could have taken the machine from leaf `before` to leaf `after`."""
        return [
            t
            for t in self.transitions
            if _within(before, t.source) and (self.leaf(t.dest) == after or _within(after, t.dest))
        ]


def _within(state: str, ancestor: str) -> bool:
    return state == ancestor or state.startswith(ancestor + SEP)


def validate(chart: Statechart) -> None:
    """Raise ValueError on a malformed declaration, before any machine or diagram is built."""
    problems: list[str] = []
    local = [spec.name for _, spec in chart.walk()]
    for name in local:
        if not _NAME.match(name):
            problems.append(f"state name {name!r} must be camelCase letters/digits (no {SEP!r})")
    duplicates = sorted({n for n in local if local.count(n) > 1})
    if duplicates:
        problems.append(f"state names must be unique across the chart: {duplicates}")
    known = set(chart.state_names())
    if chart.initial not in known:
        problems.append(f"initial state {chart.initial!r} is not declared")
    for full, spec in chart.walk():
        if spec.initial and spec.initial not in {c.name for c in spec.children}:
            problems.append(f"{full}: initial {spec.initial!r} is not a child")
        if spec.done and not spec.activity:
            problems.append(f"{full}: a done event needs an activity")
        if spec.activity and spec.children:
            problems.append(f"{full}: compound states take no activity (put it on a child)")
    for t in chart.transitions:
        for end in (t.source, t.dest):
            if end not in known:
                problems.append(f"transition {t.trigger}: unknown state {end!r}")
    reserved = {f"is_{n}" for n in known} | {f"may_{e}" for e in chart.events()} | set(chart.events())
    reserved |= {"trigger", "state", "get_graph"}
    clashes = sorted(set(chart.callback_names()) & reserved)
    if clashes:
        problems.append(f"callback names clash with attributes transitions adds to the model: {clashes}")
    if problems:
        raise ValueError(f"statechart {chart.name!r}: " + "; ".join(problems))


_s = StateSpec
_t = TransitionSpec


_EXEC = "execute"
_LOOP = f"{_EXEC}{SEP}scoopLoop"
_DISP = f"{_EXEC}{SEP}dispense"
_NOT_EXECUTING = ("off", "idle", "complete", "aborted", "depleted", "held")

WEIGHING = Statechart(
    name="powderbot weighing",
    initial="off",
    states=(
        _s("off", doc="Initial and inert: the initial state is set, not entered."),
        _s("idle", doc="Devices connected, waiting for a job."),
        _s(
            _EXEC,
            doc="One weighing job (Algorithm 2). abort and fault leave from any nested state.",
            children=(
                _s("loadContainer", activity="do_load_container", done="loaded", watchdog="load_container_s"),
                _s("graspTool", activity="do_grasp_tool", done="grasped", watchdog="grasp_tool_s"),
                _s(
                    "scoopLoop",
                    watchdog="scoop_loop_s",
                    doc="Algorithm 2 lines 1-23: scoop, measure the fill, adjust pitch/depth.",
                    children=(
                        _s("scoop", activity="do_scoop", done="scooped"),
                        _s("measure", activity="do_measure", done="measured"),
                    ),
                ),
                _s("transfer", activity="do_transfer", done="transferred", watchdog="transfer_s"),
                _s(
                    "dispense",
                    watchdog="dispense_s",
                    doc="Algorithm 2 lines 24-34: steps until |error| < E_threshold or episode end.",
                    children=(
                        _s("prepare", activity="do_prepare_dispense", done="prepared"),
                        _s("step", activity="do_dispense_step", done="stepped"),
                        _s("settle", activity="do_settle", done="settled"),
                    ),
                ),
                _s(
                    "nextVial",
                    activity="do_next_vial",
                    done="vialReady",
                    watchdog="transfer_s",
                    doc="Batch: record this vial's result and take up the next vial's target.",
                ),
                _s("unload", activity="do_unload", done="unloaded", watchdog="unload_s"),
            ),
        ),
        _s("complete", activity="do_report_complete", done="finish", doc="Job done; result recorded."),
        _s(
            "retreat",
            activity="do_retreat",
            done="retreated",
            watchdog="retreat_s",
            doc="Safe retreat: stop, lift, move home; then route by why we stopped.",
        ),
        _s("aborted", activity="do_report_aborted", done="reset", doc="Operator abort recorded."),
        _s("depleted", activity="do_alert_depleted", done="alerted", doc="Source container needs refill."),
        _s("held", doc="Needs the operator: clear (or resume) returns to idle."),
    ),
    transitions=(
        _t("power_on", "off", "idle", before=("connect_devices",)),
        _t("start", "idle", _EXEC, before=("begin_job",)),
        _t("loaded", f"{_EXEC}{SEP}loadContainer", f"{_EXEC}{SEP}graspTool"),
        _t("grasped", f"{_EXEC}{SEP}graspTool", _LOOP),
        _t("scooped", f"{_LOOP}{SEP}scoop", f"{_LOOP}{SEP}measure"),
        _t("measured", f"{_LOOP}{SEP}measure", f"{_EXEC}{SEP}transfer", conditions=("is_scoop_accepted",)),
        _t(
            "measured",
            f"{_LOOP}{SEP}measure",
            "retreat",
            conditions=("is_source_depleted",),
            before=("record_depleted",),
        ),
        _t(
            "measured",
            f"{_LOOP}{SEP}measure",
            f"{_LOOP}{SEP}scoop",
            conditions=("is_under_scoop",),
            before=("raise_aggression",),
        ),
        _t(
            "measured",
            f"{_LOOP}{SEP}measure",
            f"{_LOOP}{SEP}scoop",
            conditions=("is_over_scoop",),
            before=("lower_aggression",),
        ),
        _t("transferred", f"{_EXEC}{SEP}transfer", _DISP),
        _t("prepared", f"{_DISP}{SEP}prepare", f"{_DISP}{SEP}step"),
        _t("stepped", f"{_DISP}{SEP}step", f"{_DISP}{SEP}settle"),
        _t(
            "settled",
            f"{_DISP}{SEP}settle",
            _LOOP,
            conditions=("is_dispense_finished", "is_spatula_short"),
            before=("record_topup",),
        ),
        _t(
            "settled",
            f"{_DISP}{SEP}settle",
            f"{_EXEC}{SEP}nextVial",
            conditions=("is_dispense_finished", "has_next_vial"),
        ),
        _t("settled", f"{_DISP}{SEP}settle", f"{_EXEC}{SEP}unload", conditions=("is_dispense_finished",)),
        _t("settled", f"{_DISP}{SEP}settle", f"{_DISP}{SEP}step", unless=("is_dispense_finished",)),
        _t("vialReady", f"{_EXEC}{SEP}nextVial", _LOOP, conditions=("needs_rescoop",)),
        _t("vialReady", f"{_EXEC}{SEP}nextVial", f"{_EXEC}{SEP}transfer"),
        _t("unloaded", f"{_EXEC}{SEP}unload", "complete"),
        _t("finish", "complete", "idle"),
        _t("abort", _EXEC, "retreat", before=("record_abort",)),
        _t("fault", _EXEC, "retreat", before=("record_fault",)),
        _t("retreated", "retreat", "aborted", conditions=("was_aborted",)),
        _t("retreated", "retreat", "depleted", conditions=("was_depleted",)),
        _t("retreated", "retreat", "held"),  # after a fault, and the safe default
        _t("fault", "retreat", "held", before=("record_fault",)),
        _t("alerted", "depleted", "held"),
        _t("reset", "aborted", "idle"),
        _t("clear", "held", "idle", before=("clear_fault",)),
        _t("hold", "idle", "held", before=("record_hold",)),  # operator: take no jobs until resume
        _t("resume", "held", "idle", before=("clear_fault",)),  # the operator's name for clear
        *(_t("fault", s, "held", before=("record_fault",)) for s in _NOT_EXECUTING),
    ),
    after_state_change=("record_transition",),
)

validate(WEIGHING)
