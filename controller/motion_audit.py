"""Every commanded arm motion as an event: the daemon's record of what moved, and when.

The controller emits transitions and steps, not single motions; wrapping the arm makes "nothing
moved while the cell was held" something the job store (and a test) can check.
"""

from __future__ import annotations

from powderbot.controller.events import EventBus
from powderbot.drivers.forwarding import ForwardingArm
from powderbot.drivers.protocols import Arm, ArmState, DynamicsFactor, Waypoint


class AuditedArm(ForwardingArm):
    """An `Arm` that emits `arm_motion` on the bus before each path or shake it passes on."""

    def __init__(self, arm: Arm, events: EventBus) -> None:
        super().__init__(arm)
        self._events = events

    async def move_path(
        self, waypoints: list[Waypoint], dynamics: DynamicsFactor, stiffness: tuple[float, ...] | None = None
    ) -> ArmState:
        end = waypoints[-1].pose if waypoints else None
        self._events.emit(
            "arm_motion",
            motion="path",
            waypoints=len(waypoints),
            to_m=None if end is None else [round(v, 4) for v in end.position()],
            pitch_deg=None if end is None else round(end.pitch_deg, 2),
        )
        return await self.inner.move_path(waypoints, dynamics, stiffness)

    async def shake(self, amplitude_m: float, dynamics: DynamicsFactor, cycles: int = 1) -> ArmState:
        self._events.emit("arm_motion", motion="shake", amplitude_mm=round(amplitude_m * 1000.0, 3), cycles=cycles)
        return await self.inner.shake(amplitude_m, dynamics, cycles)
