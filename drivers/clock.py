"""Clocks. Every wait of the controller and the simulated devices goes through one of these.

- `LoopClock` is the event loop's own time. On a normal loop that is real time (the robot); on a
  `FastForwardLoop` it is simulated time that jumps straight to the next timer whenever nothing is
  ready to run — so a simulated weighing that takes minutes of robot time runs in milliseconds,
  with computation costing no robot time at all and every run reproducible.
- `ScaledClock` runs robot time a fixed factor faster than the wall clock, for a simulated lab
  that must also serve real I/O in real time (the daemon's HTTP API).
"""

from __future__ import annotations

import asyncio
import selectors
import time
from collections.abc import Coroutine
from contextlib import AbstractAsyncContextManager
from typing import Any, TypeVar

T = TypeVar("T")


class LoopClock:
    """The running event loop's time, from zero at construction."""

    speedup = 1.0

    def __init__(self) -> None:
        self._t0: float | None = None

    def _loop_time(self) -> float:
        return asyncio.get_running_loop().time()

    def now(self) -> float:
        t = self._loop_time()
        if self._t0 is None:
            self._t0 = t
        return t - self._t0

    async def sleep(self, seconds: float) -> None:
        await asyncio.sleep(max(0.0, seconds))

    def timeout(self, seconds: float) -> AbstractAsyncContextManager[object]:
        return asyncio.timeout(max(0.0, seconds))


class ScaledClock:
    """Robot time that runs `speedup` times faster than the wall clock (1.0 is real time)."""

    def __init__(self, speedup: float = 1.0) -> None:
        if speedup <= 0:
            raise ValueError(f"clock speedup must be positive, got {speedup}")
        self.speedup = speedup
        self._wall0 = time.monotonic()

    def now(self) -> float:
        return (time.monotonic() - self._wall0) * self.speedup

    async def sleep(self, seconds: float) -> None:
        await asyncio.sleep(max(0.0, seconds) / self.speedup)

    def timeout(self, seconds: float) -> AbstractAsyncContextManager[object]:
        return asyncio.timeout(max(0.0, seconds) / self.speedup)


class _FastForwardSelector(selectors.DefaultSelector):
    """Polls for I/O without blocking; when the loop would sleep until a timer, jumps there instead."""

    def __init__(self, loop: FastForwardLoop) -> None:
        super().__init__()
        self._ff_loop = loop

    def select(self, timeout: float | None = None) -> list[tuple[selectors.SelectorKey, int]]:
        self._ff_loop.note_turn()
        events = super().select(0)
        if events or (timeout is not None and timeout <= 0):
            return events
        if timeout is None:  # no timer pending: only real I/O can wake us
            return super().select(None)
        self._ff_loop.advance(timeout)
        return []


class FastForwardLoop(asyncio.SelectorEventLoop):
    """An event loop on simulated time: idle waits take no wall time.

    Work done in threads still takes real time while simulated timers run on, so use it only with
    in-process (simulated) devices.
    """

    def __init__(self) -> None:
        self._virtual_now = 0.0
        self._last_turn_wall = time.perf_counter()
        self.max_turn_wall_s = 0.0  # longest wall time one loop turn's callbacks took (the loop's lag)
        super().__init__(_FastForwardSelector(self))

    def reset_lag(self) -> None:
        self._last_turn_wall = time.perf_counter()
        self.max_turn_wall_s = 0.0

    def note_turn(self) -> None:
        now = time.perf_counter()
        self.max_turn_wall_s = max(self.max_turn_wall_s, now - self._last_turn_wall)
        self._last_turn_wall = now

    def time(self) -> float:
        return self._virtual_now

    def advance(self, seconds: float) -> None:
        self._virtual_now += max(0.0, seconds)


def run_fast(coro: Coroutine[Any, Any, T]) -> T:
    """`asyncio.run` on a FastForwardLoop."""
    with asyncio.Runner(loop_factory=FastForwardLoop) as runner:
        return runner.run(coro)


def real_clock() -> ScaledClock:
    return ScaledClock(1.0)
