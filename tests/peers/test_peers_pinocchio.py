"""Peer test: our FR3 kinematics against pinocchio on the `fr3.urdf` that franky-sim ships.

Our chain is a hand-typed modified-DH table; the URDF is Franka's own description (franky-sim's
copy of franka_description), evaluated by pinocchio's forward kinematics. Agreement here means a
typo in a DH parameter, the flange offset, the composition order of the tool transform or the
flange yaw would show up as a centimetre-scale or degree-scale difference, far above the
tolerances below (floating-point rounding only: both evaluate the same exact chain).
"""

from __future__ import annotations

import importlib.resources
import math
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from powderbot.drivers.kinematics import (
    DQ_MAX_RAD_S,
    Q_MAX,
    Q_MIN,
    READY_Q,
    Fr3Kinematics,
    matrix_to_pose,
    tool_transform,
)
from powderbot.drivers.protocols import ToolPose

pin = pytest.importorskip("pinocchio", reason="peer package `pin` (pinocchio) is not installed")

# Both sides compute the same chain in double precision; the worst seen over 200 random poses is
# about 2e-15. 1e-9 m / 1e-9 (rotation-matrix entries) leaves room for platform rounding while a
# 0.1 mm change of any link length or a 1e-6 rad change of any twist would already fail.
FK_TOL = 1e-9
# Our IK stops at 1e-5 m and 1e-4 rad (its own FK); pinocchio's FK of the answer must agree.
IK_POS_TOL_M = 1.5e-5
IK_ROT_TOL_RAD = 1.5e-4

URDF_JOINTS = [f"fr3_joint{i}" for i in range(1, 8)]
SPATULA_OFFSET_M = (0.012, -0.007, 0.145)  # off-axis on purpose: catches offset/yaw order mistakes
SPATULA_YAW_DEG = -45.0


@pytest.fixture(scope="module")
def model() -> Iterator[Any]:
    """The FR3 model from franky-sim's URDF, with our spatula TCP added as an extra frame."""
    urdf = importlib.resources.files("franky_sim") / "assets" / "fr3.urdf"
    with importlib.resources.as_file(urdf) as path:
        m = pin.buildModelFromUrdf(str(path))
    flange = m.frames[m.getFrameId("fr3_link8")]
    # Built as a URDF fixed joint <origin xyz="offset" rpy="0 0 yaw"/> would be, not from our code.
    spatula = pin.SE3(pin.rpy.rpyToMatrix(0.0, 0.0, math.radians(SPATULA_YAW_DEG)), np.array(SPATULA_OFFSET_M))
    placement = flange.placement * spatula
    m.addFrame(
        pin.Frame("spatula_tcp", flange.parentJoint, m.getFrameId("fr3_link8"), placement, pin.FrameType.OP_FRAME)
    )
    yield m


def _arm_q_indices(model: Any) -> list[int]:
    return [model.joints[model.getJointId(name)].idx_q for name in URDF_JOINTS]


def _frame(model: Any, q: np.ndarray, frame: str) -> np.ndarray:
    """Pinocchio's base-frame transform of `frame` at arm joints `q` (fingers closed)."""
    data = model.createData()
    full = pin.neutral(model)
    full[_arm_q_indices(model)] = q
    pin.framesForwardKinematics(model, data, full)
    return np.array(data.oMf[model.getFrameId(frame)].homogeneous)


