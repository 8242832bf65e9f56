"""The simulated lab's single source of truth: where things are and how much powder is where.

Only the simulated drivers touch this object. They report what the robot physically did (a path it
executed, a shake, a gripper closing) and the world works out the consequences from the geometry:
a path that dips under the powder surface is a scoop, a pitch change over the vial pours.
All randomness comes from one seed, split into one stream per device so that concurrent tasks
cannot change each other's draws.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from powderbot.drivers.errors import DeviceFault, SafetyViolation
from powderbot.drivers.lab.geometry import LabLayout, PoseConfig
from powderbot.drivers.lab.heightgrid import ContainerGrid
from powderbot.drivers.lab.materials import Material
from powderbot.drivers.protocols import ToolPose
from powderbot.drivers.sim import physics
from powderbot.drivers.sim.bed import Bed

GRASP_TOLERANCE_M = 0.015  # how close the TCP must be to a holder to grasp or release there
VIAL_RADIUS_M = 0.012  # powder tilted out within this radius of the vial axis lands in the vial
# The held tool rings after the arm stops: a damped oscillation of the blade, mostly vertical (the
# spatula and fingers as a cantilever). Assumptions, not measurements: 1 mm right after a move at
# the authors' transfer velocity (0.25), proportional to the velocity factor; a shake by its
# acceleration, as the balance model; 8 Hz, decaying with τ = 0.25 s (an FR3 at rest within ~1 s).
TOOL_VIBRATION_MM = 1.0
TOOL_SHAKE_VIBRATION_MM = 2.0  # after a full 15.4 mm shake at velocity 0.25
TOOL_VIBRATION_HZ = 8.0
TOOL_VIBRATION_TAU_S = 0.25
_REFERENCE_VELOCITY = 0.25
_REFERENCE_SHAKE_M = 0.0154


def container_area_mm2(lab: LabLayout) -> float:
    """The source container's floor area (a flat bed over a cylinder)."""
    return math.pi * lab.container.inner_radius_mm**2


def full_container_mass_g(lab: LabLayout, material: Material, fill_height_mm: float | None = None) -> float:
    """What a freshly filled container of `material` holds: `[sim] container_mass_g`, else the fill height's."""
    if fill_height_mm is None and lab.sim.container_mass_g is not None:
        return lab.sim.container_mass_g
    height = lab.sim.fill_height_mm if fill_height_mm is None else fill_height_mm
    return height * container_area_mm2(lab) * material.density_mg_per_mm3 / 1000.0


class Place(Enum):
    HOLDER = "holder"
    STATION = "station"
    GRIPPER = "gripper"
    LOST = "lost"


@dataclass(frozen=True)
class ArmMotion:
    """The arm's latest motion as the bench felt it: what the balance's vibration decays from."""

    kind: str  # "move" or "shake"
    ended_at_s: float
    velocity: float  # dynamics velocity factor
    amplitude_m: float  # shake amplitude (0 for a move)
    tcp: ToolPose  # where the arm stopped


@dataclass
class WorldEvent:
    """What the world noticed, for logs and tests (never read by the controller)."""

    kind: str
    time_s: float
    detail: dict[str, float | str] = field(default_factory=dict)


# Told of every release as it lands: (mass_mg, time_s, tilt_deg, into "vial" | "container" | "spilled").
# The simulated microphone is one (issue 17): what it hears follows what the world lets fall.
ReleaseListener = Callable[[float, float, float, str], None]


