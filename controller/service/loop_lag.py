"""How late the event loop wakes up: the daemon's measure of whether control work starves I/O."""

from __future__ import annotations

import asyncio
from collections import deque

import numpy as np


class LoopLagMonitor:
    """Sleeps `interval_s` again and again and records how much later than asked each wake-up was."""

    def __init__(self, interval_s: float = 0.01, window: int = 6000) -> None:
        self.interval_s = interval_s
        self._lags_s: deque[float] = deque(maxlen=window)
        self._task: asyncio.Task[None] | None = None

    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self._run(), name="loop-lag-monitor")

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            await asyncio.gather(self._task, return_exceptions=True)

    def reset(self) -> None:
        self._lags_s.clear()

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            before = loop.time()
            await asyncio.sleep(self.interval_s)
            self._lags_s.append(max(0.0, loop.time() - before - self.interval_s))

    def stats_ms(self) -> dict[str, float | int]:
        """p50, p99 and worst lag (ms) over the recent window, and how many samples it holds."""
        if not self._lags_s:
            return {"samples": 0, "p50": 0.0, "p99": 0.0, "max": 0.0}
        lags = np.fromiter(self._lags_s, dtype=float) * 1000.0
        return {
            "samples": int(lags.size),
            "p50": round(float(np.percentile(lags, 50)), 3),
            "p99": round(float(np.percentile(lags, 99)), 3),
            "max": round(float(lags.max()), 3),
        }
