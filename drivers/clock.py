"""Clocks. Every wait of the controller and the simulated devices goes through one of these.

- `LoopClock` is the event loop's own time. On a normal loop that is real time (the robot); on a
  `FastForwardLoop` it is simulated time that jumps straight to the next timer whenever nothing is
  ready to run — so a simulated weighing that takes minutes of robot time runs in milliseconds,
  with computation costing no robot time at all and every run reproducible.
- `SimulatedTime` is what the daemon is given for a simulated lab: each job runs on its own
  `FastForwardLoop` in a worker thread, paced so that robot time runs at most `speedup` times the
  wall clock. The devices' computing (rendering, physics, IK) costs no robot time, watchdogs run in
  robot time, and the HTTP API keeps real time on the daemon's own loop (ADR 0014).
- `ScaledClock` runs robot time a fixed factor faster than the wall clock: real devices (1.0) and
  the doctor's checks. Computing counts as robot time on it, so it is not for simulated jobs.
"""

from __future__ import annotations

import asyncio
import math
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


class SimulatedTime:
    """The daemon's robot time for a simulated lab: jobs on their own paced `FastForwardLoop`.

    Not a `Clock` itself: the daemon gives each job's devices a `LoopClock` on the job's loop."""

    def __init__(self, speedup: float = 1.0) -> None:
        if not (speedup > 0 and math.isfinite(speedup)):
            raise ValueError(f"clock speedup must be positive and finite, got {speedup}")
        self.speedup = speedup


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
        wall_s = self._ff_loop.pace_wait_s(timeout)
        if wall_s > 0:
            events = super().select(wall_s)
            if events:  # a call from another thread (an abort): robot time stays where it is
                return events
        self._ff_loop.advance(timeout)
        return []


class FastForwardLoop(asyncio.SelectorEventLoop):
    """An event loop on simulated time: idle waits take no wall time.

    Work done in threads still takes real time while simulated timers run on, so use it only with
    in-process (simulated) devices.

    With `pace` (robot seconds per wall second) an idle wait also waits on the wall clock, so that
    robot time never runs faster than `pace`; it still never includes the loop's own computing (a
    slow machine only makes robot time run slower than `pace`), and robot time moves only from one
    timer to the next, so a run's timeline is the same whatever the pace and the machine's load.
    """

    def __init__(self, pace: float | None = None) -> None:
        self.pace = pace
        self._anchor: tuple[float, float] | None = None  # (robot time, wall time) the pace counts from
        self._virtual_now = 0.0
        self._last_turn_wall = time.perf_counter()
        self.max_turn_wall_s = 0.0  # longest wall time one loop turn's callbacks took (the loop's lag)
        super().__init__(_FastForwardSelector(self))
        if pace is not None and not (pace > 0 and math.isfinite(pace)):
            self.close()  # a loop that is never used is closed, not left for the collector to warn about
            raise ValueError(f"pace must be positive and finite, got {pace}")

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

    def pace_wait_s(self, seconds: float) -> float:
        """Wall seconds to wait before robot time may advance `seconds` (0 when unpaced or behind).

        Behind the pace (the machine was busy) robot time goes on at once and the pace counts again
        from there: robot time never catches up by running faster than `pace`."""
        if self.pace is None:
            return 0.0
        wall = time.monotonic()
        if self._anchor is None:
            self._anchor = (self._virtual_now, wall)
        robot0, wall0 = self._anchor
        due = wall0 + (self._virtual_now + seconds - robot0) / self.pace
        if due <= wall:
            self._anchor = (self._virtual_now + seconds, wall)
            return 0.0
        return due - wall


def run_fast(coro: Coroutine[Any, Any, T], pace: float | None = None) -> T:
    """`asyncio.run` on a FastForwardLoop (paced at `pace` robot seconds per wall second, if given)."""
    with asyncio.Runner(loop_factory=lambda: FastForwardLoop(pace)) as runner:
        return runner.run(coro)


def real_clock() -> ScaledClock:
    return ScaledClock(1.0)
