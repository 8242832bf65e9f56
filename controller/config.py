"""The lab file: one validated TOML per lab (coordinates, safe zone, ROIs, thresholds, devices).

Defaults are the paper's and the authors' code's (shared/reference/method-details.md); the
simulated lab's file ships as `controller/data/sim_lab.toml`. Errors name the file and the field.
"""

from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from powderbot.controller.errors import ConfigError, format_validation_error
from powderbot.drivers.protocols import DynamicsFactor, ToolPose
from powderbot.drivers.settings import (
    ArmSettings,
    CameraSettings,
    GripperSettings,
    ScaleSettings,
    SimArmSettings,
    SimCameraSettings,
    SimGripperSettings,
    SimScaleSettings,
)


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class PoseConfig(_Strict):
    x_m: float
    y_m: float
    z_m: float
    roll_deg: float = 0.0
    pitch_deg: float = 0.0
    yaw_deg: float = 0.0

    def pose(self) -> ToolPose:
        return ToolPose(self.x_m, self.y_m, self.z_m, self.roll_deg, self.pitch_deg, self.yaw_deg)


class Locations(_Strict):
    """Registered coordinates (robot base frame, metres) of what the robot visits."""

    home: PoseConfig
    container_holder: PoseConfig  # where the source container waits
    scoop_station: PoseConfig  # the holder by the camera where the container is scooped from
    tool_holder: PoseConfig
    vial: PoseConfig  # the TCP pose above the vial on the scale where dispensing starts
    scoop_start: PoseConfig  # point A of eqn (1)
    transit_z_m: float = Field(gt=0.0)  # transfers travel at this height between locations


class SafeZone(_Strict):
    """An axis-aligned box the TCP must stay inside; the paper's 'safezone'."""

    x_min_m: float
    x_max_m: float
    y_min_m: float
    y_max_m: float
    z_min_m: float
    z_max_m: float

    @model_validator(mode="after")
    def _ordered(self) -> SafeZone:
        for axis in "xyz":
            lo, hi = getattr(self, f"{axis}_min_m"), getattr(self, f"{axis}_max_m")
            if lo >= hi:
                raise ValueError(f"{axis}_min_m ({lo}) must be below {axis}_max_m ({hi})")
        return self

    def contains(self, x_m: float, y_m: float, z_m: float) -> bool:
        return (
            self.x_min_m <= x_m <= self.x_max_m
            and self.y_min_m <= y_m <= self.y_max_m
            and self.z_min_m <= z_m <= self.z_max_m
        )


class ContainerGeometry(_Strict):
    """The source container at the scoop station: a cylinder whose axis passes through its centre."""

    inner_radius_mm: float = Field(default=23.0, gt=0)
    depth_mm: float = Field(default=40.0, gt=0)
    bottom_z_m: float = 0.05  # inside floor at the scoop station


class Roi(_Strict):
    x: int = Field(ge=0)
    y: int = Field(ge=0)
    w: int = Field(gt=0)
    h: int = Field(gt=0)

    def as_tuple(self) -> tuple[int, int, int, int]:
        return (self.x, self.y, self.w, self.h)


class CameraConfig(_Strict):
    width_px: int = Field(default=640, gt=0)
    height_px: int = Field(default=480, gt=0)
    spoon_roi: Roi = Roi(x=175, y=220, w=90, h=55)  # authors' code, 640×480
    container_roi: Roi = Roi(x=340, y=320, w=50, h=35)

    @model_validator(mode="after")
    def _rois_inside(self) -> CameraConfig:
        for name in ("spoon_roi", "container_roi"):
            roi: Roi = getattr(self, name)
            if roi.x + roi.w > self.width_px or roi.y + roi.h > self.height_px:
                raise ValueError(
                    f"{name} {list(roi.as_tuple())} extends outside the {self.width_px}×{self.height_px} frame"
                )
        return self


class FillConfig(_Strict):
    """Algorithm 1."""

    tau_colour: float = Field(default=30.0, gt=0)  # Euclidean distance in OpenCV 8-bit LAB
    update_interval_s: float = Field(default=2.0, gt=0)  # Δt_update
    samples: int = Field(default=5, ge=1, le=100)  # N
    reduce: Literal["mean", "vote"] = "mean"  # the paper's mean, or the authors' majority vote
    frame_timeout_s: float = Field(default=2.0, gt=0)
    max_frame_retries: int = Field(default=3, ge=0)
    max_reference_spread: float = Field(
        default=12.0, gt=0
    )  # container ROI LAB std above this: low confidence


class ScoopConfig(_Strict):
    """Algorithm 2 lines 1–23 and eqn (1)."""

    pitch_init_deg: float = 40.0
    depth_init_mm: float = 15.0
    length_mm: float = Field(default=25.0, gt=0)
    pitch_step_deg: float = Field(default=5.0, gt=0)  # Δθ
    depth_step_mm: float = Field(default=1.0, gt=0)  # ΔD
    pitch_min_deg: float = 20.0
    pitch_max_deg: float = 60.0
    depth_min_mm: float = 12.0
    depth_max_mm: float = 18.0
    t_empty: float = 16.0  # % fill, Section 3.3
    t_clumps: float = 28.0  # % fill, Section 3.4
    waypoints: int = Field(default=100, ge=3)  # authors' code
    max_attempts: int = Field(default=20, ge=1)
    lift_mm: float = Field(default=40.0, gt=0)  # lift after the stroke, before measuring

    @model_validator(mode="after")
    def _limits(self) -> ScoopConfig:
        if not self.pitch_min_deg <= self.pitch_init_deg <= self.pitch_max_deg:
            raise ValueError("pitch_init_deg must lie within [pitch_min_deg, pitch_max_deg]")
        if not self.depth_min_mm <= self.depth_init_mm <= self.depth_max_mm:
            raise ValueError("depth_init_mm must lie within [depth_min_mm, depth_max_mm]")
        if self.t_empty >= self.t_clumps:
            raise ValueError(f"t_empty ({self.t_empty}) must be below t_clumps ({self.t_clumps})")
        return self


