"""One place every controller event goes through: structlog, the job store, and live subscribers.

Every transition, scoop attempt, fill sample, dispense step and scale reading is an event with the
job id; the daemon's server-sent-events stream is just another subscriber.

With a store, subscribers get an event only once it is in the store's file: a client never sees an
event (or an event seq) that a killed daemon could forget, and a watcher that resumes after the
last seq it saw misses nothing the restarted daemon numbers anew. While the store cannot write
(a full disk) events go out at once, since memory is then their only record anyway.

Events may be emitted from any thread (the daemon runs each simulated job on its own loop in a
worker thread); subscribers are served on the bus's home loop only, in sequence order.
"""

from __future__ import annotations

import asyncio
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import structlog

log = structlog.get_logger("powderbot.events")


class EventStore(Protocol):
    """What the bus needs of a job store (the service's `JobStore`): numbered appends and word of
    which are in the file. A protocol, so that the procedure's events do not import the service."""

    failure: str | None
    on_events_written: Callable[[int, dict[int, int]], None] | None

    def append_event(self, job_id: str | None, kind: str, data: dict[str, Any]) -> int: ...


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

    def __init__(self, store: EventStore | None = None, *, log_events: bool = True, queue_size: int = 1000) -> None:
        self.store = store
        self.log_events = log_events
        self.queue_size = queue_size
        self.job_id: str | None = None
        self._subscribers: set[asyncio.Queue[Event]] = set()
        self._seq = 0
        self._unpublished: deque[Event] = deque()  # emitted, not yet in the store's file
        self._durable_seq = 0
        self._renumbered: dict[int, int] = {}  # written events' seqs in the file, where they moved
        self._loop: asyncio.AbstractEventLoop | None = None
        self._loop_thread: int | None = None
        # A seq and its place in `_unpublished` are taken together (reentrant: a store without a
        # writer thread reports the write inline, from inside `emit_for`).
        self._lock = threading.RLock()
        if store is not None:
            store.on_events_written = self._written

    def emit(self, kind: str, **data: Any) -> Event:
        """An event for the bus's current job (`job_id`)."""
        return self.emit_for(self.job_id, kind, **data)

    def emit_for(self, job_id: str | None, kind: str, **data: Any) -> Event:
        """An event for `job_id`, from any thread, leaving the bus's current job as it is."""
        if self._loop is None:
            self.bind_loop()
        with self._lock:
            seq = self._seq + 1
            if self.store is not None:
                seq = self.store.append_event(job_id, kind, data)
            self._seq = seq
            event = Event(kind, job_id, data, seq=seq)
            self._unpublished.append(event)
            if self.store is None or self.store.failure is not None:
                self._durable_seq = max(self._durable_seq, seq)
        if self.log_events:
            log.info(kind, job_id=job_id, **data)
        self._on_home(self._publish_durable)
        return event

    def bind_loop(self) -> None:
        """Serve subscribers on the running loop (by default the loop of the first emit)."""
        try:
            self._loop = asyncio.get_running_loop()
        except RuntimeError:
            return  # emitted outside a loop (a synchronous caller): events are published inline
        self._loop_thread = threading.get_ident()

    def _on_home(self, fn: Any, *args: Any) -> None:
        """Call `fn` on the home loop: now when already there, else soon (from another thread)."""
        if self._loop is None or threading.get_ident() == self._loop_thread:
            fn(*args)
            return
        try:
            self._loop.call_soon_threadsafe(fn, *args)
        except RuntimeError:
            pass  # the loop is closed: no subscriber is left to tell

    def _written(self, seq: int, renumbered: dict[int, int] | None = None) -> None:
        """The store's callback (its writer thread, or inline): events up to `seq` are in the file,
        those in `renumbered` under another seq (another process wrote to the file meanwhile)."""
        self._on_home(self._mark_durable, seq, renumbered or {})

    def _mark_durable(self, seq: int, renumbered: dict[int, int] | None = None) -> None:
        with self._lock:
            self._renumbered.update(renumbered or {})
            self._durable_seq = max(self._durable_seq, seq)
        self._publish_durable()

    def _publish_durable(self) -> None:
        while True:
            with self._lock:
                if not self._unpublished or self._unpublished[0].seq > self._durable_seq:
                    return
                event = self._unpublished.popleft()
                final = self._renumbered.pop(event.seq, None)
            if final is not None:  # the store filed it under another seq: subscribers see that one
                event = replace(event, seq=final)
            for queue in list(self._subscribers):
                if queue.full():
                    queue.get_nowait()
                queue.put_nowait(event)

    def subscribe(self) -> asyncio.Queue[Event]:
        queue: asyncio.Queue[Event] = asyncio.Queue(self.queue_size)
        self._subscribers.add(queue)
        return queue

    def unsubscribe(self, queue: asyncio.Queue[Event]) -> None:
        self._subscribers.discard(queue)
