"""The lab's physical layout as validated records: poses, safe zone, container, camera, devices.

These are the parts of the lab file that drivers and the simulated lab need; the controller's
`LabConfig` extends `LabLayout` with the procedure's parameters. Errors name the field.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, model_validator

from powderbot.drivers.protocols import ToolPose
from powderbot.drivers.settings import (
    ArmSettings,
    CameraSettings,
    GripperSettings,
    MicrophoneSettings,
    ScaleSettings,
    SimArmSettings,
    SimCameraSettings,
    SimGripperSettings,
    SimMicrophoneSettings,
    SimScaleSettings,
)


class Strict(BaseModel):
    """A record that rejects unknown keys, so a typo in the lab file is an error, not a default."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)  # NaN or inf is never a lab value


ANGLE = Field(default=0.0, ge=-360.0, le=360.0)
METRES = Field(ge=-5.0, le=5.0)  # an FR3 reaches ~0.9 m; anything beyond 5 m is a unit mistake


class PoseConfig(Strict):
    x_m: float = METRES
    y_m: float = METRES
    z_m: float = METRES
    roll_deg: float = ANGLE
    pitch_deg: float = ANGLE
    yaw_deg: float = ANGLE

    def pose(self) -> ToolPose:
        return ToolPose(self.x_m, self.y_m, self.z_m, self.roll_deg, self.pitch_deg, self.yaw_deg)


class Locations(Strict):
    """Registered coordinates (robot base frame, metres) of what the robot visits."""

    home: PoseConfig
    container_holder: PoseConfig  # where the source container waits
    scoop_station: PoseConfig  # the holder by the camera where the container is scooped from
    tool_holder: PoseConfig
    vial: PoseConfig  # the TCP pose above the vial on the scale where dispensing starts
    scoop_start: PoseConfig  # point A of eqn (1)
    transit_z_m: float = Field(gt=0.0, le=5.0)  # transfers travel at this height between locations
    # Batch jobs: the vials of a rack on the same balance pan, in dosing order (default: `vial` alone).
    vials: list[PoseConfig] = Field(default_factory=list, max_length=96)  # a 96-well plate at most

    @model_validator(mode="after")
    def _vials_default(self) -> Locations:
        if not self.vials:
            self.vials = [self.vial]
        return self

    def named(self) -> dict[str, PoseConfig]:
        """Every registered pose by its lab-file name."""
        return {name: getattr(self, name) for name in LOCATION_NAMES}


LOCATION_NAMES = ("home", "container_holder", "scoop_station", "tool_holder", "vial", "scoop_start")


class SafeZone(Strict):
    """An axis-aligned box the TCP must stay inside; the paper's 'safezone'."""

    x_min_m: float = METRES
    x_max_m: float = METRES
    y_min_m: float = METRES
    y_max_m: float = METRES
    z_min_m: float = METRES
    z_max_m: float = METRES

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


class ContainerGeometry(Strict):
    """The source container at the scoop station: a cylinder whose axis passes through its centre."""

    inner_radius_mm: float = Field(default=23.0, gt=0, le=200)
    depth_mm: float = Field(default=40.0, gt=0, le=300)
    bottom_z_m: float = Field(default=0.05, ge=-5.0, le=5.0)  # inside floor at the scoop station


MAX_PX = 10_000  # no camera frame the lab uses is wider or taller


class Roi(Strict):
    x: int = Field(ge=0, le=MAX_PX)
    y: int = Field(ge=0, le=MAX_PX)
    w: int = Field(gt=0, le=MAX_PX)
    h: int = Field(gt=0, le=MAX_PX)

    def as_tuple(self) -> tuple[int, int, int, int]:
        return (self.x, self.y, self.w, self.h)


class CameraConfig(Strict):
    width_px: int = Field(default=640, gt=0, le=MAX_PX)
    height_px: int = Field(default=480, gt=0, le=MAX_PX)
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


