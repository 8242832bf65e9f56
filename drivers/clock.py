"""Clocks: real time for the robot, scaled time so a simulated minute passes in milliseconds."""

from __future__ import annotations

import asyncio
import time
from contextlib import AbstractAsyncContextManager


class ScaledClock:
    """Robot time that runs `speedup` times faster than the wall clock (1.0 is real time).

    All durations the controller and the simulated devices wait for go through `sleep` and
    `timeout`, so the same code runs a weighing in a minute on the robot and in milliseconds in tests.
    """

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

    def to_wall_s(self, seconds: float) -> float:
        return seconds / self.speedup


def real_clock() -> ScaledClock:
    return ScaledClock(1.0)


def accelerated_clock(speedup: float = 200.0) -> ScaledClock:
    """The tests' and demo's default: robot time 200× faster than the wall clock."""
    return ScaledClock(speedup)
