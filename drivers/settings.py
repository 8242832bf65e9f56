"""Per-device settings as they appear in a lab file's `[devices.*]` tables.

`driver` selects the implementation; the remaining keys belong to that driver. Each model is
strict (unknown keys are errors) so that a typo in a lab file is caught when it loads.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

TcpMetres = Annotated[float, Field(ge=-0.5, le=0.5)]  # a tool longer than 0.5 m is a unit mistake
LabMetres = Annotated[float, Field(ge=-5.0, le=5.0)]  # as the lab file's poses


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class SimArmSettings(_Strict):
    driver: Literal["sim"] = "sim"


class FrankyArmSettings(_Strict):
    driver: Literal["franky"]
    hostname: str = "172.16.0.2"
    realtime: bool = True  # False for franky-sim (RealtimeConfig.Ignore)
    motion_timeout_s: float = Field(default=60.0, gt=0, le=3600)
    connect_timeout_s: float = Field(default=10.0, gt=0, le=600)
    # Flange → spatula TCP: offset in flange coordinates and turn about flange z (fr3_kinematics).
    tcp_offset_m: tuple[TcpMetres, TcpMetres, TcpMetres] = (0.0, 0.0, 0.10)
    tcp_flange_yaw_deg: float = Field(default=-45.0, ge=-360, le=360)
    # Cartesian impedance (stiffness) only acts when the robot's internal controller runs in this mode.
    controller_mode: Literal["cartesian_impedance", "joint_impedance"] = "cartesian_impedance"
    arrival_tolerance_m: float = Field(default=0.005, gt=0, le=0.1)  # a finished motion must end this close


class SimGripperSettings(_Strict):
    driver: Literal["sim"] = "sim"


class RobotiqRtuSettings(_Strict):
    driver: Literal["robotiq-rtu"]
    port: str = "/dev/ttyUSB0"
    baudrate: int = Field(default=115200, ge=300, le=4_000_000)
    device_id: int = Field(default=9, ge=0, le=247)
    timeout_s: float = Field(default=1.0, gt=0, le=600)
    activation_timeout_s: float = Field(default=10.0, gt=0, le=600)
    motion_timeout_s: float = Field(default=5.0, gt=0, le=600)


# The simulated balances, per model. hardware.md gives protocols but no performance figures, so
# every number below except readability (the lab file's, issue 15) is an explicit assumption:
# "vendor sheet" means recalled from the maker's published specification, unchecked here; the rest
# are engineering guesses for a balance on the robot's bench with its draft shield open (the arm
# pours from above), stated so that a lab can measure and override them in `[devices.scale]`.
SIM_SCALE_MODELS: dict[str, dict[str, float]] = {
    # Sartorius Entris II analytical (BCE224i class).
    "entris-ii": {
        "readability_mg": 0.1,  # issue 15 / the lab file: 0.1 mg
        "repeatability_mg": 0.1,  # vendor sheet: repeatability ≤ ±0.1 mg, used as the σ between loadings
        "settle_time_s": 2.0,  # vendor sheet: typical stabilisation time ≈ 2 s
        "noise_mg": 0.03,  # assumption: draft jitter with the shield open, under one digit
        "noise_tau_s": 0.3,  # assumption: air currents correlate over a few tenths of a second
        "drift_mg": 0.05,  # assumption: zero drift of about half a digit (σ) over minutes
        "drift_tau_s": 300.0,  # assumption: thermal drift wanders over ~5 minutes
        "vibration_mg": 0.3,  # assumption: σ right after a reference-speed move ending over the pan
        "shake_vibration_mg": 1.0,  # assumption: σ right after a full 15.4 mm shake at reference speed
        "vibration_tau_s": 0.4,  # assumption: bench and pan ringing dies out within about a second
        "vibration_range_m": 0.15,  # assumption: coupling halves 0.15 m from the pan
        "stability_window_s": 1.0,  # assumption: the balance judges stability over its last second
        "stability_range_mg": 0.2,  # assumption: stable when the window's spread is within 2 digits
        "sample_interval_s": 0.1,  # assumption: 10 internal readings a second
    },
    # Fisherbrand FPRS22-class precision balance, the 1 mg balance of the authors' result files.
    "fisherbrand": {
        "readability_mg": 1.0,  # issue 15: the Fisherbrand reads to 1 mg
        "repeatability_mg": 1.0,  # assumption: ±1 digit, typical of 1 mg precision balances
        "settle_time_s": 1.5,  # assumption: precision balances settle faster than analytical ones
        "noise_mg": 0.3,  # assumption: larger pan, no draft shield
        "noise_tau_s": 0.3,  # assumption, as the Entris
        "drift_mg": 0.3,  # assumption: a third of a digit
        "drift_tau_s": 300.0,  # assumption, as the Entris
        "vibration_mg": 1.0,  # assumption: the larger pan picks up more of the bench's motion
        "shake_vibration_mg": 3.0,  # assumption
        "vibration_tau_s": 0.4,  # assumption, as the Entris
        "vibration_range_m": 0.15,  # assumption, as the Entris
        "stability_window_s": 1.0,  # assumption
        "stability_range_mg": 2.0,  # assumption: 2 digits
        "sample_interval_s": 0.1,  # assumption
    },
}
_ENTRIS = SIM_SCALE_MODELS["entris-ii"]


class SimScaleSettings(_Strict):
    """A simulated balance: `model` picks the preset, any other key overrides it (see SIM_SCALE_MODELS)."""

    driver: Literal["sim"] = "sim"
    model: Literal["entris-ii", "fisherbrand"] = "entris-ii"
    readability_mg: float = Field(default=_ENTRIS["readability_mg"], gt=0, le=1000)
    repeatability_mg: float = Field(default=_ENTRIS["repeatability_mg"], ge=0, le=1000)  # σ of the settled value
    settle_time_s: float = Field(default=_ENTRIS["settle_time_s"], ge=0, le=600)  # a step within 0.5 % after this
    noise_mg: float = Field(default=_ENTRIS["noise_mg"], ge=0, le=1000)  # draft noise σ
    noise_tau_s: float = Field(default=_ENTRIS["noise_tau_s"], gt=0, le=3600)
    drift_mg: float = Field(default=_ENTRIS["drift_mg"], ge=0, le=1000)  # stationary σ of the zero drift
    drift_tau_s: float = Field(default=_ENTRIS["drift_tau_s"], gt=0, le=86_400)
    vibration_mg: float = Field(default=_ENTRIS["vibration_mg"], ge=0, le=1000)
    shake_vibration_mg: float = Field(default=_ENTRIS["shake_vibration_mg"], ge=0, le=1000)
    vibration_tau_s: float = Field(default=_ENTRIS["vibration_tau_s"], gt=0, le=600)
    vibration_range_m: float = Field(default=_ENTRIS["vibration_range_m"], gt=0, le=5)
    stability_window_s: float = Field(default=_ENTRIS["stability_window_s"], gt=0, le=60)
    stability_range_mg: float = Field(default=_ENTRIS["stability_range_mg"], gt=0, le=1000)
    sample_interval_s: float = Field(default=_ENTRIS["sample_interval_s"], gt=0, le=10)

    @model_validator(mode="before")
    @classmethod
    def _model_preset(cls, data: Any) -> Any:
        """Keys the lab file leaves out come from the named model, not from the Entris defaults."""
        if isinstance(data, dict):
            preset = SIM_SCALE_MODELS.get(str(data.get("model", "entris-ii")), {})
            return {**preset, **data}
        return data


class SerialSettings(_Strict):
    port: str = "/dev/ttyUSB0"  # a device path, a pty, or a pyserial URL such as socket://host:port
    baudrate: int = Field(default=9600, ge=300, le=4_000_000)
    bytesize: Literal[7, 8] = 8
    parity: Literal["N", "E", "O"] = "O"
    stopbits: Literal[1, 2] = 1
    rtscts: bool = False
    timeout_s: float = Field(default=2.0, gt=0, le=600)  # per reply line
    reconnect_attempts: int = Field(default=3, ge=0, le=100)  # reopen the port this often after an I/O error
    reconnect_delay_s: float = Field(default=0.5, ge=0, le=60)  # wait before each reopen


class BalanceSettings(SerialSettings):
    """What every serial balance driver shares on top of the port settings."""

    readability_mg: float = Field(default=1.0, gt=0, le=1000)
    poll_interval_s: float = Field(default=0.1, gt=0, le=60)  # between reads while waiting for stability
    # after tare/zero a stable reading within this of 0 ends the wait; None: 2 × readability_mg
    zero_tolerance_mg: float | None = Field(default=None, gt=0, le=10_000)
    stream_timeout_s: float = Field(default=5.0, gt=0, le=600)  # longest gap between auto-print lines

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
    """The simulated D405: where it stands, its pinhole intrinsics and its exposure limits.

    Pose: not measured on the authors' bench (the paper gives none). The camera sits 70 mm from the
    lifted blade, the D405's minimum depth distance at 640×480 (datasheet: about 7 cm), so the spoon
    is as large in the frame as this camera allows; it looks from the -y side, 30° below horizontal,
    so the line of sight past the blade clears the container's far rim (the spoon is seen against
    the bench, not the powder bed) while the far part of the bed stays visible below it.
    Intrinsics: from the datasheet field of view (87° × 58° at 1280×720), for the 4:3 640×480
    profile that the sensor crops from 960×720 and scales by 2/3: fx ≈ 674·2/3, fy ≈ 650·2/3.
    A real unit reports its own (`rs.video_stream_profile.get_intrinsics()`).
    """

    driver: Literal["sim"] = "sim"
    lux: float = Field(default=130.0, ge=1, le=200_000)  # 1 lx (a dark room) … 200 klx (beyond sunlight)
    fps: float = Field(default=30.0, gt=0, le=300)
    position_m: tuple[LabMetres, LabMetres, LabMetres] = (0.5125, -0.0606, 0.145)
    look_at_m: tuple[LabMetres, LabMetres, LabMetres] = (0.5125, 0.0, 0.110)  # the lifted blade (L = 25 mm)
    fx_px: float = Field(default=450.0, gt=0, le=100_000)
    fy_px: float = Field(default=433.0, gt=0, le=100_000)
    cx_px: float = Field(default=320.0, ge=0, le=10_000)
    cy_px: float = Field(default=240.0, ge=0, le=10_000)
    exposure_max_ms: float = Field(default=33.0, gt=0, le=10_000)  # one frame period at 30 fps
    gain_max: float = Field(default=15.5, ge=1.0, le=1000)  # D405 colour gain 16–248 (×1–×15.5)


class RealSenseSettings(_Strict):
    driver: Literal["realsense"]
    serial: str | None = None  # live device by serial number
    playback_file: str | None = None  # or a .db3 recording
    width: int = Field(default=640, gt=0, le=10_000)
    height: int = Field(default=480, gt=0, le=10_000)
    fps: int = Field(default=30, gt=0, le=300)
    align_depth: bool = False


ArmSettings = Annotated[SimArmSettings | FrankyArmSettings, Field(discriminator="driver")]
GripperSettings = Annotated[SimGripperSettings | RobotiqRtuSettings, Field(discriminator="driver")]
ScaleSettings = Annotated[
    SimScaleSettings | SartoriusSbiSettings | FisherbrandSettings | MtSicsSettings,
    Field(discriminator="driver"),
]
CameraSettings = Annotated[SimCameraSettings | RealSenseSettings, Field(discriminator="driver")]


class SimMicrophoneSettings(_Strict):
    """The simulated contact microphone (drivers/sim/microphone.py)."""

    driver: Literal["sim"] = "sim"
    sample_rate_hz: int = Field(default=25600, ge=8000, le=192000)  # the audio models' rate (models/audio/features.py)
    gain_db: float = Field(default=0.0, ge=-40.0, le=60.0)
    seed: int = Field(default=0, ge=0, lt=2**32)


class SoundDeviceMicrophoneSettings(_Strict):
    """A contact microphone on an audio interface, read through sounddevice (PortAudio)."""

    driver: Literal["sounddevice"]
    device: str | int | None = None  # PortAudio device name or index; None: the system default input
    sample_rate_hz: int = Field(default=25600, ge=8000, le=192000)  # the audio models' rate (models/audio/features.py)
    gain_db: float = Field(default=0.0, ge=-40.0, le=60.0)  # digital gain applied to every sample
    channel: int = Field(default=0, ge=0, le=255)  # which input channel carries the contact microphone
    block_size: int = Field(default=512, ge=16, le=1 << 20)  # frames per PortAudio callback
    buffer_s: float = Field(default=10.0, gt=0, le=3600)  # audio kept when the controller reads late


MicrophoneSettings = Annotated[
    SimMicrophoneSettings | SoundDeviceMicrophoneSettings, Field(discriminator="driver")
]
