"""Motion primitives as waypoint lists: the parabolic scoop of eqn (1) and safe transfers.

Pure functions of registered coordinates and parameters; nothing here moves the robot. Every path
is checked against the safe zone here, before it reaches a driver (which checks reach again).
"""

from __future__ import annotations

import math

from powderbot.drivers.errors import SafetyViolation
from powderbot.drivers.lab.geometry import ContainerGeometry, PoseConfig, SafeZone
from powderbot.drivers.protocols import ToolPose, Waypoint

MIN_SPEED_SCALE = 0.1  # the sin profile starts and ends at this fraction, never at a standstill


def scoop_path(
    start: ToolPose,
    pitch_deg: float,
    depth_mm: float,
    length_mm: float,
    n_waypoints: int = 100,
) -> list[Waypoint]:
    """Eqn (1): x = A_x + tL, y = A_y, z = A_z − 4D·t(1 − t), at constant pitch θ, t ∈ [0, 1].

    Speed follows the authors' profile v = v_max·sin(π t) (floored so the ends still move).
    """
    if n_waypoints < 3:
        raise ValueError(f"a scoop needs at least 3 waypoints, got {n_waypoints}")
    length_m, depth_m = length_mm / 1000.0, depth_mm / 1000.0
    path = []
    for i in range(n_waypoints):
        t = i / (n_waypoints - 1)
        pose = ToolPose(
            start.x_m + t * length_m,
            start.y_m,
            start.z_m - 4.0 * depth_m * t * (1.0 - t),
            start.roll_deg,
            pitch_deg,
            start.yaw_deg,
        )
        path.append(Waypoint(pose, max(MIN_SPEED_SCALE, math.sin(math.pi * t))))
    return path


def scoop_approach(start: ToolPose, pitch_deg: float, clearance_mm: float = 30.0) -> list[Waypoint]:
    """Above point A at the scoop pitch, then down onto A."""
    above = ToolPose(
        start.x_m, start.y_m, start.z_m + clearance_mm / 1000.0, start.roll_deg, pitch_deg, start.yaw_deg
    )
    return [Waypoint(above), Waypoint(above.with_position(start.x_m, start.y_m, start.z_m))]


def scoop_lift(end: ToolPose, lift_mm: float, steps: int = 5) -> list[Waypoint]:
    """Rise out of the bed while levelling the blade, to where the camera sees it."""
    path = []
    for i in range(1, steps + 1):
        f = i / steps
        path.append(
            Waypoint(
                ToolPose(
                    end.x_m,
                    end.y_m,
                    end.z_m + f * lift_mm / 1000.0,
                    end.roll_deg,
                    end.pitch_deg * (1.0 - f),
                    end.yaw_deg,
                ),
                0.5,
            )
        )
    return path


def transfer_path(start: ToolPose, goal: ToolPose, transit_z_m: float) -> list[Waypoint]:
    """Up to the transit height, across, and down: the registered safe way between two locations."""
    z = max(transit_z_m, start.z_m, goal.z_m)
    up = start.with_position(start.x_m, start.y_m, z)
    across = ToolPose(goal.x_m, goal.y_m, z, goal.roll_deg, start.pitch_deg, goal.yaw_deg)
    level = across.with_pitch(goal.pitch_deg)
    path = [Waypoint(up), Waypoint(across), Waypoint(level), Waypoint(goal)]
    return [w for i, w in enumerate(path) if i == 0 or w.pose != path[i - 1].pose]


def approach(location: PoseConfig, clearance_m: float) -> ToolPose:
    pose = location.pose()
    return pose.with_position(pose.x_m, pose.y_m, pose.z_m + clearance_m)


def check_safe_zone(waypoints: list[Waypoint], zone: SafeZone, what: str) -> None:
    """Refuse the whole path if any waypoint leaves the safe zone; names the waypoint."""
    for i, w in enumerate(waypoints):
        p = w.pose
        if not all(math.isfinite(v) for v in (*p.position(), p.pitch_deg)):
            raise SafetyViolation("controller", f"{what}: waypoint {i} has a non-finite coordinate")
        if not zone.contains(*p.position()):
            raise SafetyViolation(
                "controller",
                f"{what}: waypoint {i} at ({p.x_m:.4f}, {p.y_m:.4f}, {p.z_m:.4f}) m is outside the safe zone "
                f"x [{zone.x_min_m}, {zone.x_max_m}], y [{zone.y_min_m}, {zone.y_max_m}], "
                f"z [{zone.z_min_m}, {zone.z_max_m}]",
            )


# Half the blade for the wall check: the measured spatula's 11.5 mm outline plus a 0.25 mm margin.
BLADE_WALL_HALF_LENGTH_M = 0.006


def check_scoop_in_container(
    waypoints: list[Waypoint],
    geometry: ContainerGeometry,
    axis_xy_m: tuple[float, float],
    blade_half_length_m: float = BLADE_WALL_HALF_LENGTH_M,
) -> None:
    """Refuse a scoop whose blade would leave the container below its rim or touch the floor."""
    rim_z = geometry.bottom_z_m + geometry.depth_mm / 1000.0
    radius_m = geometry.inner_radius_mm / 1000.0
    for i, w in enumerate(waypoints):
        p = w.pose
        if p.z_m >= rim_z:
            continue
        radial = math.hypot(p.x_m - axis_xy_m[0], p.y_m - axis_xy_m[1])
        if radial + blade_half_length_m > radius_m:
            raise SafetyViolation(
                "controller",
                f"scoop waypoint {i} is {radial * 1000:.1f} mm from the container axis below the rim; "
                f"the blade would hit the wall (inner radius {geometry.inner_radius_mm} mm)",
            )
        if p.z_m < geometry.bottom_z_m + 0.001:
            raise SafetyViolation(
                "controller",
                f"scoop waypoint {i} at z = {p.z_m:.4f} m would hit the container floor at {geometry.bottom_z_m} m",
            )
