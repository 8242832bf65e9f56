"""Fault injection as a feature: wrappers around the `Devices` bundle that fail at chosen rates.

The lab file's `[faults]` table (`FaultsConfig`), the daemon's fault option and `powderbot soak`
choose the rates; each rate is the probability that one device call fails that way. Every
wrapper draws from its own generator seeded by (`seed`, the job's seed), so a run is repeatable.

Kinds: a silent scale (stops answering for the rest of the job), garbled replies (ProtocolError),
NaN readings, readings that never settle, glitches (+`glitch_mg` on one reading), a gripper fault,
an arm reflex or control error (the arm stops partway and reports it), a camera stall (no more
frames this job) or dropped frames (one frame does not arrive), and depletion (the source container
starts nearly empty). `PlausibleScale` is not a fault: it is the guard that turns an impossible
reading — NaN, a jump larger than the spoon can hold, negative beyond noise — into a `DeviceFault`.
"""

from __future__ import annotations

import math
import random
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from powderbot.drivers.devices import Devices
from powderbot.drivers.errors import ConfigError, DeviceFault, DeviceTimeout, ProtocolError, format_validation_error
from powderbot.drivers.forwarding import ForwardingArm, ForwardingCamera, ForwardingGripper, ForwardingScale
from powderbot.drivers.protocols import (
    Arm,
    ArmState,
    Camera,
    Clock,
    DynamicsFactor,
    Frame,
    Gripper,
    GripperStatus,
    Scale,
    ScaleReading,
    Waypoint,
)

RATE = Field(default=0.0, ge=0.0, le=1.0)
DEPLETED_LEFT_MG = 30.0  # an injected depletion leaves this much in the container


class FaultsConfig(BaseModel):
    """`[faults]`: the probability per device call (per job for `depletion`) of each fault."""

    model_config = ConfigDict(extra="forbid")

    seed: int = Field(default=0, ge=0, lt=2**32)
    scale_silent: float = RATE
    scale_garbled: float = RATE
    scale_nan: float = RATE
    scale_unsettled: float = RATE
    scale_glitch: float = RATE
    glitch_mg: float = Field(default=1000.0, gt=0.0, le=1e7)
    gripper_fault: float = RATE
    arm_reflex: float = RATE
    arm_control_error: float = RATE
    camera_stall: float = RATE
    camera_drop: float = RATE
    depletion: float = RATE

    @property
    def active(self) -> bool:
        """Whether any fault is injected at all."""
        return any(getattr(self, k) > 0.0 for k in KINDS)


KINDS = (
    "scale_silent",
    "scale_garbled",
    "scale_nan",
    "scale_unsettled",
    "scale_glitch",
    "gripper_fault",
    "arm_reflex",
    "arm_control_error",
    "camera_stall",
    "camera_drop",
    "depletion",
)

# `--faults random`: every kind at a rate that faults roughly one job in four.
RANDOM_RATES = {
    "scale_silent": 0.001,
    "scale_garbled": 0.002,
    "scale_nan": 0.002,
    "scale_unsettled": 0.002,
    "scale_glitch": 0.002,
    "gripper_fault": 0.005,
    "arm_reflex": 0.002,
    "arm_control_error": 0.001,
    "camera_stall": 0.001,
    "camera_drop": 0.02,
    "depletion": 0.03,
}


def parse_faults(text: str, seed: int = 0) -> FaultsConfig:
    """A fault option: `none`, `random`, or `kind=rate,…` (`seed=N` and `glitch_mg=M` allowed).

    Raises ConfigError naming the unknown kind or the bad rate."""
    text = text.strip()
    if text in ("", "none", "off"):
        return FaultsConfig(seed=seed)
    values: dict[str, Any] = {"seed": seed}
    given: set[str] = set()
    for part in text.split(","):
        part = part.strip()
        if part == "random":
            values.update(RANDOM_RATES)
            continue
        key, sep, raw = part.partition("=")
        key = key.strip().replace("-", "_")
        if not sep:
            raise ConfigError(f"--faults: expected none, random or kind=rate, got {part!r}")
        if key not in (*KINDS, "seed", "glitch_mg"):
            raise ConfigError(f"--faults: unknown fault kind {key!r}; kinds: {', '.join(KINDS)}")
        if key in given:  # `scale_nan=0.1,scale_nan=0.9`: which one was meant?
            raise ConfigError(f"--faults: {key} is given twice")
        given.add(key)
        try:
            number = float(raw) if key != "seed" else int(raw)
        except ValueError:
            raise ConfigError(f"--faults: {key} needs a number, got {raw!r}") from None
        values[key] = number
    try:
        return FaultsConfig(**values)
    except ValidationError as exc:  # one line per bad field, not pydantic's multi-line report
        raise ConfigError(format_validation_error("--faults", exc)) from None
    except ValueError as exc:
        raise ConfigError(f"--faults {text!r}: {exc}") from None


