"""What a weighing job asked for and what it produced: plain data, JSON-serialisable."""

from __future__ import annotations

import uuid
from dataclasses import asdict, dataclass, field
from enum import Enum
from typing import Any

from powderbot.drivers.errors import PowderbotError


class Outcome(Enum):
    OK = "ok"
    OUT_OF_TOLERANCE = "out_of_tolerance"
    DEPLETED = "depleted"
    ABORTED = "aborted"
    FAULT = "fault"

    @property
    def job_status(self) -> str:
        """The job store's status for a job that ended with this outcome."""
        return JOB_STATUS[self]


JOB_STATUS = {
    Outcome.OK: "done",
    Outcome.OUT_OF_TOLERANCE: "done",  # the job ran to its end; the result says it missed
    Outcome.ABORTED: "aborted",
    Outcome.DEPLETED: "failed",
    Outcome.FAULT: "failed",
}


@dataclass(frozen=True)
class JobRequest:
    material: str
    target_mg: float
    tolerance_mg: float | None = None
    mode: str = "adaptive-dual"
    label: str = ""
    seed: int | None = None
    id: str = field(default_factory=lambda: uuid.uuid4().hex[:12])


@dataclass
class ScoopAttempt:
    index: int
    pitch_deg: float
    depth_mm: float
    length_mm: float
    p_fill: float
    samples: list[float]
    verdict: str
    low_confidence: bool
    duration_s: float


@dataclass
class DispenseStep:
    index: int
    raw_action: tuple[float, float]
    incline_deg: float
    pitch_deg: float
    shake_mm: float
    reading_mg: float
    error_mg: float
    duration_s: float


@dataclass
class JobResult:
    job_id: str
    material: str
    target_mg: float
    tolerance_mg: float
    mode: str
    outcome: Outcome = Outcome.FAULT
    reason: str = ""
    final_mg: float | None = None
    error_mg: float | None = None
    dispense_velocity: str = ""
    scoop_attempts: list[ScoopAttempt] = field(default_factory=list)
    dispense_steps: list[DispenseStep] = field(default_factory=list)
    state_trace: list[str] = field(default_factory=list)
    durations_s: dict[str, float] = field(default_factory=dict)
    started_at_s: float = 0.0
    total_s: float = 0.0

    @property
    def within_tolerance(self) -> bool:
        return self.outcome is Outcome.OK

    def to_dict(self) -> dict[str, Any]:
        data = asdict(self)
        data["outcome"] = self.outcome.value
        data["scoop_attempts_count"] = len(self.scoop_attempts)
        return data

    def summary(self) -> dict[str, Any]:
        """The compact view the CLI prints with --json."""
        return {
            "job_id": self.job_id,
            "material": self.material,
            "target_mg": self.target_mg,
            "final_mg": self.final_mg,
            "error_mg": self.error_mg,
            "outcome": self.outcome.value,
            "reason": self.reason,
            "mode": self.mode,
            "dispense_velocity": self.dispense_velocity,
            "scoop_attempts": [asdict(a) for a in self.scoop_attempts],
            "dispense_steps": [asdict(s) for s in self.dispense_steps],
            "state_trace": self.state_trace,
            "durations_s": self.durations_s,
            "total_s": self.total_s,
        }


class JobRejected(PowderbotError):
    """A job was refused before anything moved (unknown material, impossible target).

    `field` names the request field at fault, so an API can point at it.
    """

    def __init__(self, message: str, field: str | None = None) -> None:
        super().__init__(message)
        self.field = field
