"""The check every arm path passes before anything moves: safe-zone box, reach and joint limits.

franky-sim (and a robot with wide Desk limits) will happily drive the spatula into the table, so a
path is refused as a whole, naming the first offending waypoint, the pose and why.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from powderbot.drivers.errors import SafetyViolation
from powderbot.drivers.kinematics import (
    Fr3Kinematics,
    JointVector,
    matrix_to_pose,
    pose_to_matrix,
    rotation_error,
)
from powderbot.drivers.lab.geometry import SafeZone
from powderbot.drivers.protocols import ToolPose, Waypoint


class PathViolation(SafetyViolation):
    """A `SafetyViolation` that also carries the offending waypoint's index, pose and reason."""

    def __init__(self, device: str, index: int, pose: ToolPose, reason: str) -> None:
        super().__init__(device, f"waypoint {index} {format_pose(pose)}: {reason}")
        self.index = index
        self.pose = pose
        self.reason = reason


def format_pose(pose: ToolPose) -> str:
    return (
        f"(x={pose.x_m:.4f} m, y={pose.y_m:.4f} m, z={pose.z_m:.4f} m, roll={pose.roll_deg:.1f}°, "
        f"pitch={pose.pitch_deg:.1f}°, yaw={pose.yaw_deg:.1f}°)"
    )


def zone_violation(pose: ToolPose, zone: SafeZone) -> str | None:
    """Why `pose` lies outside `zone` (every axis that does), or None when inside."""
    problems = []
    for axis, value in zip("xyz", pose.position(), strict=True):
        lo, hi = getattr(zone, f"{axis}_min_m"), getattr(zone, f"{axis}_max_m")
        if value < lo:
            problems.append(f"{axis}={value:.4f} m below {axis}_min_m={lo}")
        elif value > hi:
            problems.append(f"{axis}={value:.4f} m above {axis}_max_m={hi}")
    return "outside the safe zone: " + ", ".join(problems) if problems else None


def _rodrigues(rotvec: np.ndarray) -> np.ndarray:
    angle = float(np.linalg.norm(rotvec))
    if angle < 1e-12:
        return np.eye(3)
    k = rotvec / angle
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    out: np.ndarray = np.eye(3) + math.sin(angle) * kx + (1.0 - math.cos(angle)) * (kx @ kx)
    return out


def _segment(start: np.ndarray, end: np.ndarray, max_step_m: float, max_step_rad: float) -> list[np.ndarray]:
    """Intermediate transforms between two poses (straight line, shortest rotation), end included."""
    rotvec = rotation_error(end[:3, :3], start[:3, :3])
    dist = float(np.linalg.norm(end[:3, 3] - start[:3, 3]))
    n = max(1, math.ceil(max(dist / max_step_m, float(np.linalg.norm(rotvec)) / max_step_rad)))
    out = []
    for i in range(1, n + 1):
        s = i / n
        t = np.eye(4)
        t[:3, :3] = _rodrigues(s * rotvec) @ start[:3, :3]
        t[:3, 3] = start[:3, 3] + s * (end[:3, 3] - start[:3, 3])
        out.append(t)
    return out


def _unreachable_reason(kin: Fr3Kinematics, target: np.ndarray, seed: np.ndarray) -> str:
    result = kin.solve(target, seed)
    limits = result.joints_at_limit(kin.q_min, kin.q_max, tol_rad=0.02)
    why = (
        f"out of reach (best IK residual {result.position_error_m * 1e3:.1f} mm, "
        f"{math.degrees(result.orientation_error_rad):.1f}°)"
    )
    if limits:
        why += f"; joint(s) {', '.join(map(str, limits))} at their limits"
    return why


def check_path(
    waypoints: Sequence[Waypoint | ToolPose],
    safe_zone: SafeZone,
    kinematics: Fr3Kinematics,
    seed_q: JointVector,
    *,
    device: str = "arm",
    max_step_m: float = 0.05,
    max_step_deg: float = 10.0,
) -> list[np.ndarray]:
    """Joint positions (one 7-vector per waypoint) of a path that is safe to send, else raise.

    Every waypoint must lie inside the safe-zone box (the box is convex, so straight segments
    between them stay inside) and the path — sampled every `max_step_m` / `max_step_deg` from the
    pose at `seed_q` — must be reachable within the joint limits, each IK seeded from the last.
    Raises `PathViolation` (a `SafetyViolation`) for the first bad waypoint; nothing is sent.
    """
    poses = [w.pose if isinstance(w, Waypoint) else w for w in waypoints]
    if not poses:
        raise SafetyViolation(device, "empty path")
    for i, pose in enumerate(poses):
        values = (*pose.position(), pose.roll_deg, pose.pitch_deg, pose.yaw_deg)
        if not all(math.isfinite(v) for v in values):
            raise PathViolation(device, i, pose, "non-finite coordinate")
        reason = zone_violation(pose, safe_zone)
        if reason is not None:
            raise PathViolation(device, i, pose, reason)

    q = np.asarray(seed_q, dtype=float)
    current = kinematics.forward(q)
    max_step_rad = math.radians(max_step_deg)
    solutions = []
    for i, pose in enumerate(poses):
        goal = pose_to_matrix(pose)
        for target in _segment(current, goal, max_step_m, max_step_rad):
            q_next = kinematics.inverse(target, q)
            if q_next is None:
                reason = _unreachable_reason(kinematics, target, q)
                if not np.allclose(target, goal, atol=1e-9):
                    reason = f"path towards it passes {format_pose(matrix_to_pose(target))}, {reason}"
                raise PathViolation(device, i, pose, reason)
            q = q_next
        solutions.append(q.copy())
        current = goal
    return solutions
