"""One place every controller event goes through: structlog, the job store, and live subscribers.

Every transition, scoop attempt, fill sample, dispense step and scale reading is an event with the
job id; the daemon's server-sent-events stream is just another subscriber.
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass, field
from typing import Any

import structlog

from powderbot.controller.service.store import JobStore

log = structlog.get_logger("powderbot.events")


@dataclass(frozen=True)
class Event:
    kind: str
    job_id: str | None
    data: dict[str, Any]
    at: float = field(default_factory=time.time)
    seq: int = 0

    def to_dict(self) -> dict[str, Any]:
        return {"seq": self.seq, "at": self.at, "kind": self.kind, "job_id": self.job_id, "data": self.data}


class EventBus:
    """Fan-out of controller events. Subscribers get bounded queues; a slow one loses old events."""

    def __init__(
        self, store: JobStore | None = None, *, log_events: bool = True, queue_size: int = 1000
    ) -> None:
        self.store = store
        self.log_events = log_events
        self.queue_size = queue_size
        self.job_id: str | None = None
        self._subscribers: set[asyncio.Queue[Event]] = set()
        self._seq = 0

    def emit(self, kind: str, **data: Any) -> Event:
        seq = self._seq + 1
        if self.store is not None:
            seq = self.store.append_event(self.job_id, kind, data)
        self._seq = seq
        event = Event(kind, self.job_id, data, seq=seq)
        if self.log_events:
            log.info(kind, job_id=self.job_id, **data)
        for queue in list(self._subscribers):
            if queue.full():
                queue.get_nowait()
            queue.put_nowait(event)
        return event

    def subscribe(self) -> asyncio.Queue[Event]:
        queue: asyncio.Queue[Event] = asyncio.Queue(self.queue_size)
        self._subscribers.add(queue)
        return queue

    def unsubscribe(self, queue: asyncio.Queue[Event]) -> None:
        self._subscribers.discard(queue)
