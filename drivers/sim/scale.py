"""Simulated precision balance: readability, noise, settling time, stability flag, tare and zero."""

from __future__ import annotations

import math

from powderbot.drivers.errors import DeviceTimeout
from powderbot.drivers.protocols import Clock, ScaleReading
from powderbot.drivers.settings import SimScaleSettings
from powderbot.drivers.sim.world import PowderWorld

POLL_S = 0.1


class SimScale:
    """Reads the world's vial; unstable for `settle_time_s` after powder lands on the pan.

    Fault injection for tests: `stalled = True` makes it stop answering (every call times out).
    """

    name = "sim scale"

    def __init__(self, world: PowderWorld, clock: Clock, settings: SimScaleSettings) -> None:
        self.world = world
        self.clock = clock
        self.settings = settings
        self.readability_mg = settings.readability_mg
        self._offset_mg = 0.0
        self.stalled = False
        self.reply_timeout_s = 2.0

    async def connect(self) -> None:
        return None

    async def close(self) -> None:
        return None

    def _settled(self) -> bool:
        return self.clock.now() - self.world.pan_changed_at_s >= self.settings.settle_time_s

    def _quantise(self, mass_mg: float) -> float:
        step = self.readability_mg
        return round(round(mass_mg / step) * step, 6)

    async def _exchange(self, what: str, timeout_s: float) -> None:
        """One request/reply with the balance; a stalled balance never replies."""
        if self.stalled:
            await self.clock.sleep(timeout_s)
            raise DeviceTimeout(self.name, f"no reply to {what} within {timeout_s:.1f} s")

    async def read(self) -> ScaleReading:
        await self._exchange("print", self.reply_timeout_s)
        true_mg = self.world.vial_mg - self._offset_mg
        rng = self.world.scale_rng
        if self._settled():
            value = true_mg + rng.normal(0.0, self.settings.noise_mg)
            return ScaleReading(self._quantise(value), True, self.clock.now())
        since = self.clock.now() - self.world.pan_changed_at_s
        transient = 20.0 * self.settings.noise_mg * math.exp(-3.0 * since / max(self.settings.settle_time_s, 1e-6))
        value = true_mg + rng.normal(0.0, self.settings.noise_mg + transient)
        return ScaleReading(self._quantise(value), False, self.clock.now())

    async def read_stable(self, timeout_s: float = 10.0) -> ScaleReading:
        deadline = self.clock.now() + timeout_s
        while True:
            reading = await self.read()
            if reading.stable:
                return reading
            if self.clock.now() + POLL_S > deadline:
                raise DeviceTimeout(self.name, f"no stable reading within {timeout_s:.1f} s")
            await self.clock.sleep(POLL_S)

    async def tare(self, timeout_s: float = 10.0) -> ScaleReading:
        await self._exchange("tare", self.reply_timeout_s)
        self._offset_mg = self.world.vial_mg
        self.world.pan_changed_at_s = self.clock.now()
        return await self.read_stable(timeout_s)

    async def zero(self, timeout_s: float = 10.0) -> ScaleReading:
        return await self.tare(timeout_s)