class DispenseConfig(_Strict):
    """Algorithm 2 lines 24–34. The action scaling belongs to the trained model (models/flip_actions.py)."""

    pitch_start_deg: float = Field(default=10.0, ge=0.0, le=45.0)  # θ_dispensing
    pitch_min_deg: float = 0.0
    pitch_max_deg: float = 45.0
    episode_length: int = Field(default=10, ge=1)  # ε_length
    error_threshold_mg: float = Field(default=1.0, gt=0)  # E_threshold
    target_min_mg: float = Field(default=5.0, gt=0)
    target_max_mg: float = Field(default=50.0, gt=0)
    tolerance_mg: float = Field(default=2.0, gt=0)  # a job is 'ok' within this
    settle_timeout_s: float = Field(default=15.0, gt=0)
    policy_model: str = "builtin:flip_random.onnx"  # or a path, or "scripted:proportional"


class VelocityConfig(_Strict):
    """Dynamics factors (velocity, acceleration, jerk) of the authors' code."""

    slow: tuple[float, float, float] = (0.25, 0.15, 0.15)
    fast: tuple[float, float, float] = (0.4, 0.22, 0.35)
    transfer: tuple[float, float, float] = (0.25, 0.13, 0.05)
    dual_threshold_pitch_deg: float = 40.0  # slow when the final scoop pitch is below this
    scoop_stiffness: tuple[float, float, float, float, float, float] = (600, 600, 600, 40, 40, 40)

    @staticmethod
    def factor(values: tuple[float, float, float]) -> DynamicsFactor:
        return DynamicsFactor(*values)


class WatchdogConfig(_Strict):
    """Longest robot time each state may take before it is treated as a fault."""

    load_container_s: float = 120.0
    grasp_tool_s: float = 120.0
    scoop_loop_s: float = 900.0
    transfer_s: float = 120.0
    dispense_s: float = 600.0
    unload_s: float = 180.0
    retreat_s: float = 120.0


class Devices(_Strict):
    arm: ArmSettings = SimArmSettings()
    gripper: GripperSettings = SimGripperSettings()
    scale: ScaleSettings = SimScaleSettings()
    camera: CameraSettings = SimCameraSettings()


class SimConfig(_Strict):
    """Only the simulated lab reads this."""

    seed: int = 0
    speedup: float = Field(default=200.0, gt=0)
    fill_height_mm: float = Field(default=17.0, ge=0)  # powder surface above the container floor
    container_mass_g: float | None = Field(default=None, gt=0)  # overrides fill_height_mm


class DaemonConfig(_Strict):
    """`powderbot daemon` defaults; its command line and POWDERBOT_TOKEN override them."""

    host: str = "127.0.0.1"  # any non-loopback address requires a token
    port: int = Field(default=8765, ge=0, le=65535)
    token: str | None = Field(default=None, min_length=16)  # bearer token every request must carry
    max_body_bytes: int = Field(default=65536, ge=1024, le=16 * 1024 * 1024)


class LabConfig(_Strict):
    name: str = "lab"
    results_db: str = "powderbot-results.sqlite"
    locations: Locations
    safe_zone: SafeZone
    container: ContainerGeometry = ContainerGeometry()
    camera: CameraConfig = CameraConfig()
    fill: FillConfig = FillConfig()
    scoop: ScoopConfig = ScoopConfig()
    dispense: DispenseConfig = DispenseConfig()
    velocity: VelocityConfig = VelocityConfig()
    watchdogs: WatchdogConfig = WatchdogConfig()
    devices: Devices = Devices()
    sim: SimConfig = SimConfig()
    daemon: DaemonConfig = DaemonConfig()

    source: str = Field(default="<memory>", exclude=True)

    @property
    def is_simulated(self) -> bool:
        d = self.devices
        return all(s.driver == "sim" for s in (d.arm, d.gripper, d.scale, d.camera))


DEFAULT_LAB = "sim_lab.toml"


def default_lab_text() -> str:
    return resources.files("powderbot.controller").joinpath("data", DEFAULT_LAB).read_text()


def parse_lab(text: str, source: str) -> LabConfig:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML: {exc}") from None
    try:
        lab = LabConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(source, exc)) from None
    lab.source = source
    return lab


def load_lab(path: Path | str | None = None) -> LabConfig:
    """The lab file at `path`, or the shipped simulated lab."""
    if path is None:
        return parse_lab(default_lab_text(), f"<builtin {DEFAULT_LAB}>")
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise ConfigError(f"{p}: lab file not found") from None
    return parse_lab(text, str(p))
