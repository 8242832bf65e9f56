"""Simulated precision balance: a load cell that settles, drifts, feels draughts and the arm, and
judges its own stability the way a real balance does.

The balance samples its load cell every `sample_interval_s`. Each sample is

    response(t) + drift(t) + draft(t) + vibration(t)

* response: every load step on the pan (the world's `pan_steps`) is followed by a critically
  damped second-order response, Δm·(1 − (1 + t/τ)·e^(−t/τ)), with τ = settle_time_s / 7.4 so that
  a step is within 0.5 % of its size after the model's stabilisation time; a larger step therefore
  takes longer to come within the stability range. Each step also draws the settled value's
  repeatability error afresh (σ = repeatability_mg), as a reloaded balance does.
* drift and draft: Ornstein–Uhlenbeck processes (σ, τ from the settings), the slow zero drift and
  the fast jitter of air currents on the open pan.
* vibration: white noise whose σ decays as e^(−t/τ_vib) from the arm's last motion (the world's
  `last_motion`), stronger for a shake (∝ amplitude·velocity², the shake's acceleration) than for a
  move (∝ velocity), and weaker the further the arm stopped from the pan. The world learns of a
  motion only when it ends, so only the last sample interval of a motion carries its vibration.

A read also samples the cell at its own instant. The reading shown is that sample minus the
tare, rounded to the readability; it is stable when the samples of the last `stability_window_s`
span at most `stability_range_mg`. Tare, like a real balance, waits for stability before it takes
the tare value. Fault injection for tests: `stalled = True` makes the balance stop answering
(every call times out).
"""

from __future__ import annotations

import math
from collections import deque

from powderbot.drivers.errors import DeviceTimeout
from powderbot.drivers.protocols import Clock, ScaleReading
from powderbot.drivers.settings import SimScaleSettings
from powderbot.drivers.sim.world import PowderWorld

POLL_S = 0.1  # between reads while waiting for stability, as the serial drivers' poll_interval_s
SETTLE_TAUS = 7.4  # (1 + x)·e^(−x) = 0.005 at x ≈ 7.4: a step within 0.5 % after settle_time_s
PRUNE_TAUS = 40.0  # a step this many τ old has settled to 1e−15 of its size: fold it into the base
REFERENCE_VELOCITY = 0.25  # the authors' slow/transfer velocity factor, where vibration_mg is quoted
REFERENCE_SHAKE_M = 0.0154  # a full shake of the FLIP action space (physics: 15.4 mm)


