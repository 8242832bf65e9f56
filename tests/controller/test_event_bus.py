"""The event bus shows subscribers only what the job store has written (what a crash cannot take
back), in order, and everything at once while the store cannot write."""

from __future__ import annotations

import asyncio
import threading
from pathlib import Path

from powderbot.controller.events import Event, EventBus
from powderbot.controller.service.store import JobStore


async def _received(queue: asyncio.Queue[Event]) -> list[str]:
    """Drain `queue` once the loop has run the callbacks the writer thread scheduled."""
    await asyncio.sleep(0)
    seen = []
    while not queue.empty():
        seen.append(queue.get_nowait().kind)
    return seen


async def test_an_event_reaches_subscribers_only_once_it_is_in_the_file(tmp_path: Path) -> None:
    store = JobStore(tmp_path / "jobs.sqlite", synchronous="NORMAL")
    gate = threading.Event()

    def stall() -> None:  # the writer stalls before its commit until the gate opens
        gate.wait(10.0)

    store.fault_hook = stall
    store.start_writer()
    bus = EventBus(store, log_events=False)
    queue = bus.subscribe()
    try:
        bus.emit("first")
        bus.emit("second")
        await asyncio.sleep(0.2)
        assert await _received(queue) == []  # stalled writer: nothing shown yet
        gate.set()
        async with asyncio.timeout(5.0):
            first, second = await queue.get(), await queue.get()
        assert [first.kind, second.kind] == ["first", "second"]
        assert [e["kind"] for e in store.events_after(0)] == ["first", "second"]
    finally:
        gate.set()
        store.close()


async def test_while_the_store_cannot_write_events_go_out_at_once_and_in_order(tmp_path: Path) -> None:
    store = JobStore(tmp_path / "jobs.sqlite")
    bus = EventBus(store, log_events=False)
    queue = bus.subscribe()
    try:
        bus.emit("written")
        assert await _received(queue) == ["written"]  # no writer thread: written inline, shown at once
        store.failure = "simulated: disk full"
        bus.emit("kept_in_memory")
        assert await _received(queue) == ["kept_in_memory"]
        assert store.pending == 1
        store.retry()
        assert await _received(queue) == []  # written now, but not shown a second time
    finally:
        store.close()


def test_without_a_store_events_go_out_at_once() -> None:
    bus = EventBus(None, log_events=False)
    queue = bus.subscribe()
    event = bus.emit("tick", n=1)
    assert event.seq == 1 and queue.get_nowait() is event
