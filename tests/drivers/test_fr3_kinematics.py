"""FR3 kinematics and the pre-motion safety check."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from powderbot.drivers.errors import SafetyViolation
from powderbot.drivers.kinematics import (
    READY_Q,
    Fr3Kinematics,
    matrix_to_pose,
    pose_to_matrix,
    rotation_from_rpy,
    tool_transform,
)
from powderbot.drivers.lab.geometry import SafeZone
from powderbot.drivers.protocols import ToolPose, Waypoint
from powderbot.drivers.safety import PathViolation, check_path

ZONE = SafeZone(x_min_m=0.2, x_max_m=0.75, y_min_m=-0.4, y_max_m=0.4, z_min_m=0.02, z_max_m=0.7)


@pytest.fixture(scope="module")
def kin() -> Fr3Kinematics:
    return Fr3Kinematics()


def test_flange_at_zero_configuration_matches_panda_values() -> None:
    flange = Fr3Kinematics(tcp=np.eye(4)).forward(np.zeros(7))
    # Panda/FR3 O_T_F at q = 0: flange 0.088 m forward, 0.333 + 0.316 + 0.384 − 0.107 m up, z down.
    np.testing.assert_allclose(flange[:3, 3], [0.088, 0.0, 0.926], atol=1e-9)
    np.testing.assert_allclose(flange[:3, :3], np.diag([1.0, -1.0, -1.0]), atol=1e-9)


def test_franka_hand_tcp_at_ready_configuration_matches_panda_values() -> None:
    hand = Fr3Kinematics(tcp=tool_transform((0.0, 0.0, 0.1034), -45.0))
    ee = hand.forward(READY_Q)
    # libfranka's O_T_EE at the ready pose with the Franka Hand: (0.3069, 0, 0.4869), pointing down.
    np.testing.assert_allclose(ee[:3, 3], [0.30689, 0.0, 0.48688], atol=5e-5)
    np.testing.assert_allclose(ee[:3, :3], np.diag([1.0, -1.0, -1.0]), atol=1e-9)


def test_ready_pose_is_level_and_pointing_down(kin: Fr3Kinematics) -> None:
    pose = kin.pose(READY_Q)
    assert pose.z_m == pytest.approx(0.5903 - 0.10, abs=1e-4)
    assert (pose.roll_deg, pose.pitch_deg, pose.yaw_deg) == pytest.approx((0, 0, 0), abs=1e-9)


def test_positive_pitch_tilts_the_tool_x_axis_down_about_base_y() -> None:
    rot = rotation_from_rpy(0.0, 30.0, 0.0)
    tip = rot[:, 0]
    assert tip[2] == pytest.approx(-math.sin(math.radians(30)))
    assert tip[1] == pytest.approx(0.0)


def test_pose_matrix_round_trip() -> None:
    pose = ToolPose(0.4, -0.1, 0.2, 12.0, 35.0, -70.0)
    back = matrix_to_pose(pose_to_matrix(pose))
    assert np.allclose(
        (back.x_m, back.y_m, back.z_m, back.roll_deg, back.pitch_deg, back.yaw_deg),
        (0.4, -0.1, 0.2, 12.0, 35.0, -70.0),
    )


def test_jacobian_matches_finite_differences(kin: Fr3Kinematics) -> None:
    q = READY_Q + 0.1
    jac = kin.jacobian(q)
    eps = 1e-7
    for j in range(7):
        dq = np.zeros(7)
        dq[j] = eps
        diff = (kin.forward(q + dq)[:3, 3] - kin.forward(q - dq)[:3, 3]) / (2 * eps)
        np.testing.assert_allclose(jac[:3, j], diff, atol=1e-6)


def test_ik_round_trips_random_reachable_poses_within_limits(kin: Fr3Kinematics) -> None:
    rng = np.random.default_rng(7)
    for _ in range(100):
        q_true = rng.uniform(kin.q_min + 0.05, kin.q_max - 0.05)
        target = kin.forward(q_true)
        seed = np.clip(q_true + rng.normal(0.0, 0.1, 7), kin.q_min, kin.q_max)
        q = kin.inverse(target, seed)
        assert q is not None
        assert kin.within_limits(q)
        np.testing.assert_allclose(kin.forward(q)[:3, 3], target[:3, 3], atol=1e-4)
        np.testing.assert_allclose(kin.forward(q)[:3, :3], target[:3, :3], atol=1e-3)


def test_ik_reaches_workspace_poses_from_ready(kin: Fr3Kinematics) -> None:
    pose = ToolPose(0.5, 0.1, 0.15, 0.0, 40.0, 20.0)
    q = kin.inverse(pose, READY_Q)
    assert q is not None
    got = kin.pose(q)
    assert got.position() == pytest.approx(pose.position(), abs=1e-4)
    assert got.pitch_deg == pytest.approx(40.0, abs=0.01)


def test_ik_of_a_workspace_pose_is_fast(kin: Fr3Kinematics) -> None:
    pose = ToolPose(0.45, -0.05, 0.2, 0.0, 25.0, 0.0)
    seed = kin.inverse(ToolPose(0.45, 0.0, 0.25), READY_Q)
    assert seed is not None
    start = time.thread_time()  # this thread's CPU, which a busy neighbour does not inflate
    for _ in range(50):
        assert kin.inverse(pose, seed) is not None
    assert (time.thread_time() - start) / 50 < 0.005  # ~0.5 ms here; loose for slow CI


def test_unreachable_target_is_rejected(kin: Fr3Kinematics) -> None:
    assert kin.inverse(ToolPose(1.5, 0.0, 0.3), READY_Q) is None
    result = kin.solve(ToolPose(1.5, 0.0, 0.3), READY_Q)
    assert not result.converged
    assert kin.within_limits(result.q)


def test_check_path_returns_one_joint_vector_per_waypoint(kin: Fr3Kinematics) -> None:
    path = [Waypoint(ToolPose(0.45, 0.0, 0.3)), Waypoint(ToolPose(0.5, 0.1, 0.12, pitch_deg=40.0))]
    joints = check_path(path, ZONE, kin, READY_Q)
    assert len(joints) == 2
    assert kin.pose(joints[1]).position() == pytest.approx((0.5, 0.1, 0.12), abs=1e-4)


def test_check_path_names_the_waypoint_outside_the_safe_zone(kin: Fr3Kinematics) -> None:
    path = [ToolPose(0.45, 0.0, 0.3), ToolPose(0.45, 0.0, 0.2), ToolPose(0.45, 0.0, 0.01)]
    with pytest.raises(PathViolation) as info:
        check_path(path, ZONE, kin, READY_Q, device="fr3")
    assert info.value.index == 2
    assert isinstance(info.value, SafetyViolation)
    message = str(info.value)
    assert message.startswith("fr3: waypoint 2 ")
    assert "z=0.0100 m below z_min_m=0.02" in message


def test_check_path_rejects_an_unreachable_waypoint_inside_the_zone(kin: Fr3Kinematics) -> None:
    wide = SafeZone(x_min_m=-2, x_max_m=2, y_min_m=-2, y_max_m=2, z_min_m=-1, z_max_m=2)
    path = [ToolPose(0.45, 0.0, 0.3), ToolPose(1.2, 0.0, 0.3)]
    with pytest.raises(PathViolation) as info:
        check_path(path, wide, kin, READY_Q)
    assert info.value.index == 1
    assert "out of reach" in info.value.reason


def test_check_path_refuses_an_empty_path(kin: Fr3Kinematics) -> None:
    with pytest.raises(SafetyViolation):
        check_path([], ZONE, kin, READY_Q)
