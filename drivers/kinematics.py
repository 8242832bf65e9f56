"""FR3 kinematics in numpy: forward kinematics, Jacobian and a damped-least-squares IK.

The safety pre-check (`drivers.safety`) and the simulated arm need to know, before anything moves,
whether a Cartesian target is reachable within the joint limits. The chain is Franka's modified DH
table (Craig convention, the same as the Panda's), the flange 0.107 m past joint 7, then a fixed
flange → TCP transform for the spatula.

Orientation convention of `ToolPose` (used by every arm driver):

    R_tcp = Rz(yaw) · Ry(pitch) · Rx(roll) · R_down,     R_down = diag(1, -1, -1)

i.e. at roll = pitch = yaw = 0 the TCP's z axis points straight down and its x axis along base +x
(the natural FR3 grasp); roll, pitch and yaw are then rotations about the base x, y and z axes,
applied in that order. At yaw 0, pitch turns the tool about base y and a positive pitch tilts the
tool's +x axis (the spatula tip) downwards, as `ToolPose` specifies.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from powderbot.drivers.protocols import ToolPose

JointVector = Sequence[float] | np.ndarray  # seven joint positions (rad)

# (a_{i-1}, d_i, alpha_{i-1}) per joint; hardware.md, "Kinematics (modified DH, same as Panda)".
DH_PARAMS: tuple[tuple[float, float, float], ...] = (
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -math.pi / 2),
    (0.0, 0.316, math.pi / 2),
    (0.0825, 0.0, math.pi / 2),
    (-0.0825, 0.384, -math.pi / 2),
    (0.0, 0.0, math.pi / 2),
    (0.088, 0.0, math.pi / 2),
)
FLANGE_D_M = 0.107

# FR3 joint limits (Franka docs, one revision; hardware.md says: check your robot's).
Q_MIN = np.array([-2.7437, -1.7837, -2.9007, -3.0421, -2.8065, 0.5445, -3.0159])
Q_MAX = np.array([2.7437, 1.7837, 2.9007, -0.1518, 2.8065, 4.5169, 3.0159])
DQ_MAX_RAD_S = np.array([2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26])

# libfranka's usual "ready" configuration: TCP down in front of the robot.
READY_Q = np.array([0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4])

R_DOWN = np.diag([1.0, -1.0, -1.0])

DEFAULT_TCP_OFFSET_M = (0.0, 0.0, 0.10)
DEFAULT_FLANGE_YAW_DEG = -45.0


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def tool_transform(
    offset_m: Sequence[float] = DEFAULT_TCP_OFFSET_M, flange_yaw_deg: float = DEFAULT_FLANGE_YAW_DEG
) -> np.ndarray:
    """Flange → TCP (4×4): the TCP sits at `offset_m` in flange coordinates, turned about flange z.

    The default −45° matches how Franka mounts its end effectors, so the TCP is level-aligned with
    the base (roll = pitch = yaw = 0) at `READY_Q`; the 0.10 m offset is a placeholder spatula
    length — measure yours and set it in the arm driver.
    """
    t = np.eye(4)
    t[:3, :3] = _rot_z(math.radians(flange_yaw_deg))
    t[:3, 3] = np.asarray(offset_m, dtype=float)
    return t


def rotation_from_rpy(roll_deg: float, pitch_deg: float, yaw_deg: float) -> np.ndarray:
    """The TCP rotation matrix of a `ToolPose` orientation (module docstring convention)."""
    r, p, y = math.radians(roll_deg), math.radians(pitch_deg), math.radians(yaw_deg)
    out: np.ndarray = _rot_z(y) @ _rot_y(p) @ _rot_x(r) @ R_DOWN
    return out


def rpy_from_rotation(rot: np.ndarray) -> tuple[float, float, float]:
    """Inverse of `rotation_from_rpy` (degrees); pitch is kept within ±90°."""
    m = rot @ R_DOWN  # R_DOWN is its own inverse
    pitch = -math.asin(max(-1.0, min(1.0, float(m[2, 0]))))
    roll = math.atan2(float(m[2, 1]), float(m[2, 2]))
    yaw = math.atan2(float(m[1, 0]), float(m[0, 0]))
    return math.degrees(roll), math.degrees(pitch), math.degrees(yaw)


def pose_to_matrix(pose: ToolPose) -> np.ndarray:
    """A `ToolPose` as a 4×4 homogeneous transform in the base frame."""
    t = np.eye(4)
    t[:3, :3] = rotation_from_rpy(pose.roll_deg, pose.pitch_deg, pose.yaw_deg)
    t[:3, 3] = pose.position()
    return t


def matrix_to_pose(t: np.ndarray) -> ToolPose:
    """A 4×4 base-frame transform as a `ToolPose`."""
    roll, pitch, yaw = rpy_from_rotation(t[:3, :3])
    return ToolPose(float(t[0, 3]), float(t[1, 3]), float(t[2, 3]), roll, pitch, yaw)


def rotation_error(rot_target: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """Rotation vector (rad, base frame) that turns `rot` into `rot_target`."""
    r = rot_target @ rot.T
    cos = max(-1.0, min(1.0, (r[0, 0] + r[1, 1] + r[2, 2] - 1.0) / 2.0))
    angle = math.acos(cos)
    v = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    if angle < 1e-9:
        small: np.ndarray = 0.5 * v
        return small
    if angle > math.pi - 1e-6:  # near 180°: axis from the symmetric part
        axis = np.sqrt(np.maximum((np.diag(r) + 1.0) / 2.0, 0.0))
        k = int(np.argmax(axis))
        signs = np.sign(r[k] + r[:, k])
        signs[k] = 1.0
        about_axis: np.ndarray = angle * axis * signs
        return about_axis
    scaled: np.ndarray = angle / (2.0 * math.sin(angle)) * v
    return scaled


@dataclass(frozen=True)
class IkResult:
    """Outcome of one IK solve; `q` is the last iterate (within limits) even when not converged."""

    q: np.ndarray
    converged: bool
    position_error_m: float
    orientation_error_rad: float
    iterations: int

    def joints_at_limit(self, q_min: np.ndarray, q_max: np.ndarray, tol_rad: float = 1e-3) -> list[int]:
        """1-based numbers of the joints pressed against a limit (a likely reason for no solution)."""
        at = (self.q - q_min < tol_rad) | (q_max - self.q < tol_rad)
        return [int(i) + 1 for i in np.flatnonzero(at)]


class Fr3Kinematics:
    """FR3 chain with a spatula TCP; thread-safe (no mutable state after construction)."""

    def __init__(
        self,
        tcp: np.ndarray | None = None,
        q_min: Sequence[float] = tuple(Q_MIN),
        q_max: Sequence[float] = tuple(Q_MAX),
        limit_margin_rad: float = 0.01,
    ) -> None:
        self.tcp = tool_transform() if tcp is None else np.asarray(tcp, dtype=float)
        if self.tcp.shape != (4, 4):
            raise ValueError(f"tcp must be a 4×4 transform, got shape {self.tcp.shape}")
        self.q_min = np.asarray(q_min, dtype=float)
        self.q_max = np.asarray(q_max, dtype=float)
        if self.q_min.shape != (7,) or self.q_max.shape != (7,) or np.any(self.q_min >= self.q_max):
            raise ValueError("q_min/q_max must be 7 ordered joint limits")
        # IK keeps this far inside the limits, so the robot's own limit check never trips on arrival.
        self._lo = self.q_min + limit_margin_rad
        self._hi = self.q_max - limit_margin_rad
        self._fixed = []
        for a, d, alpha in DH_PARAMS:
            c = np.eye(4)
            c[:3, :3] = _rot_x(alpha)
            c[0, 3] = a
            self._fixed.append((c, d))
        flange = np.eye(4)
        flange[2, 3] = FLANGE_D_M
        self._flange_tcp = flange @ self.tcp

    # -- forward ---------------------------------------------------------------------------------

    def _frames(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Joint axes (7×3), joint origins (7×3) and the TCP transform, in the base frame."""
        t = np.eye(4)
        axes = np.empty((7, 3))
        origins = np.empty((7, 3))
        for i, (c, d) in enumerate(self._fixed):
            ct, st = math.cos(q[i]), math.sin(q[i])
            z = np.array([[ct, -st, 0.0, 0.0], [st, ct, 0.0, 0.0], [0.0, 0.0, 1.0, d], [0.0, 0.0, 0.0, 1.0]])
            t = t @ c @ z
            axes[i] = t[:3, 2]
            origins[i] = t[:3, 3]
        return axes, origins, t @ self._flange_tcp

    def _check_q(self, q: JointVector) -> np.ndarray:
        qa = np.asarray(q, dtype=float)
        if qa.shape != (7,):
            raise ValueError(f"expected 7 joint positions, got shape {qa.shape}")
        return qa

    def forward(self, q: JointVector) -> np.ndarray:
        """TCP transform (4×4, base frame) at joint positions `q` (rad)."""
        return self._frames(self._check_q(q))[2]

    def flange(self, q: JointVector) -> np.ndarray:
        """Flange transform (4×4, base frame): what libfranka calls O_T_F."""
        out: np.ndarray = self.forward(q) @ np.linalg.inv(self.tcp)
        return out

    def pose(self, q: JointVector) -> ToolPose:
        """TCP `ToolPose` at joint positions `q`."""
        return matrix_to_pose(self.forward(q))

    def jacobian(self, q: JointVector) -> np.ndarray:
        """Geometric Jacobian (6×7: linear then angular velocity, base frame) of the TCP."""
        axes, origins, t = self._frames(self._check_q(q))
        return self._jacobian(axes, origins, t)

    @staticmethod
    def _jacobian(axes: np.ndarray, origins: np.ndarray, t: np.ndarray) -> np.ndarray:
        jac = np.empty((6, 7))
        jac[:3] = np.cross(axes, t[:3, 3] - origins).T
        jac[3:] = axes.T
        return jac

    def within_limits(self, q: JointVector) -> bool:
        qa = self._check_q(q)
        return bool(np.all(qa >= self.q_min) and np.all(qa <= self.q_max))

    # -- inverse ---------------------------------------------------------------------------------

    def solve(
        self,
        target: ToolPose | np.ndarray,
        seed_q: JointVector,
        *,
        max_iterations: int = 150,
        position_tol_m: float = 1e-5,
        orientation_tol_rad: float = 1e-4,
    ) -> IkResult:
        """Damped least squares from `seed_q`, projected onto the joint limits at every step.

        Redundancy is resolved towards the seed (null-space pull), so consecutive waypoints of a
        path seeded from each other stay on the same arm configuration.
        """
        goal = pose_to_matrix(target) if isinstance(target, ToolPose) else np.asarray(target, dtype=float)
        q = np.clip(self._check_q(seed_q), self._lo, self._hi)
        eye6 = np.eye(6)
        lam2 = 1e-4
        best: tuple[float, np.ndarray, np.ndarray, np.ndarray] | None = None  # cost, q, e, jacobian
        stalled = 0
        err_p = err_o = math.inf
        for iteration in range(1, max_iterations + 1):
            axes, origins, t = self._frames(q)
            e = np.empty(6)
            e[:3] = goal[:3, 3] - t[:3, 3]
            e[3:] = rotation_error(goal[:3, :3], t[:3, :3])
            # 0.1 m of position weighs like 1 rad of orientation.
            cost = float(e[:3] @ e[:3]) + 0.01 * float(e[3:] @ e[3:])
            if best is None or cost < best[0]:
                # Levenberg–Marquardt: accept, relax the damping; stop early once progress stalls.
                stalled = stalled + 1 if best is not None and cost > 0.9 * best[0] else 0
                best = (cost, q, e, self._jacobian(axes, origins, t))
                err_p, err_o = float(np.linalg.norm(e[:3])), float(np.linalg.norm(e[3:]))
                if err_p < position_tol_m and err_o < orientation_tol_rad:
                    return IkResult(q, True, err_p, err_o, iteration - 1)
                lam2 = max(lam2 * 0.3, 1e-6)
            else:  # reject the step, damp harder
                stalled += 1
                lam2 = min(lam2 * 10.0, 1.0)
            if stalled > 12:
                break
            _, q_best, e_best, jac = best
            # Large errors: bounded steps so the linearisation stays meaningful.
            scale = min(1.0, 0.2 / max(float(np.linalg.norm(e_best[:3])), 1e-12))
            scale = min(scale, 0.5 / max(float(np.linalg.norm(e_best[3:])), 1e-12))
            dq = jac.T @ np.linalg.solve(jac @ jac.T + lam2 * eye6, scale * e_best)
            q = np.clip(q_best + dq, self._lo, self._hi)
        q_out = q if best is None else best[1]
        return IkResult(q_out, False, err_p, err_o, iteration)

    def inverse(
        self,
        target: ToolPose | np.ndarray,
        seed_q: JointVector,
        fallback_seeds: Sequence[JointVector] = (),
    ) -> np.ndarray | None:
        """Joint positions (rad, within limits) reaching `target`, or None if no seed leads to one.

        `seed_q` is tried first (keeps the arm's configuration); `fallback_seeds` only if it fails.
        """
        for seed in (seed_q, *fallback_seeds):
            result = self.solve(target, seed)
            if result.converged:
                return result.q
        return None