class SimScale:
    """Reads the world's vial through a load-cell model (module docstring); one per world."""

    name = "sim scale"

    def __init__(self, world: PowderWorld, clock: Clock, settings: SimScaleSettings) -> None:
        self.world = world
        self.clock = clock
        self.settings = settings
        self.readability_mg = settings.readability_mg
        self.tau_s = max(settings.settle_time_s / SETTLE_TAUS, 1e-6)
        self._offset_mg = 0.0
        self.stalled = False
        self.reply_timeout_s = 2.0
        self._rng = world.scale_rng
        self._steps_seen = 0
        self._base_mg = 0.0  # settled sum of pruned steps
        self._steps: list[tuple[float, float]] = []  # live steps: (time, Δ of the settled value)
        self._repeat_err_mg = 0.0  # the current loading's repeatability error
        self._drift_mg = 0.0
        self._draft_mg = 0.0
        self._sample_t: float | None = None  # time of the latest internal sample
        self._samples: deque[tuple[float, float]] = deque()  # (time, value) of the last window

    async def connect(self) -> None:
        return None

    async def close(self) -> None:
        return None

    # --- the load cell -----------------------------------------------------------------------------
    def _take_steps(self) -> None:
        """New load steps from the world, each with a fresh repeatability error for the settled value."""
        steps = self.world.pan_steps
        while self._steps_seen < len(steps):
            at_s, added_mg = steps[self._steps_seen]
            self._steps_seen += 1
            error = float(self._rng.normal(0.0, self.settings.repeatability_mg))
            # Powder falls while the spatula still tilts or shakes: the step began a sample before
            # the world reported it at the motion's end.
            began_s = at_s - self.settings.sample_interval_s
            self._steps.append((began_s, added_mg + error - self._repeat_err_mg))
            self._repeat_err_mg = error

    def _response_mg(self, t_s: float) -> float:
        total = self._base_mg
        live = []
        for at_s, delta_mg in self._steps:
            x = (t_s - at_s) / self.tau_s
            if x <= 0.0:
                live.append((at_s, delta_mg))
                continue
            if x > PRUNE_TAUS:
                self._base_mg += delta_mg
                total += delta_mg
                continue
            live.append((at_s, delta_mg))
            total += delta_mg * (1.0 - (1.0 + x) * math.exp(-x))
        self._steps = live
        return total

    def _vibration_sigma_mg(self, t_s: float) -> float:
        motion = self.world.last_motion
        # The world hears of a motion when it ends; the sample interval before that was taken while
        # the arm still moved, so it carries the motion's full vibration (t is clamped to the end).
        if motion is None or t_s < motion.ended_at_s - self.settings.sample_interval_s:
            return 0.0
        s = self.settings
        if motion.kind == "shake":
            strength = (
                s.shake_vibration_mg
                * (motion.amplitude_m / REFERENCE_SHAKE_M)
                * (motion.velocity / REFERENCE_VELOCITY) ** 2
            )
        else:
            strength = s.vibration_mg * motion.velocity / REFERENCE_VELOCITY
        vial = self.world.lab.locations.vial
        distance_m = math.dist(motion.tcp.position(), (vial.x_m, vial.y_m, vial.z_m))
        coupling = 1.0 / (1.0 + (distance_m / s.vibration_range_m) ** 2)
        return strength * coupling * math.exp(-max(0.0, t_s - motion.ended_at_s) / s.vibration_tau_s)

    @staticmethod
    def _ou_step(x: float, sigma: float, tau_s: float, dt_s: float, z: float) -> float:
        """Exact Ornstein–Uhlenbeck update over `dt_s` (stationary σ `sigma`)."""
        decay = math.exp(-dt_s / tau_s)
        return x * decay + sigma * math.sqrt(max(0.0, 1.0 - decay * decay)) * z

    def _sample_to(self, now_s: float) -> None:
        """Generate the internal samples up to `now_s`, plus one at `now_s` (a read sees the present).

        After a long gap only the last window's samples are drawn; the drift and draft processes
        are advanced exactly over the gap.
        """
        s = self.settings
        dt = s.sample_interval_s
        self._take_steps()
        last = self._sample_t
        if last is not None and now_s <= last + 1e-9:
            return
        first_k = math.floor((now_s - s.stability_window_s) / dt)
        if last is None:
            last = first_k * dt - dt
            self._drift_mg = float(self._rng.normal(0.0, s.drift_mg))
            self._draft_mg = float(self._rng.normal(0.0, s.noise_mg))
        k = max(math.floor(last / dt + 1e-9) + 1, first_k)
        times = [k_ * dt for k_ in range(k, math.floor(now_s / dt + 1e-9) + 1) if k_ * dt > last + 1e-9]
        if not times or times[-1] < now_s - 1e-9:
            times.append(now_s)
        for t in times:
            z = self._rng.standard_normal(3)
            gap = t - last
            self._drift_mg = self._ou_step(self._drift_mg, s.drift_mg, s.drift_tau_s, gap, float(z[0]))
            self._draft_mg = self._ou_step(self._draft_mg, s.noise_mg, s.noise_tau_s, gap, float(z[1]))
            value = (
                self._response_mg(t)
                + self._drift_mg
                + self._draft_mg
                + self._vibration_sigma_mg(t) * float(z[2])
            )
            self._samples.append((t, value))
            last = t
        self._sample_t = last
        while len(self._samples) > 1 and self._samples[1][0] <= now_s - s.stability_window_s + 1e-9:
            self._samples.popleft()

    def _stable(self) -> bool:
        """Stable when the samples span at most the stability range over a whole window."""
        if not self._samples or self._samples[0][0] > self.clock.now() - self.settings.stability_window_s + 1e-9:
            return False
        values = [v for _, v in self._samples]
        return max(values) - min(values) <= self.settings.stability_range_mg

    def _quantise(self, mass_mg: float) -> float:
        step = self.readability_mg
        return round(round(mass_mg / step) * step, 6)

    # --- the protocol ------------------------------------------------------------------------------
    async def _exchange(self, what: str, timeout_s: float) -> None:
        """One request/reply with the balance; a stalled balance never replies."""
        if self.stalled:
            await self.clock.sleep(timeout_s)
            raise DeviceTimeout(self.name, f"no reply to {what} within {timeout_s:.1f} s")

    def _reading(self) -> ScaleReading:
        now = self.clock.now()
        self._sample_to(now)
        value = self._samples[-1][1] - self._offset_mg
        return ScaleReading(self._quantise(value), self._stable(), now)

    async def read(self) -> ScaleReading:
        await self._exchange("print", self.reply_timeout_s)
        return self._reading()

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
        """Tare once the balance is stable (a real balance holds the command until then)."""
        await self._exchange("tare", self.reply_timeout_s)
        deadline = self.clock.now() + timeout_s
        await self.read_stable(timeout_s)
        self._offset_mg = self._samples[-1][1]
        return await self.read_stable(max(deadline - self.clock.now(), POLL_S))

    async def zero(self, timeout_s: float = 10.0) -> ScaleReading:
        return await self.tare(timeout_s)