class DevicesConfig(Strict):
    """Which driver each device uses, with its settings (`driver = "sim"` is the simulated lab)."""

    arm: ArmSettings = SimArmSettings()
    gripper: GripperSettings = SimGripperSettings()
    scale: ScaleSettings = SimScaleSettings()
    camera: CameraSettings = SimCameraSettings()
    microphone: MicrophoneSettings = SimMicrophoneSettings()  # contact microphone on the spatula holder (issue 17)


class SimConfig(Strict):
    """Only the simulated lab reads this."""

    seed: int = Field(default=0, ge=0, lt=2**32)
    speedup: float = Field(default=50.0, ge=0.1, le=100_000.0)  # below 0.1 a job would take days
    fill_height_mm: float = Field(default=17.0, ge=0, le=300)  # powder surface above the container floor
    container_mass_g: float | None = Field(default=None, gt=0, le=1000)  # overrides fill_height_mm


class LabLayout(Strict):
    """Where everything is and which devices are there: what a driver may know of the lab."""

    locations: Locations
    safe_zone: SafeZone
    container: ContainerGeometry = ContainerGeometry()
    camera: CameraConfig = CameraConfig()
    devices: DevicesConfig = DevicesConfig()
    sim: SimConfig = SimConfig()

    @model_validator(mode="after")
    def _locations_safe_and_reachable(self) -> LabLayout:
        """Before anything moves: every location (and the transit height) inside the safe zone,
        and every location within the FR3's reach from its ready pose."""
        problems = location_problems(self)
        if problems:
            raise ValueError("; ".join(problems))
        return self

    @model_validator(mode="after")
    def _powder_fits_its_container(self) -> LabLayout:
        if self.sim.fill_height_mm > self.container.depth_mm:
            raise ValueError(
                f"sim.fill_height_mm ({self.sim.fill_height_mm} mm) is above the container's rim "
                f"(container.depth_mm {self.container.depth_mm} mm)"
            )
        return self

    @property
    def is_simulated(self) -> bool:
        d = self.devices
        return all(s.driver == "sim" for s in (d.arm, d.gripper, d.scale, d.camera))


def location_problems(layout: LabLayout) -> list[str]:
    """What is wrong with the registered locations: outside the safe zone, or out of reach."""
    from powderbot.drivers.kinematics import READY_Q, Fr3Kinematics, tool_transform
    from powderbot.drivers.settings import FrankyArmSettings

    zone = layout.safe_zone
    problems = []
    loc = layout.locations
    if not zone.z_min_m <= loc.transit_z_m <= zone.z_max_m:
        problems.append(
            f"locations.transit_z_m = {loc.transit_z_m} m is outside the safe zone's z range "
            f"[{zone.z_min_m}, {zone.z_max_m}]"
        )
    arm = layout.devices.arm
    tcp = tool_transform(arm.tcp_offset_m, arm.tcp_flange_yaw_deg) if isinstance(arm, FrankyArmSettings) else None
    kinematics = Fr3Kinematics(tcp)
    named = loc.named()
    rack = loc.vials if len(loc.vials) != 1 or loc.vials[0] != loc.vial else []  # the default is `vial` itself
    named.update({f"vials[{i}]": pose for i, pose in enumerate(rack)})
    for name, pose in named.items():
        p = pose.pose()
        if not zone.contains(p.x_m, p.y_m, p.z_m):
            problems.append(
                f"locations.{name} ({p.x_m}, {p.y_m}, {p.z_m}) m is outside the safe zone "
                f"x [{zone.x_min_m}, {zone.x_max_m}], y [{zone.y_min_m}, {zone.y_max_m}], "
                f"z [{zone.z_min_m}, {zone.z_max_m}]"
            )
        elif kinematics.inverse(p, READY_Q) is None:
            problems.append(f"locations.{name} ({p.x_m}, {p.y_m}, {p.z_m}) m is out of the FR3's reach")
    return problems