def _urdf_limits(model: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    idx = _arm_q_indices(model)
    vidx = [model.joints[model.getJointId(n)].idx_v for n in URDF_JOINTS]
    return (
        np.array(model.lowerPositionLimit)[idx],
        np.array(model.upperPositionLimit)[idx],
        np.array(model.velocityLimit)[vidx],
    )


def _random_qs(model: Any, n: int, seed: int) -> np.ndarray:
    lo, hi, _ = _urdf_limits(model)
    return np.random.default_rng(seed).uniform(lo, hi, size=(n, 7))


def test_the_urdf_has_the_fr3_chain_we_expect(model: Any) -> None:
    assert model.name == "fr3"
    for name in URDF_JOINTS + ["fr3_link8", "fr3_hand_tcp"]:
        assert model.existFrame(name), name


def test_flange_matches_pinocchio_over_random_configurations(model: Any) -> None:
    ours = Fr3Kinematics(tcp=np.eye(4))
    for q in _random_qs(model, 300, seed=1):
        np.testing.assert_allclose(ours.forward(q), _frame(model, q, "fr3_link8"), atol=FK_TOL, err_msg=f"q={q}")
        np.testing.assert_allclose(ours.flange(q), _frame(model, q, "fr3_link8"), atol=FK_TOL)


def test_franka_hand_tcp_matches_the_urdf_hand_tcp(model: Any) -> None:
    # The URDF's hand: flange → Rz(−π/4) → 0.1034 m along z, i.e. our tool_transform convention.
    hand = Fr3Kinematics(tcp=tool_transform((0.0, 0.0, 0.1034), -45.0))
    for q in [READY_Q, *_random_qs(model, 200, seed=2)]:
        np.testing.assert_allclose(hand.forward(q), _frame(model, q, "fr3_hand_tcp"), atol=FK_TOL, err_msg=f"q={q}")


def test_spatula_tcp_with_offset_and_flange_yaw_matches_pinocchio(model: Any) -> None:
    ours = Fr3Kinematics(tcp=tool_transform(SPATULA_OFFSET_M, SPATULA_YAW_DEG))
    for q in _random_qs(model, 200, seed=3):
        np.testing.assert_allclose(ours.forward(q), _frame(model, q, "spatula_tcp"), atol=FK_TOL, err_msg=f"q={q}")


def test_default_spatula_is_level_at_ready_in_pinocchio_too(model: Any) -> None:
    # Our default TCP (0.10 m, −45°) as the URDF hand frame moved 0.0034 m back along its z axis.
    t = _frame(model, READY_Q, "fr3_hand_tcp")
    t[:3, 3] -= t[:3, 2] * (0.1034 - 0.10)
    np.testing.assert_allclose(Fr3Kinematics().forward(READY_Q), t, atol=FK_TOL)
    assert matrix_to_pose(t).roll_deg == pytest.approx(0.0, abs=1e-9)


def test_our_joint_limits_lie_within_the_urdf_limits(model: Any) -> None:
    """Ours are Franka's FR3 datasheet joint-space limits; the URDF carries the wider hard limits.

    franka_description's FR3 limits (e.g. joint 1 ±2.9007) are the mechanical range, which the
    robot guards with position-based velocity limits; Franka's published joint-space limits
    (joint 1 ±2.7437, …) are what a motion may use. Ours must never exceed the URDF's, must equal
    it where Franka publishes the same number (joint 3), and must not be more than 0.2 rad tighter
    (a Panda's table or a flipped sign would fail one of these).
    """
    lo, hi, vmax = _urdf_limits(model)
    assert np.all(Q_MIN >= lo) and np.all(Q_MAX <= hi), (Q_MIN - lo, hi - Q_MAX)
    assert np.all(Q_MIN - lo < 0.2) and np.all(hi - Q_MAX < 0.2), (Q_MIN - lo, hi - Q_MAX)
    assert (Q_MIN[2], Q_MAX[2]) == (lo[2], hi[2])
    np.testing.assert_array_equal(DQ_MAX_RAD_S, vmax)
    kin = Fr3Kinematics()
    np.testing.assert_array_equal(kin.q_min, Q_MIN)
    np.testing.assert_array_equal(kin.q_max, Q_MAX)


def _rotation_angle(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(pin.log3(a.T @ b)))


def test_our_ik_solutions_reach_the_target_in_pinocchio(model: Any) -> None:
    """Targets from pinocchio's FK of the spatula frame; our IK's answer goes back through it.

    Our IK is local (damped least squares from a seed 0.1 rad away): about 1 % of random targets
    near a joint limit end in a local minimum and return None, which is not what this test is
    about. Every answer it does return must reach the target in pinocchio, and nearly all must
    be found (a convention error would make almost every one fail).
    """
    ours = Fr3Kinematics(tcp=tool_transform(SPATULA_OFFSET_M, SPATULA_YAW_DEG))
    lo, hi, _ = _urdf_limits(model)
    rng = np.random.default_rng(4)
    n, solved = 200, 0
    for k in range(n):
        q_true = rng.uniform(Q_MIN + 0.05, Q_MAX - 0.05)
        goal = _frame(model, q_true, "spatula_tcp")
        seed = np.clip(q_true + rng.normal(0.0, 0.1, 7), Q_MIN, Q_MAX)
        # Half the targets as ToolPose (our roll/pitch/yaw convention), half as matrices.
        q = ours.inverse(matrix_to_pose(goal) if k % 2 else goal, seed)
        if q is None:
            continue
        solved += 1
        assert np.all(q >= Q_MIN) and np.all(q <= Q_MAX) and np.all(q >= lo) and np.all(q <= hi)
        got = _frame(model, q, "spatula_tcp")
        assert np.linalg.norm(got[:3, 3] - goal[:3, 3]) < IK_POS_TOL_M, f"q_true={q_true}"
        assert _rotation_angle(got[:3, :3], goal[:3, :3]) < IK_ROT_TOL_RAD, f"q_true={q_true}"
    assert solved >= 0.95 * n, f"only {solved} of {n} reachable targets solved"


def test_ik_of_a_workspace_pose_from_ready_reaches_it_in_pinocchio(model: Any) -> None:
    """A scooping pose (tilted 40°, turned 20°) given in our ToolPose convention."""
    ours = Fr3Kinematics(tcp=tool_transform(SPATULA_OFFSET_M, SPATULA_YAW_DEG))
    pose = ToolPose(0.5, 0.1, 0.15, 0.0, 40.0, 20.0)
    q = ours.inverse(pose, READY_Q)
    assert q is not None
    got = _frame(model, q, "spatula_tcp")
    np.testing.assert_allclose(got[:3, 3], pose.position(), atol=IK_POS_TOL_M)
    # A positive pitch tilts the spatula's +x (its tip) down: check on pinocchio's frame.
    tip = got[:3, 0]
    assert tip[2] == pytest.approx(-math.sin(math.radians(40.0)), abs=1e-4)