class PowderWorld:
    """Container, spatula, vial and scale pan of the simulated lab."""

    def __init__(
        self,
        lab: LabLayout,
        material: Material,
        seed: int = 0,
        *,
        fill_height_mm: float | None = None,
        container_mass_g: float | None = None,
        physics_params: physics.DispenseParams = physics.DEFAULT_DISPENSE_PARAMS,
    ) -> None:
        self.lab = lab
        self.physics_params = physics_params  # the world's uncertain constants (nominal or a held-out world)
        self.material = material
        self.seed = seed
        streams = np.random.SeedSequence(seed).spawn(4)
        self.scoop_rng, self.dispense_rng, self.scale_rng, self.camera_rng = (np.random.default_rng(s) for s in streams)
        self.container_area_mm2 = container_area_mm2(lab)
        if container_mass_g is None:
            container_mass_g = full_container_mass_g(lab, material, fill_height_mm)
        self.container_mass_mg = container_mass_g * 1000.0
        self.container_place = Place.HOLDER
        self.tool_place = Place.HOLDER
        self.gripper_closed = False
        self.tcp = lab.locations.home.pose()
        self.spoon = physics.SpoonLoad()
        self.dispenser = physics.DispenseModel(material, self.spoon, 0.0, self.dispense_rng, physics_params)
        self.vial_mg = 0.0
        self.vial_masses_mg: dict[int, float] = {}  # per vial of `locations.vials`
        self.spilled_mg = 0.0
        self.pan_changed_at_s = -1e9
        # Every load change on the pan (time, mass added): a balance's response follows each step.
        self.pan_steps: list[tuple[float, float]] = []
        self.last_motion: ArmMotion | None = None
        self.events: list[WorldEvent] = []
        self.release_listeners: list[ReleaseListener] = []
        self.bed: Bed | None = None  # a carved height field instead of the flat bed (`use_bed`)

    def use_bed(self) -> Bed:
        """From now on keep the container's powder as a height field that each stroke carves
        (`drivers/sim/bed.py`): the scoop planner of issue 16 needs a bed that remembers its scoops.
        Starts level with what the container holds; the scoop's mass then follows the bed."""
        if self.bed is None:
            c = self.lab.container
            grid = ContainerGrid(c.inner_radius_mm, c.depth_mm)
            self.bed = Bed.of_volume(grid, self.container_mass_mg / self.material.density_mg_per_mm3)
            self.container_mass_mg = self.bed.mass_mg(self.material)
        return self.bed

    # --- geometry -------------------------------------------------------------------------------
    def surface_height_mm(self) -> float:
        """Powder surface above the container floor (a flat bed: scoops are small against it; with
        `use_bed`, the bed's mean height)."""
        if self.bed is not None:
            return self.bed.mean_height_mm()
        volume = self.container_mass_mg / self.material.density_mg_per_mm3
        return volume / self.container_area_mm2

    def _station_axis(self) -> tuple[float, float]:
        station = self.lab.locations.scoop_station
        return station.x_m, station.y_m

    def surface_z_m(self) -> float:
        return self.lab.container.bottom_z_m + self.surface_height_mm() / 1000.0

    def _near(self, pose: ToolPose, target: PoseConfig) -> bool:
        return math.dist(pose.position(), (target.x_m, target.y_m, target.z_m)) <= GRASP_TOLERANCE_M

    def check_path(self, poses: list[ToolPose]) -> None:
        """Refuse a path that would drive the held spatula into the container's wall or floor."""
        if self.tool_place is not Place.GRIPPER or self.container_place is not Place.STATION:
            return
        geometry = self.lab.container
        cx, cy = self._station_axis()
        rim_z = geometry.bottom_z_m + geometry.depth_mm / 1000.0
        half_blade = physics.BLADE_LENGTH_MM / 2000.0
        for i, pose in enumerate(poses):
            if pose.z_m >= rim_z:
                continue
            radial = math.hypot(pose.x_m - cx, pose.y_m - cy)
            if radial + half_blade > geometry.inner_radius_mm / 1000.0:
                raise SafetyViolation(
                    "sim arm",
                    f"waypoint {i} at ({pose.x_m:.4f}, {pose.y_m:.4f}, {pose.z_m:.4f}) m would drive the "
                    f"spatula into the container wall ({radial * 1000:.1f} mm from the axis, "
                    f"inner radius {geometry.inner_radius_mm:.1f} mm)",
                )
            if pose.z_m < geometry.bottom_z_m + 0.001:
                raise SafetyViolation(
                    "sim arm",
                    f"waypoint {i} at z = {pose.z_m:.4f} m would hit the container floor "
                    f"(floor at {geometry.bottom_z_m:.4f} m)",
                )

    def tool_vibration_mm(self, t_s: float) -> tuple[float, float, float]:
        """Displacement (x, y, z mm) of the held blade from its commanded pose at `t_s`: the ringing
        left by the arm's last motion (`last_motion`), decaying as e^(−t/τ)."""
        motion = self.last_motion
        if motion is None or self.tool_place is not Place.GRIPPER or t_s < motion.ended_at_s:
            return (0.0, 0.0, 0.0)
        if motion.kind == "shake":
            amplitude = (
                TOOL_SHAKE_VIBRATION_MM
                * (motion.amplitude_m / _REFERENCE_SHAKE_M)
                * (motion.velocity / _REFERENCE_VELOCITY) ** 2
            )
        else:
            amplitude = TOOL_VIBRATION_MM * motion.velocity / _REFERENCE_VELOCITY
        dt = t_s - motion.ended_at_s
        a = amplitude * math.exp(-dt / TOOL_VIBRATION_TAU_S) * math.cos(2.0 * math.pi * TOOL_VIBRATION_HZ * dt)
        return (0.35 * a, 0.0, a)

    # --- what the robot did ---------------------------------------------------------------------
    def on_path(self, poses: list[ToolPose], velocity: float, now_s: float) -> None:
        """Apply the consequences of an executed path, waypoint by waypoint.

        While the blade is under the powder surface it is scooping; the load forms as it leaves
        the bed (at the stroke's pitch, which the scoop model already accounts for). Any other
        pitch change of a loaded spatula tilts it, and what falls lands where the spatula is.
        """
        if not poses:
            return
        self.last_motion = ArmMotion("move", now_s, velocity, 0.0, poses[-1])
        if self.tool_place is not Place.GRIPPER:
            self.tcp = poses[-1]
            return
        stroke_poses: list[ToolPose] = []
        for pose in poses:
            if self._in_bed(pose):
                stroke_poses.append(pose)
                continue
            if stroke_poses:
                self._scoop(self._stroke(stroke_poses), now_s, stroke_poses)
                self.dispenser.tilt_deg = stroke_poses[-1].pitch_deg
                stroke_poses = []
            if abs(pose.pitch_deg - self.dispenser.tilt_deg) > 1e-9:
                released = self.dispenser.tilt_to(pose.pitch_deg, velocity)
                self._land(released, pose, now_s, "tilt")
        if stroke_poses:  # the path ended in the bed: the blade is still buried
            self._scoop(self._stroke(stroke_poses), now_s, stroke_poses)
            self.dispenser.tilt_deg = stroke_poses[-1].pitch_deg
        self.tcp = poses[-1]

    def on_shake(self, amplitude_m: float, velocity: float, now_s: float) -> None:
        self.last_motion = ArmMotion("shake", now_s, velocity, amplitude_m, self.tcp)
        if self.tool_place is not Place.GRIPPER:
            return
        released = self.dispenser.shake(amplitude_m * 1000.0, velocity)
        self._land(released, self.tcp, now_s, "shake")

    def _in_bed(self, pose: ToolPose) -> bool:
        if self.container_place is not Place.STATION:
            return False
        cx, cy = self._station_axis()
        inside = math.hypot(pose.x_m - cx, pose.y_m - cy) <= self.lab.container.inner_radius_mm / 1000.0
        if inside and self.bed is not None:
            local_mm = float(self.bed.height_at_mm((pose.x_m - cx) * 1000.0, (pose.y_m - cy) * 1000.0))
            return pose.z_m < self.lab.container.bottom_z_m + local_mm / 1000.0
        return inside and pose.z_m < self.surface_z_m()

    def _stroke(self, under: list[ToolPose]) -> physics.StrokeGeometry:
        xs = [p.x_m for p in under]
        ys = [p.y_m for p in under]
        chord_m = math.hypot(max(xs) - min(xs), max(ys) - min(ys))
        penetration_m = self.surface_z_m() - min(p.z_m for p in under)
        pitch = float(np.mean([p.pitch_deg for p in under]))
        return physics.StrokeGeometry(pitch, penetration_m * 1000.0, chord_m * 1000.0)

    def _scoop(self, stroke: physics.StrokeGeometry, now_s: float, poses: list[ToolPose]) -> None:
        # Whatever was on the blade goes back into the bed before the new stroke loads it.
        self.container_mass_mg += self.spoon.mass_mg(self.material)
        if self.bed is not None:
            stroke, load = self._scoop_bed(poses)
        else:
            load = physics.scoop(self.material, stroke, self.scoop_rng, self.physics_params)
        taken = min(load.mass_mg(self.material), self.container_mass_mg)
        if taken < load.mass_mg(self.material):  # the bed ran out
            load = physics.SpoonLoad(taken / self.material.density_mg_per_mm3, [])
        self.container_mass_mg -= taken
        self.spoon.powder_mm3, self.spoon.lumps_mg = load.powder_mm3, load.lumps_mg
        self.events.append(
            WorldEvent(
                "scoop",
                now_s,
                {
                    "pitch_deg": stroke.pitch_deg,
                    "penetration_mm": stroke.penetration_mm,
                    "chord_mm": stroke.chord_mm,
                    "mass_mg": taken,
                    "lumps": float(len(load.lumps_mg)),
                },
            )
        )

    def _scoop_bed(self, poses: list[ToolPose]) -> tuple[physics.StrokeGeometry, physics.SpoonLoad]:
        """The stroke on the carved bed: the old load falls back where the blade entered, then the
        executed path (container frame) carves; the container's mass is the bed's."""
        assert self.bed is not None
        cx, cy = self._station_axis()
        floor_m = self.lab.container.bottom_z_m
        path = np.array([[(p.x_m - cx) * 1000.0, (p.y_m - cy) * 1000.0, (p.z_m - floor_m) * 1000.0] for p in poses])
        aor = self.material.angle_of_repose_deg
        self.bed.deposit(self.spoon.volume_mm3(self.material), float(path[0, 0]), float(path[0, 1]), aor)
        pitch = float(np.mean([p.pitch_deg for p in poses]))
        result = self.bed.scoop(path, pitch, self.material, self.scoop_rng, self.physics_params)
        self.container_mass_mg = self.bed.mass_mg(self.material) + result.load.mass_mg(self.material)
        return result.stroke, result.load

    def _land(self, released_mg: float, pose: ToolPose, now_s: float, how: str) -> None:
        """Powder that leaves the spatula falls into the vial, back into the container, or is spilled."""
        if released_mg <= 0.0:
            return
        cx, cy = self._station_axis()
        hit = [
            i
            for i, v in enumerate(self.lab.locations.vials)
            if math.hypot(pose.x_m - v.x_m, pose.y_m - v.y_m) <= VIAL_RADIUS_M
        ]
        if hit:
            self.vial_mg += released_mg  # everything on the balance pan (the rack's vials)
            self.vial_masses_mg[hit[0]] = self.vial_masses_mg.get(hit[0], 0.0) + released_mg
            self.pan_changed_at_s = now_s
            self.pan_steps.append((now_s, released_mg))
            where = "vial"
        elif self.container_place is Place.STATION and math.hypot(pose.x_m - cx, pose.y_m - cy) <= (
            self.lab.container.inner_radius_mm / 1000.0
        ):
            self.container_mass_mg += released_mg
            if self.bed is not None:
                volume = released_mg / self.material.density_mg_per_mm3
                x_mm, y_mm = (pose.x_m - cx) * 1000.0, (pose.y_m - cy) * 1000.0
                self.bed.deposit(volume, x_mm, y_mm, self.material.angle_of_repose_deg)
            where = "container"
        else:
            self.spilled_mg += released_mg
            where = "spilled"
        self.events.append(WorldEvent(how, now_s, {"released_mg": released_mg, "into": where}))
        for listener in self.release_listeners:
            listener(released_mg, now_s, self.dispenser.tilt_deg, where)

    def on_gripper_close(self) -> bool:
        """Close the fingers; return whether they closed on something."""
        self.gripper_closed = True
        locations = self.lab.locations
        if self.tool_place is Place.HOLDER and self._near(self.tcp, locations.tool_holder):
            self.tool_place = Place.GRIPPER
            self.dispenser.tilt_deg = self.tcp.pitch_deg
            return True
        for place, location in (
            (Place.HOLDER, locations.container_holder),
            (Place.STATION, locations.scoop_station),
        ):
            if self.container_place is place and self._near(self.tcp, location):
                self.container_place = Place.GRIPPER
                return True
        return False

    def on_gripper_open(self) -> None:
        self.gripper_closed = False
        locations = self.lab.locations
        if self.tool_place is Place.GRIPPER:
            if not self._near(self.tcp, locations.tool_holder):
                raise DeviceFault("sim gripper", "refusing to release the spatula away from its holder")
            self.tool_place = Place.HOLDER
            # Powder left on a parked spatula is brushed back into the container by the operator.
            self.spilled_mg += self.spoon.mass_mg(self.material)
            self.spoon.powder_mm3, self.spoon.lumps_mg = 0.0, []
        elif self.container_place is Place.GRIPPER:
            if self._near(self.tcp, locations.scoop_station):
                self.container_place = Place.STATION
            elif self._near(self.tcp, locations.container_holder):
                self.container_place = Place.HOLDER
            else:
                raise DeviceFault("sim gripper", "refusing to release the container away from a holder")

    @property
    def holding(self) -> bool:
        return Place.GRIPPER in (self.tool_place, self.container_place)

    def spoon_visible(self) -> bool:
        """The fixed camera sees the blade when it is held just above the container at the station."""
        if self.tool_place is not Place.GRIPPER or self.container_place is not Place.STATION:
            return False
        cx, cy = self._station_axis()
        rim_z = self.lab.container.bottom_z_m + self.lab.container.depth_mm / 1000.0
        horizontal = math.hypot(self.tcp.x_m - cx, self.tcp.y_m - cy)
        return horizontal <= 0.06 and rim_z - 0.01 <= self.tcp.z_m <= rim_z + 0.10

    def spoon_volume_mm3(self) -> float:
        return self.spoon.volume_mm3(self.material)
