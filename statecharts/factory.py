"""Build a running `transitions` machine from the declaration in `weighing.py`.

The model contract (every name, what it means, which event follows) is in docs/statechart.md.
In short:

* Every callback takes one argument, the `EventData` (`send_event=True`); trigger keyword
  arguments arrive in `event.kwargs` (`start(job=...)`, `fault(error=...)`).
* A state's **activity** (`do_*`) is an `async` model method run as its own task while the machine is
  in that state. Returning normally fires the state's done event; raising fires `fault` with the
  exception; leaving the state (abort, fault, watchdog) cancels it, and the transition waits up to
  `cancel_grace_s` for it to unwind. An activity never fires events itself.
* Triggers return once the transition is done and the next activity has started (they do not wait
  for the job): `await machine.wait_for("idle", "held")` waits for an outcome.

Why activities instead of long `on_enter` callbacks: in a queued machine an event fired while a
callback runs is queued behind it, so `abort` or a watchdog `fault` would wait for the very work
they must interrupt, and the work's own "next" event would arrive stale after the abort. Activities
keep the queue empty while work runs; events an activity fired are dropped if the machine has left
the activity's state by the time they are processed.
"""

from __future__ import annotations

import asyncio
import contextvars
from collections.abc import Awaitable, Callable, Coroutine, Iterable, Mapping
from functools import partial
from typing import Any

import structlog
from transitions import MachineError
from transitions.extensions.asyncio import AsyncEventData as EventData
from transitions.extensions.asyncio import AsyncMachine, AsyncState, AsyncTimeout, HierarchicalAsyncMachine
from transitions.extensions.factory import HierarchicalAsyncGraphMachine
from transitions.extensions.states import add_state_features

from powderbot.statecharts.weighing import SEP, WEIGHING, Statechart, StateSpec, TransitionSpec, validate

log = structlog.get_logger(__name__)

ORIGIN = "origin"  # trigger kwarg: the state whose activity or watchdog fired the event


class WatchdogExpired(Exception):
    """A state outlived its watchdog limit (robot seconds); carried as `fault(error=...)`."""

    def __init__(self, state: str, limit_s: float) -> None:
        super().__init__(f"watchdog: {state} took longer than {limit_s:g} s (robot time)")
        self.state = state
        self.limit_s = limit_s


class NoTransitionTaken(Exception):
    """A done event matched no guard, so the machine would sit in the state forever."""

    def __init__(self, state: str, event: str) -> None:
        super().__init__(f"{event!r} in {state}: every guard was false, no transition taken")
        self.state = state
        self.event = event


def _fresh_context() -> contextvars.Context:
    # Tasks inherit transitions' "current transition" context var; a task that starts clean is
    # treated as a new, cancellable caller instead of a nested callback of a finished transition.
    ctx = contextvars.copy_context()
    ctx.run(AsyncMachine.current_context.set, None)
    return ctx


class Activity(AsyncState):
    """State feature: run the model's `activity` coroutine while in the state, fire `done` after."""

    def __init__(self, *args: Any, activity: str | None = None, done: str | None = None, **kwargs: Any):
        self.activity = activity
        self.done = done
        self._runs: dict[int, asyncio.Task[None]] = {}
        super().__init__(*args, **kwargs)

    async def enter(self, event_data: Any) -> None:  # type: ignore[override]
        await super().enter(event_data)
        if self.activity:
            machine: PowderbotMachine = event_data.machine
            run = self._run(event_data, self.name)  # name is the full nested name while entering
            self._runs[id(event_data.model)] = machine.spawn(run)

    async def exit(self, event_data: Any) -> None:  # type: ignore[override]
        task = self._runs.pop(id(event_data.model), None)
        if task is not None and task is not asyncio.current_task() and not task.done():
            task.cancel(f"left {self.name} on {event_data.event.name if event_data.event else '?'}")
            grace = event_data.machine.cancel_grace_wall_s
            _, pending = await asyncio.wait({task}, timeout=grace)
            if pending:
                log.warning("statechart.activity_not_cancelled", state=self.name, grace_wall_s=grace)
        await super().exit(event_data)

    async def _run(self, event_data: Any, state: str) -> None:
        machine: PowderbotMachine = event_data.machine
        model = event_data.model
        try:
            await machine.callback(str(self.activity), event_data)
        except asyncio.CancelledError:
            raise
        except Exception as err:  # the activity failed: that is what the fault path is for
            await machine.fire(model, machine.chart.fault_event, error=err, **{ORIGIN: state})
            return
        if not self.done:
            return
        await machine.fire(model, self.done, **{ORIGIN: state})


