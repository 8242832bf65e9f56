"""Per-device settings as they appear in a lab file's `[devices.*]` tables.

`driver` selects the implementation; the remaining keys belong to that driver. Each model is
strict (unknown keys are errors) so that a typo in a lab file is caught when it loads.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class SimArmSettings(_Strict):
    driver: Literal["sim"] = "sim"


class FrankyArmSettings(_Strict):
    driver: Literal["franky"]
    hostname: str = "172.16.0.2"
    realtime: bool = True  # False for franky-sim (RealtimeConfig.Ignore)
    motion_timeout_s: float = Field(default=60.0, gt=0)
    connect_timeout_s: float = Field(default=10.0, gt=0)
    # Flange → spatula TCP: offset in flange coordinates and turn about flange z (fr3_kinematics).
    tcp_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.10)
    tcp_flange_yaw_deg: float = -45.0
    # Cartesian impedance (stiffness) only acts when the robot's internal controller runs in this mode.
    controller_mode: Literal["cartesian_impedance", "joint_impedance"] = "cartesian_impedance"
    arrival_tolerance_m: float = Field(default=0.005, gt=0)  # a finished motion must end this close


class SimGripperSettings(_Strict):
    driver: Literal["sim"] = "sim"


class RobotiqRtuSettings(_Strict):
    driver: Literal["robotiq-rtu"]
    port: str = "/dev/ttyUSB0"
    baudrate: int = 115200
    device_id: int = Field(default=9, ge=0, le=247)
    timeout_s: float = Field(default=1.0, gt=0)
    activation_timeout_s: float = Field(default=10.0, gt=0)
    motion_timeout_s: float = Field(default=5.0, gt=0)


class SimScaleSettings(_Strict):
    driver: Literal["sim"] = "sim"
    readability_mg: float = Field(default=0.1, gt=0)
    noise_mg: float = Field(default=0.05, ge=0)
    settle_time_s: float = Field(default=1.5, ge=0)


class SerialSettings(_Strict):
    port: str = "/dev/ttyUSB0"  # a device path, a pty, or a pyserial URL such as socket://host:port
    baudrate: int = 9600
    bytesize: Literal[7, 8] = 8
    parity: Literal["N", "E", "O"] = "O"
    stopbits: Literal[1, 2] = 1
    rtscts: bool = False
    timeout_s: float = Field(default=2.0, gt=0)  # per reply line
    reconnect_attempts: int = Field(default=3, ge=0)  # reopen the port this often after an I/O error
    reconnect_delay_s: float = Field(default=0.5, ge=0)  # wait before each reopen


class BalanceSettings(SerialSettings):
    """What every serial balance driver shares on top of the port settings."""

    readability_mg: float = Field(default=1.0, gt=0)
    poll_interval_s: float = Field(default=0.1, gt=0)  # between reads while waiting for stability
    # after tare/zero a stable reading within this of 0 ends the wait; None: 2 × readability_mg
    zero_tolerance_mg: float | None = Field(default=None, gt=0)
    stream_timeout_s: float = Field(default=5.0, gt=0)  # longest gap between auto-print lines

    def zero_band_mg(self) -> float:
        return self.zero_tolerance_mg if self.zero_tolerance_mg is not None else 2 * self.readability_mg


class SartoriusSbiSettings(BalanceSettings):
    driver: Literal["sartorius-sbi"]
    readability_mg: float = Field(default=1.0, gt=0)
    # SBI leaves the unit blank on unstable lines; this is the unit the display is set to
    display_unit: Literal["mg", "g", "kg"] = "g"


class FisherbrandSettings(BalanceSettings):
    """Ohaus-style protocol, unverified on the FPRS22: every serial setting is a guess to check."""

    driver: Literal["fisherbrand"]
    parity: Literal["N", "E", "O"] = "N"
    readability_mg: float = Field(default=1.0, gt=0)


class MtSicsSettings(BalanceSettings):
    driver: Literal["mt-sics"]
    parity: Literal["N", "E", "O"] = "N"
    readability_mg: float = Field(default=0.1, gt=0)


class SimCameraSettings(_Strict):
    driver: Literal["sim"] = "sim"
    lux: float = Field(default=130.0, gt=0)
    fps: float = Field(default=30.0, gt=0)


class RealSenseSettings(_Strict):
    driver: Literal["realsense"]
    serial: str | None = None  # live device by serial number
    playback_file: str | None = None  # or a .db3 recording
    width: int = 640
    height: int = 480
    fps: int = 30
    align_depth: bool = False


ArmSettings = Annotated[SimArmSettings | FrankyArmSettings, Field(discriminator="driver")]
GripperSettings = Annotated[SimGripperSettings | RobotiqRtuSettings, Field(discriminator="driver")]
ScaleSettings = Annotated[
    SimScaleSettings | SartoriusSbiSettings | FisherbrandSettings | MtSicsSettings,
    Field(discriminator="driver"),
]
CameraSettings = Annotated[SimCameraSettings | RealSenseSettings, Field(discriminator="driver")]
