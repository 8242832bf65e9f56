"""The controller's test cell: the shipped lab run as the paper's procedure, scripted policy and fill
readings, and an event bus that keeps what it was sent. The devices are `powderbot.drivers.testing`'s
bench of fakes; the `make_cell` fixture (conftest.py) puts them together.
"""

from __future__ import annotations

import asyncio
from dataclasses import dataclass, field
from typing import Any

from powderbot.controller.controller import BatchResult, WeighingController
from powderbot.controller.events import Event, EventBus
from powderbot.controller.fill_sampler import FillMeasurement, FillSample
from powderbot.controller.lab.config import LabConfig, load_lab
from powderbot.controller.results import JobRequest, JobResult
from powderbot.drivers.testing import FakeBench
from powderbot.models.flip_actions import DispenseAction

# The paper's procedure (Algorithm 2 from point A, judged by the global fill band): these fakes script
# the fill readings. The aimed loop of the shipped lab is pinned in test_scoop_planner.py/test_load_aim.py.
_SHIPPED = load_lab()
LAB = _SHIPPED.model_copy(
    update={"scoop": _SHIPPED.scoop.model_copy(update={"planner": "algorithm2", "aim": "fill"})}
)
SIM_LIMIT_S = (
    3600.0  # simulated seconds: a job that does not end by then is stuck (fails fast, not at pytest's timeout)
)


def lab_with(**sections: dict[str, Any]) -> LabConfig:
    """The shipped simulated lab with some fields of some sections changed."""
    update = {name: getattr(LAB, name).model_copy(update=fields) for name, fields in sections.items()}
    return LAB.model_copy(update=update)


class RecordingBus(EventBus):
    """An event bus that keeps every event in order (no subscriber queue to overflow)."""

    def __init__(self) -> None:
        super().__init__(None, log_events=False)
        self.log: list[Event] = []

    def emit(self, kind: str, **data: Any) -> Event:
        event = super().emit(kind, **data)
        self.log.append(event)
        return event

    def kinds(self) -> list[str]:
        return [e.kind for e in self.log]

    def of(self, kind: str) -> list[dict[str, Any]]:
        return [e.data for e in self.log if e.kind == kind]


@dataclass
class ScriptedPolicy:
    """Every step the same incline and shake (raw action (0.25, -0.5)); records what it was shown."""

    incline_deg: float = 2.0
    shake_mm: float = 5.0
    resets: int = 0
    seen: list[tuple[float, float, float]] = field(default_factory=list)
    contexts: list[object] = field(default_factory=list)

    def reset(self, context: object = None) -> None:
        self.resets += 1
        self.contexts.append(context)

    def act(self, w_current_mg: float, pitch_deg: float, w_goal_mg: float) -> DispenseAction:
        self.seen.append((w_current_mg, pitch_deg, w_goal_mg))
        return DispenseAction(self.incline_deg, self.shake_mm, (0.25, -0.5))


class ScriptedFills:
    """Stands in for the fill sampler: each measurement returns the next scripted P_fill (the last
    one again once the script runs out), with two samples published to `on_sample`."""

    def __init__(self, fills: list[float]) -> None:
        self.fills = fills
        self.made: list[dict[str, Any]] = []
        self.measured = 0
        self.low_confidence = False  # what every measurement says of its container reference

    def __call__(
        self, camera: Any, clock: Any, config: Any, camera_config: Any, on_sample: Any = None, **kw: Any
    ) -> Any:  # a FillSampler stand-in
        self.made.append({"camera": camera, "clock": clock, "config": config, "camera_config": camera_config, **kw})
        fills = self

        class Sampler:
            async def measure(self) -> FillMeasurement:
                p = fills.fills[min(fills.measured, len(fills.fills) - 1)]
                fills.measured += 1
                await asyncio.sleep(2.0)
                samples = tuple(FillSample(i, 0.0, p + i, i == 1, i, None) for i in range(2))  # type: ignore[arg-type]
                for s in samples:
                    on_sample(s)
                return FillMeasurement(p, samples, "mean", 1, fills.low_confidence, None)

        return Sampler()


@dataclass
class Cell:
    controller: WeighingController
    bench: FakeBench
    bus: RecordingBus
    policy: ScriptedPolicy
    fills: ScriptedFills

    async def run(self, request: JobRequest | None = None, **kw: Any) -> JobResult:
        return await asyncio.wait_for(self.controller.run_job(request or JobRequest("sugar", 15.0), **kw), SIM_LIMIT_S)

    async def batch(self, requests: list[JobRequest], **kw: Any) -> BatchResult:
        return await asyncio.wait_for(self.controller.run_batch(requests, **kw), SIM_LIMIT_S)

    async def reach(self, state: str) -> None:
        await asyncio.wait_for(self.controller.machine.wait_for(state), SIM_LIMIT_S)