class _Dice:
    """One seeded generator per wrapper, shared by its fault kinds."""

    def __init__(self, config: FaultsConfig, seed: int, salt: int) -> None:
        self.config = config
        self.rng = random.Random(f"{config.seed}:{seed}:{salt}")  # str seeds are stable across runs
        self.injected: list[str] = []

    def roll(self, kind: str) -> bool:
        rate: float = getattr(self.config, kind)
        hit = rate > 0.0 and self.rng.random() < rate
        if hit:
            self.injected.append(kind)
        return hit


class FaultyScale(ForwardingScale):
    """A `Scale` that goes silent, garbles, reads NaN, never settles or glitches at the chosen rates."""

    def __init__(self, scale: Scale, clock: Clock, dice: _Dice) -> None:
        super().__init__(scale)
        self._clock = clock
        self._dice = dice
        self.silent = False

    async def _before(self, what: str, timeout_s: float) -> None:
        if self.silent or self._dice.roll("scale_silent"):
            self.silent = True
            await self._clock.sleep(timeout_s)
            raise DeviceTimeout(self.name, f"no reply to {what} within {timeout_s:.1f} s (injected: silent scale)")
        if self._dice.roll("scale_garbled"):
            raise ProtocolError(self.name, f"garbled reply to {what}: b'\\x8f?S  +1.2\\x00' (injected)")

    def _after(self, reading: ScaleReading) -> ScaleReading:
        if self._dice.roll("scale_nan"):
            return ScaleReading(math.nan, reading.stable, reading.timestamp_s)
        if self._dice.roll("scale_glitch"):
            return ScaleReading(reading.mass_mg + self._dice.config.glitch_mg, reading.stable, reading.timestamp_s)
        return reading

    async def read(self) -> ScaleReading:
        await self._before("print", 2.0)
        return self._after(await self.inner.read())

    async def read_stable(self, timeout_s: float = 10.0) -> ScaleReading:
        await self._before("stable print", 2.0)
        if self._dice.roll("scale_unsettled"):
            await self._clock.sleep(timeout_s)
            raise DeviceTimeout(self.name, f"no stable reading within {timeout_s:.1f} s (injected: never settles)")
        return self._after(await self.inner.read_stable(timeout_s))

    async def tare(self, timeout_s: float = 10.0) -> ScaleReading:
        await self._before("tare", 2.0)
        return await self.inner.tare(timeout_s)

    async def zero(self, timeout_s: float = 10.0) -> ScaleReading:
        await self._before("zero", 2.0)
        return await self.inner.zero(timeout_s)


class FaultyGripper(ForwardingGripper):
    """A `Gripper` whose commands report a fault (gFLT) at the chosen rate."""

    def __init__(self, gripper: Gripper, dice: _Dice) -> None:
        super().__init__(gripper)
        self._dice = dice

    def _check(self, what: str) -> None:
        if self._dice.roll("gripper_fault"):
            raise DeviceFault(self.name, f"fault 0x0B during {what}: automatic release in progress (injected)")

    async def activate(self) -> GripperStatus:
        self._check("activate")
        return await self.inner.activate()

    async def open(self, speed: int = 255, force: int = 128) -> GripperStatus:
        self._check("open")
        return await self.inner.open(speed, force)

    async def grip(self, speed: int = 255, force: int = 128) -> GripperStatus:
        self._check("grip")
        return await self.inner.grip(speed, force)