class _Behaviour:
    """What both machine classes add to transitions: sequential callbacks, stale-event drops, waits."""

    model_attribute: str

    def __init__(
        self,
        model: object,
        *,
        chart: Statechart,
        watchdogs: Mapping[str, float] | None,
        time_scale: float,
        cancel_grace_s: float,
        **extra: Any,
    ) -> None:
        self.chart = chart
        self.cancel_grace_wall_s = cancel_grace_s * time_scale
        self._background: set[asyncio.Task[Any]] = set()
        self._waiters: list[tuple[frozenset[str], asyncio.Future[str]]] = []
        super().__init__(  # type: ignore[call-arg]
            model=model,
            states=[self._state_config(s.name, s, watchdogs, time_scale) for s in chart.states],
            transitions=[_transition_config(t) for t in chart.transitions],
            initial=chart.initial,
            queued=True,
            send_event=True,
            auto_transitions=False,
            on_exception=self._handle_exception,
            after_state_change=[*chart.after_state_change, self._notify],
            **extra,
        )

    def _state_config(
        self, full: str, spec: StateSpec, watchdogs: Mapping[str, float] | None, time_scale: float
    ) -> dict[str, Any]:
        config: dict[str, Any] = {"name": spec.name}
        if spec.on_enter:
            config["on_enter"] = list(spec.on_enter)
        if spec.on_exit:
            config["on_exit"] = list(spec.on_exit)
        if spec.activity:
            config["activity"] = spec.activity
            config["done"] = spec.done
        if spec.watchdog and watchdogs is not None:
            if spec.watchdog not in watchdogs:
                raise KeyError(f"no watchdog limit '{spec.watchdog}' for state {full}")
            limit_s = float(watchdogs[spec.watchdog])
            config["timeout"] = limit_s * time_scale
            config["on_timeout"] = partial(self._watchdog_expired, full, limit_s)
        if spec.children:
            config["children"] = [
                self._state_config(f"{full}{SEP}{c.name}", c, watchdogs, time_scale) for c in spec.children
            ]
            config["initial"] = spec.initial_child
        return config

    @staticmethod
    async def await_all(callables: Iterable[Callable[[], Awaitable[Any]]]) -> list[Any]:
        """Run a callback list in declared order; transitions' default gathers them concurrently."""
        return [await func() for func in callables]

    async def _trigger_event(self, event_data: EventData, trigger: str) -> Any:
        origin = event_data.kwargs.get(ORIGIN)
        if origin is not None:
            current = self.state_of(event_data.model)
            if current != origin and not current.startswith(origin + SEP):
                log.info("statechart.stale_event_dropped", trigger=trigger, origin=origin, state=current)
                return False
        result = await super()._trigger_event(event_data, trigger)  # type: ignore[misc]
        fault = self.chart.fault_event
        if (
            origin is not None
            and result is False
            and trigger != fault
            and self.state_of(event_data.model) == origin
        ):
            # Checked here, not by the caller: a queued trigger reports True before it is processed.
            error = NoTransitionTaken(origin, trigger)
            self.spawn(self.fire(event_data.model, fault, error=error, **{ORIGIN: origin}))
        return result

    def state_of(self, model: object) -> str:
        return str(getattr(model, self.model_attribute))

    def spawn(self, coro: Coroutine[Any, Any, Any]) -> asyncio.Task[Any]:
        """Start `coro` as a task outside any transition, keeping a reference until it ends."""
        task = asyncio.get_running_loop().create_task(coro, context=_fresh_context())
        self._background.add(task)
        task.add_done_callback(self._background.discard)
        return task

    async def fire(self, model: object, trigger: str, **kwargs: Any) -> bool:
        """Trigger from a background task: failures are logged, there is no caller to raise to."""
        try:
            return bool(await self.trigger_event(model, trigger, **kwargs))  # type: ignore[attr-defined]
        except Exception:
            log.exception("statechart.event_failed", trigger=trigger, state=self.state_of(model))
            return False

    async def wait_for(self, *states: str) -> str:
        """Wait until the model is in (or nested in) one of `states`; returns the state reached."""
        model = self.models[0]  # type: ignore[attr-defined]
        wanted = frozenset(states)
        if _matches(self.state_of(model), wanted):
            return self.state_of(model)
        future: asyncio.Future[str] = asyncio.get_running_loop().create_future()
        self._waiters.append((wanted, future))
        try:
            return await future
        finally:
            self._waiters = [(w, f) for w, f in self._waiters if f is not future]

    def _notify(self, event_data: EventData) -> None:
        current = self.state_of(event_data.model)
        for wanted, future in self._waiters:
            if not future.done() and _matches(current, wanted):
                future.set_result(current)

    def _handle_exception(self, event_data: EventData) -> None:
        """Turn an error in a guard or action into a scheduled `fault` (never a nested trigger)."""
        err = event_data.error
        event = event_data.event.name if event_data.event is not None else None
        if err is None:
            return
        if isinstance(err, MachineError) or not isinstance(err, Exception):
            raise err  # a wrong trigger is the caller's bug; cancellation must propagate
        if event == self.chart.fault_event:
            raise err  # the fault path itself failed: re-faulting would loop
        state = self.state_of(event_data.model)
        log.error("statechart.callback_failed", trigger=event, state=state, error=repr(err))
        self.spawn(self.fire(event_data.model, self.chart.fault_event, error=err))

    def _watchdog_expired(self, state: str, limit_s: float, event_data: EventData) -> None:
        error = WatchdogExpired(state, limit_s)
        log.error("statechart.watchdog_expired", state=state, limit_s=limit_s)
        self.spawn(self.fire(event_data.model, self.chart.fault_event, error=error, **{ORIGIN: state}))


