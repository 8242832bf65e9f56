"""Typed async protocols of the lab's devices, with units in every name.

The controller sees the simulated lab exactly as it sees the real one through these.
Positions are in metres in the robot base frame, angles in degrees, masses in milligrams.
"""

from __future__ import annotations

from contextlib import AbstractAsyncContextManager
from dataclasses import dataclass, field
from enum import Enum
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class ToolPose:
    """Tool-centre-point pose: position (m, base frame) and orientation as roll/pitch/yaw (deg).

    `pitch_deg` is the spatula's pitch: 0 is a level blade; positive tilts the tip down.
    """

    x_m: float
    y_m: float
    z_m: float
    roll_deg: float = 0.0
    pitch_deg: float = 0.0
    yaw_deg: float = 0.0

    def position(self) -> tuple[float, float, float]:
        return (self.x_m, self.y_m, self.z_m)

    def with_position(self, x_m: float, y_m: float, z_m: float) -> ToolPose:
        return ToolPose(x_m, y_m, z_m, self.roll_deg, self.pitch_deg, self.yaw_deg)

    def with_pitch(self, pitch_deg: float) -> ToolPose:
        return ToolPose(self.x_m, self.y_m, self.z_m, self.roll_deg, pitch_deg, self.yaw_deg)


@dataclass(frozen=True)
class DynamicsFactor:
    """Relative velocity, acceleration and jerk, each in (0, 1], as franky's RelativeDynamicsFactor."""

    velocity: float = 0.25
    acceleration: float = 0.13
    jerk: float = 0.05

    def __post_init__(self) -> None:
        for name in ("velocity", "acceleration", "jerk"):
            value = getattr(self, name)
            if not 0.0 < value <= 1.0:
                raise ValueError(f"dynamics factor {name} must be in (0, 1], got {value}")


@dataclass(frozen=True)
class Waypoint:
    """One Cartesian target of a path; `speed_scale` in (0, 1] scales the path's dynamics here."""

    pose: ToolPose
    speed_scale: float = 1.0


@dataclass(frozen=True)
class ArmState:
    pose: ToolPose
    joint_positions_rad: tuple[float, ...]
    has_errors: bool = False


@runtime_checkable
class Arm(Protocol):
    """A 7-DoF arm that executes Cartesian waypoint paths. Every target is checked before motion."""

    name: str

    async def connect(self) -> None: ...
    async def close(self) -> None: ...
    async def state(self) -> ArmState: ...
    async def move_path(
        self,
        waypoints: list[Waypoint],
        dynamics: DynamicsFactor,
        stiffness: tuple[float, ...] | None = None,
    ) -> ArmState:
        """Run the path to its end; raise SafetyViolation before moving if any target is unsafe."""
        ...

    async def shake(self, amplitude_m: float, dynamics: DynamicsFactor, cycles: int = 1) -> ArmState:
        """Move back and forth along the tool x-axis by `amplitude_m` and return to the start."""
        ...

    async def stop(self) -> None: ...
    async def recover(self) -> None: ...


class GripperObject(Enum):
    MOVING = 0
    CONTACT_OPENING = 1
    CONTACT_CLOSING = 2
    AT_TARGET = 3


@dataclass(frozen=True)
class GripperStatus:
    activated: bool
    object_status: GripperObject
    position: int  # 0 open … 255 closed
    fault_code: int = 0

    @property
    def holding(self) -> bool:
        return self.object_status in (GripperObject.CONTACT_CLOSING, GripperObject.CONTACT_OPENING)


@runtime_checkable
class Gripper(Protocol):
    name: str

    async def connect(self) -> None: ...
    async def close(self) -> None: ...
    async def activate(self) -> GripperStatus: ...
    async def open(self, speed: int = 255, force: int = 128) -> GripperStatus: ...
    async def grip(self, speed: int = 255, force: int = 128) -> GripperStatus:
        """Close until contact or fully closed; `status.holding` says whether an object is held."""
        ...

    async def status(self) -> GripperStatus: ...


@dataclass(frozen=True)
class ScaleReading:
    mass_mg: float
    stable: bool
    timestamp_s: float


@runtime_checkable
class Scale(Protocol):
    name: str
    readability_mg: float

    async def connect(self) -> None: ...
    async def close(self) -> None: ...
    async def read(self) -> ScaleReading:
        """The immediate reading, stable or not."""
        ...

    async def read_stable(self, timeout_s: float = 10.0) -> ScaleReading:
        """Wait for a stable reading; raise DeviceTimeout if none comes in time."""
        ...

    async def tare(self, timeout_s: float = 10.0) -> ScaleReading:
        """Tare and return the first stable reading after it (near zero)."""
        ...

    async def zero(self, timeout_s: float = 10.0) -> ScaleReading: ...


@dataclass(frozen=True)
class Frame:
    """A colour frame (H×W×3 uint8, BGR) with optional depth aligned to it.

    `depth` is the RealSense z16 image as the device sends it (H×W uint16, in the device's depth
    units); `depth_mm` is depth already in millimetres (H×W float32, 0 where there is none), which
    the simulated camera gives, so a consumer needs no device units. Stores may drop either.
    """

    index: int
    timestamp_s: float
    color_bgr: np.ndarray
    depth: np.ndarray | None = field(default=None, compare=False)
    depth_mm: np.ndarray | None = field(default=None, compare=False)


@runtime_checkable
class Camera(Protocol):
    name: str

    async def connect(self) -> None: ...
    async def close(self) -> None: ...
    async def frame(self, timeout_s: float = 1.0) -> Frame:
        """The next frame; raise DeviceTimeout if none arrives in time."""
        ...


@runtime_checkable
class Clock(Protocol):
    """Every wait goes through this, so the simulated lab can run faster than real time."""

    def now(self) -> float:
        """Seconds of robot time (monotonic)."""
        ...

    async def sleep(self, seconds: float) -> None: ...

    def timeout(self, seconds: float) -> AbstractAsyncContextManager[object]:
        """An async context manager that raises TimeoutError after `seconds` of robot time."""
        ...


@dataclass(frozen=True)
class AudioBlock:
    """Consecutive mono samples of a microphone, in full-scale units (±1), and when they began.

    `start_s` is on the same clock as the other devices' timestamps, so audio lines up with
    scale readings and arm motions in a recorded session.
    """

    start_s: float
    sample_rate_hz: int
    samples: np.ndarray = field(compare=False)  # float32, shape (n,)

    @property
    def duration_s(self) -> float:
        return len(self.samples) / self.sample_rate_hz


@runtime_checkable
class Microphone(Protocol):
    """A contact microphone that streams audio; `read` returns the next samples in order, none lost.

    The controller reads it at its own pace (about 20 Hz); the driver buffers in between and
    raises DeviceTimeout if no audio arrives in time (a disconnected interface).
    """

    name: str
    sample_rate_hz: int

    async def connect(self) -> None: ...
    async def close(self) -> None: ...
    async def read(self, duration_s: float, timeout_s: float = 1.0) -> AudioBlock:
        """The next `duration_s` of audio after the previous read (waits until it has been recorded)."""
        ...

    async def flush(self) -> None:
        """Drop the audio not yet read, so the next read starts now (a listener that paused)."""
        ...