class FaultyArm(ForwardingArm):
    """An `Arm` that stops partway with a reflex or control error at the chosen rates.

    The motion runs up to a random waypoint (inside the path already checked), then the error is
    raised, as libfranka reports a `cartesian_reflex` or a `communication_constraints_violation`."""

    def __init__(self, arm: Arm, dice: _Dice) -> None:
        super().__init__(arm)
        self._dice = dice

    def _error(self) -> str | None:
        if self._dice.roll("arm_reflex"):
            return "cartesian_reflex: the robot stopped on an unexpected contact force (injected)"
        if self._dice.roll("arm_control_error"):
            return "control_exception: communication_constraints_violation (injected)"
        return None

    async def move_path(
        self, waypoints: list[Waypoint], dynamics: DynamicsFactor, stiffness: tuple[float, ...] | None = None
    ) -> ArmState:
        error = self._error()
        if error is None:
            return await self.inner.move_path(waypoints, dynamics, stiffness)
        part = waypoints[: max(1, self._dice.rng.randrange(len(waypoints)))] if waypoints else waypoints
        if part:
            await self.inner.move_path(part, dynamics, stiffness)
        raise DeviceFault(self.name, error)

    async def shake(self, amplitude_m: float, dynamics: DynamicsFactor, cycles: int = 1) -> ArmState:
        error = self._error()
        if error is not None:
            raise DeviceFault(self.name, error)
        return await self.inner.shake(amplitude_m, dynamics, cycles)


class FaultyCamera(ForwardingCamera):
    """A `Camera` that stalls (no more frames) or drops a frame at the chosen rates."""

    def __init__(self, camera: Camera, clock: Clock, dice: _Dice) -> None:
        super().__init__(camera)
        self._clock = clock
        self._dice = dice
        self.stalled = False

    async def frame(self, timeout_s: float = 1.0) -> Frame:
        if self.stalled or self._dice.roll("camera_stall"):
            self.stalled = True
            await self._clock.sleep(timeout_s)
            raise DeviceTimeout(self.name, f"no frame within {timeout_s:.1f} s (injected: camera stalled)")
        if self._dice.roll("camera_drop"):
            await self._clock.sleep(timeout_s)
            raise DeviceTimeout(self.name, f"frame dropped: none within {timeout_s:.1f} s (injected)")
        return await self.inner.frame(timeout_s)


class PlausibleScale(ForwardingScale):
    """The guard on every scale: a NaN reading, a reading above what the spoon can hold, or one
    below zero by more than `negative_mg`, is a `DeviceFault` (a glitch), never a weight."""

    def __init__(self, scale: Scale, max_mg: float, negative_mg: float) -> None:
        super().__init__(scale)
        self.max_mg = max_mg
        self.negative_mg = negative_mg
        self._tared = False

    def _check(self, reading: ScaleReading) -> ScaleReading:
        mass = reading.mass_mg
        if not math.isfinite(mass):
            raise DeviceFault(self.name, f"reading {mass!r} mg is not a number: not weighed")
        if self._tared and mass > self.max_mg:
            raise DeviceFault(
                self.name,
                f"reading {mass:.1f} mg is more than the spoon can hold ({self.max_mg:g} mg): a glitch, not weighed",
            )
        if self._tared and mass < -self.negative_mg:
            raise DeviceFault(
                self.name,
                f"reading {mass:.1f} mg is below zero beyond the noise (−{self.negative_mg:g} mg): not weighed",
            )
        return reading

    async def read(self) -> ScaleReading:
        return self._check(await self.inner.read())

    async def read_stable(self, timeout_s: float = 10.0) -> ScaleReading:
        return self._check(await self.inner.read_stable(timeout_s))

    async def tare(self, timeout_s: float = 10.0) -> ScaleReading:
        reading = await self.inner.tare(timeout_s)
        self._tared = True
        return self._check(reading)

    async def zero(self, timeout_s: float = 10.0) -> ScaleReading:
        reading = await self.inner.zero(timeout_s)
        self._tared = True
        return self._check(reading)


def inject_faults(devices: Devices, config: FaultsConfig, seed: int) -> tuple[Devices, list[str]]:
    """`devices` with each device wrapped to fail at `config`'s rates (seeded by `config.seed`, `seed`).

    Depletion is decided here, once per job, on a simulated container; returns the devices and the
    list that records every fault injected (appended to as the job runs)."""
    dice = [_Dice(config, seed, salt) for salt in range(5)]
    injected: list[str] = dice[0].injected
    for d in dice[1:]:
        d.injected = injected
    if devices.sim is not None and dice[4].roll("depletion"):
        world = devices.sim.world
        world.container_mass_mg = min(world.container_mass_mg, DEPLETED_LEFT_MG)
    wrapped = Devices(
        arm=FaultyArm(devices.arm, dice[0]),
        gripper=FaultyGripper(devices.gripper, dice[1]),
        scale=FaultyScale(devices.scale, devices.clock, dice[2]),
        camera=FaultyCamera(devices.camera, devices.clock, dice[3]),
        clock=devices.clock,
        sim=devices.sim,
    )
    return wrapped, injected
