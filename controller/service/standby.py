"""The cell's statechart while no job's devices exist: at daemon start, before the first job.

The daemon builds one `WeighingController` per job (each job gets its own simulated world), and
between jobs the last job's controller carries the cell's state (idle or held). Before any job ran
there is no controller, so this model stands in. It runs the same `WEIGHING` declaration; only
`power_on`, `hold`, `resume`/`clear` and `fault` are ever fired on it, so it implements just their
actions, and it never moves anything.
"""

from __future__ import annotations

from typing import Any

from transitions.core import EventData

from powderbot.controller.events import EventBus
from powderbot.controller.lab.config import LabConfig
from powderbot.statecharts.factory import build_machine


class StandbyCell:
    """Off → idle, held ⇄ idle; the same events and held reason a controller reports."""

    state: str  # set by the machine

    def __init__(self, lab: LabConfig, events: EventBus) -> None:
        self.events = events
        self.held_reason = ""
        self.machine = build_machine(self, lab.watchdogs.model_dump())

    @classmethod
    def after(cls, lab: LabConfig, events: EventBus, cell: Any, job_id: str) -> StandbyCell:
        """The cell as the job's controller `cell` left it (idle, or held with its reason): the
        daemon's successor to a controller whose loop has ended (a job on simulated time)."""
        standby = cls(lab, events)
        if cell.state == "idle":
            standby.machine.set_state("idle")
        else:
            standby.machine.set_state("held")
            standby.held_reason = (
                cell.held_reason if cell.state == "held" else f"job {job_id} ended in {cell.state}: make the cell safe"
            ) or "held"
        return standby

    async def fire(self, event: str, **kwargs: Any) -> None:
        await self.trigger(event, **kwargs)  # type: ignore[attr-defined]  # added by transitions

    # --- the actions of the edges fired on a standby cell --------------------------------------
    async def connect_devices(self, event: EventData) -> None:
        """No devices between jobs: each job connects its own."""

    async def record_transition(self, event: EventData) -> None:
        self.events.emit("transition", state=self.state, trigger=event.event.name if event.event else None)

    async def record_hold(self, event: EventData) -> None:
        self.held_reason = event.kwargs.get("reason") or "operator hold"
        self.events.emit("hold", reason=self.held_reason)

    async def clear_fault(self, event: EventData) -> None:
        self.events.emit("fault_cleared", reason=self.held_reason)
        self.held_reason = ""

    async def record_fault(self, event: EventData) -> None:
        error = event.kwargs.get("error")
        self.held_reason = f"{type(error).__name__}: {error}" if error is not None else "fault"
        self.events.emit("fault", reason=self.held_reason, origin=event.kwargs.get("origin"))
