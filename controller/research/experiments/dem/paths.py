"""Tool motion as DEM segments: the controller's own eqn (1) path (and lift) turned into
piecewise-constant mesh velocities and rotations about the TCP.

Why: the DEM must scoop along exactly the path the robot is sent, so the waypoints come from
`powderbot.controller.motions` and only the timing (v = v_max · speed_scale) is added here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from powderbot.controller.motions import scoop_lift, scoop_path
from powderbot.drivers.protocols import ToolPose, Waypoint


@dataclass(frozen=True)
class Segment:
    """Translate by `delta_m` and/or rotate the tool by `dpitch_deg` about the TCP, over `duration_s`."""

    duration_s: float
    delta_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    dpitch_deg: float = 0.0


@dataclass(frozen=True)
class ScoopGeometry:
    """Container and stroke placement in the DEM frame (container axis at x = y = 0, floor z = 0)."""

    inner_radius_mm: float = 23.0
    depth_mm: float = 40.0
    fill_height_mm: float = 17.0
    start_above_surface_mm: float = 3.0  # point A above the powder (sim_lab.toml [locations])
    lift_mm: float = 40.0  # lab config default (scoop.lift_mm)
    approach_clearance_mm: float = 8.0  # start this far above A, clear of the bed at any pitch
    n_waypoints: int = 100

    def start_pose(self, pitch_deg: float, length_mm: float) -> ToolPose:
        """Point A: stroke centred on the axis, A_z = fill + 3 mm (as the lab file places it)."""
        return ToolPose(-length_mm / 2000.0, 0.0, (self.fill_height_mm + self.start_above_surface_mm) / 1000.0,
                        0.0, pitch_deg, 0.0)


def segments_from_waypoints(waypoints: list[Waypoint], start: ToolPose, v_max_m_s: float,
                            omega_deg_s: float = 90.0) -> list[Segment]:
    """Consecutive waypoints -> segments at speed v_max·(mean speed_scale of the two ends)."""
    out: list[Segment] = []
    prev, prev_scale = start, waypoints[0].speed_scale
    for w in waypoints:
        p = w.pose
        d = (p.x_m - prev.x_m, p.y_m - prev.y_m, p.z_m - prev.z_m)
        dist = math.sqrt(sum(c * c for c in d))
        dpitch = p.pitch_deg - prev.pitch_deg
        v = v_max_m_s * 0.5 * (w.speed_scale + prev_scale)
        if abs(dpitch) > 1e-9:
            out.append(Segment(abs(dpitch) / omega_deg_s, dpitch_deg=dpitch))
        if dist > 1e-12:
            out.append(Segment(dist / v, delta_m=d))
        prev, prev_scale = p, w.speed_scale
    return out


def scoop_segments(geom: ScoopGeometry, pitch_deg: float, depth_mm: float, length_mm: float,
                   v_max_m_s: float) -> tuple[ToolPose, list[Segment], list[Segment], ToolPose]:
    """(pose the spatula is created at, stroke segments incl. the approach, lift segments, final pose)."""
    a = geom.start_pose(pitch_deg, length_mm)
    above = a.with_position(a.x_m, a.y_m, a.z_m + geom.approach_clearance_mm / 1000.0)
    path = scoop_path(a, pitch_deg, depth_mm, length_mm, geom.n_waypoints)
    approach = [Segment(geom.approach_clearance_mm / 1000.0 / (0.5 * v_max_m_s), delta_m=(0.0, 0.0, a.z_m - above.z_m))]
    stroke = approach + segments_from_waypoints(path, a, v_max_m_s)
    lift_wps = scoop_lift(path[-1].pose, geom.lift_mm)
    lift = segments_from_waypoints(lift_wps, path[-1].pose, v_max_m_s)
    return above, stroke, lift, lift_wps[-1].pose


def apply(pose: ToolPose, seg: Segment) -> ToolPose:
    """Where a segment leaves the TCP (used to place the bowl region and rotation origins)."""
    dx, dy, dz = seg.delta_m
    return ToolPose(pose.x_m + dx, pose.y_m + dy, pose.z_m + dz, pose.roll_deg, pose.pitch_deg + seg.dpitch_deg,
                    pose.yaw_deg)