def _matches(state: str, wanted: frozenset[str]) -> bool:
    return any(state == w or state.startswith(w + SEP) for w in wanted)


@add_state_features(AsyncTimeout, Activity)
class PowderbotMachine(_Behaviour, HierarchicalAsyncMachine):  # type: ignore[misc]
    """Hierarchical async machine with activities and watchdog states."""


@add_state_features(AsyncTimeout, Activity)
class PowderbotGraphMachine(_Behaviour, HierarchicalAsyncGraphMachine):  # type: ignore[misc]
    """The same machine, able to draw itself (graphviz)."""


def _transition_config(t: TransitionSpec) -> dict[str, Any]:
    return {
        "trigger": t.trigger,
        "source": t.source,
        "dest": t.dest,
        "conditions": list(t.conditions),
        "unless": list(t.unless),
        "before": list(t.before),
        "after": list(t.after),
    }


def build_machine(
    model: object,
    watchdogs: Mapping[str, float] | None = None,
    *,
    graph: bool = False,
    time_scale: float = 1.0,
    cancel_grace_s: float = 5.0,
    chart: Statechart = WEIGHING,
) -> PowderbotMachine | PowderbotGraphMachine:
    """The machine for `model`, starting (not entering) in the chart's initial state.

    `watchdogs` maps each state's watchdog key to its limit in robot seconds (the lab file's
    `[watchdogs]`); None runs without watchdogs, for diagrams and chart tests.
    `time_scale` is wall seconds per robot second (1/speedup of the ScaledClock), so watchdog
    limits and `cancel_grace_s` stay in robot time. `graph=True` adds `model.get_graph()`.
    """
    if time_scale <= 0:
        raise ValueError(f"time_scale must be positive, got {time_scale}")
    validate(chart)
    options: dict[str, Any] = {
        "chart": chart,
        "watchdogs": watchdogs,
        "time_scale": time_scale,
        "cancel_grace_s": cancel_grace_s,
    }
    if graph:
        return PowderbotGraphMachine(
            model, graph_engine="graphviz", show_conditions=True, title=chart.name, **options
        )
    return PowderbotMachine(model, **options)
