"""The pre-motion safety check, pinned as behaviour (issue 22): every face of the safe zone, NaN
coordinates, a pose exactly on a face, and the path actually checked between waypoints — the
rotation between them and every leg after the first — seen through a kinematics that records
what it was asked to solve."""

from __future__ import annotations

import math
from collections.abc import Sequence
from types import SimpleNamespace

import numpy as np
import pytest

from powderbot.drivers.errors import SafetyViolation
from powderbot.drivers.kinematics import READY_Q, Fr3Kinematics, matrix_to_pose, pose_to_matrix
from powderbot.drivers.lab.geometry import SafeZone
from powderbot.drivers.protocols import ToolPose, Waypoint
from powderbot.drivers.safety import PathViolation, check_path, format_pose, zone_violation

ZONE = SafeZone(x_min_m=0.2, x_max_m=0.75, y_min_m=-0.4, y_max_m=0.4, z_min_m=0.02, z_max_m=0.7)
INSIDE = ToolPose(0.45, 0.0, 0.3)


class RecordingKinematics:
    """Stands in for the FR3: answers every IK (joints count up by one per call) and records it."""

    def __init__(self, start: ToolPose, unreachable: float | None = None) -> None:
        self.start = pose_to_matrix(start)
        self.unreachable_above_z = unreachable  # targets above this z have no IK solution
        self.targets: list[np.ndarray] = []
        self.seeds: list[np.ndarray] = []
        self.q_min, self.q_max = np.full(7, -3.0), np.full(7, 3.0)
        self.limit_tolerances: list[float] = []
        self.residual_m = 0.0123

    def forward(self, q: np.ndarray) -> np.ndarray:
        return self.start.copy()

    def inverse(self, target: np.ndarray, seed: np.ndarray) -> np.ndarray | None:
        self.targets.append(target.copy())
        self.seeds.append(np.array(seed, dtype=float))
        if self.unreachable_above_z is not None and target[2, 3] > self.unreachable_above_z:
            return None
        return np.full(7, float(len(self.targets)))

    def solve(self, target: np.ndarray, seed: np.ndarray) -> SimpleNamespace:
        def at_limit(lo: np.ndarray, hi: np.ndarray, tol_rad: float) -> list[int]:
            self.limit_tolerances.append(tol_rad)
            return [4, 6]

        return SimpleNamespace(
            position_error_m=self.residual_m, orientation_error_rad=math.radians(3.0), joints_at_limit=at_limit
        )

    def poses(self) -> list[ToolPose]:
        return [matrix_to_pose(t) for t in self.targets]


def _check(path: Sequence[ToolPose | Waypoint], kin: RecordingKinematics, **kw: float) -> list[np.ndarray]:
    return check_path(path, ZONE, kin, np.zeros(7), **kw)  # type: ignore[arg-type]


# --- the safe-zone box: every face ------------------------------------------------------------
FACES = [
    ("x", "below", ToolPose(0.199, 0.0, 0.3)),
    ("x", "above", ToolPose(0.751, 0.0, 0.3)),
    ("y", "below", ToolPose(0.45, -0.401, 0.3)),
    ("y", "above", ToolPose(0.45, 0.401, 0.3)),
    ("z", "below", ToolPose(0.45, 0.0, 0.019)),
    ("z", "above", ToolPose(0.45, 0.0, 0.701)),
]


@pytest.mark.parametrize(("axis", "side", "pose"), FACES, ids=[f"{a}-{s}" for a, s, _ in FACES])
def test_a_waypoint_1_mm_outside_any_face_is_refused_naming_that_axis_and_face(
    axis: str, side: str, pose: ToolPose
) -> None:
    kin = RecordingKinematics(INSIDE)
    with pytest.raises(PathViolation) as info:
        _check([INSIDE, pose], kin)
    bound = "min" if side == "below" else "max"
    limit = getattr(ZONE, f"{axis}_{bound}_m")
    value = getattr(pose, f"{axis}_m")
    assert info.value.index == 1
    assert info.value.pose == pose
    assert info.value.reason == f"outside the safe zone: {axis}={value:.4f} m {side} {axis}_{bound}_m={limit}"
    assert kin.targets == []  # refused before any IK: nothing is sent


def test_a_waypoint_1_mm_above_the_zone_top_is_a_path_violation_naming_z() -> None:
    with pytest.raises(PathViolation) as info:
        _check([ToolPose(0.45, 0.0, 0.701)], RecordingKinematics(INSIDE))
    assert isinstance(info.value, SafetyViolation)
    assert "z=0.7010 m above z_max_m=0.7" in str(info.value)
    assert str(info.value).startswith("arm: waypoint 0 (x=0.4500 m, y=0.0000 m, z=0.7010 m")


def test_a_pose_outside_on_several_axes_names_every_one() -> None:
    reason = zone_violation(ToolPose(0.1, 0.5, 0.8), ZONE)
    assert reason == (
        "outside the safe zone: x=0.1000 m below x_min_m=0.2, y=0.5000 m above y_max_m=0.4, "
        "z=0.8000 m above z_max_m=0.7"
    )


@pytest.mark.parametrize(
    "pose",
    [
        ToolPose(0.2, 0.0, 0.3),
        ToolPose(0.75, 0.0, 0.3),
        ToolPose(0.45, -0.4, 0.3),
        ToolPose(0.45, 0.4, 0.3),
        ToolPose(0.45, 0.0, 0.02),
        ToolPose(0.45, 0.0, 0.7),
        ToolPose(0.2, -0.4, 0.02),  # a corner: on three faces at once
    ],
)
def test_a_pose_exactly_on_a_face_is_inside_and_passes(pose: ToolPose) -> None:
    assert zone_violation(pose, ZONE) is None
    kin = RecordingKinematics(pose)
    assert len(_check([pose], kin)) == 1


def test_the_first_offending_waypoint_is_named_even_if_a_later_one_is_worse() -> None:
    path = [INSIDE, ToolPose(0.45, 0.0, 0.71), ToolPose(0.45, 0.0, 5.0)]
    with pytest.raises(PathViolation) as info:
        _check(path, RecordingKinematics(INSIDE))
    assert info.value.index == 1


# --- non-finite coordinates --------------------------------------------------------------------
@pytest.mark.parametrize(
    "pose",
    [
        ToolPose(math.nan, 0.0, 0.3),
        ToolPose(0.45, math.nan, 0.3),
        ToolPose(0.45, 0.0, math.nan),
        ToolPose(0.45, 0.0, math.inf),
        ToolPose(0.45, 0.0, 0.3, roll_deg=math.nan),
        ToolPose(0.45, 0.0, 0.3, pitch_deg=math.inf),
        ToolPose(0.45, 0.0, 0.3, yaw_deg=-math.inf),
    ],
)
def test_a_nan_or_infinite_coordinate_is_a_path_violation_not_a_generic_error(pose: ToolPose) -> None:
    kin = RecordingKinematics(INSIDE)
    with pytest.raises(PathViolation) as info:
        _check([INSIDE, pose], kin)
    assert info.value.index == 1
    assert info.value.reason == "non-finite coordinate"
    assert kin.targets == []


def test_an_empty_path_is_refused_naming_the_device() -> None:
    with pytest.raises(SafetyViolation, match="^fr3: empty path$"):
        check_path([], ZONE, RecordingKinematics(INSIDE), np.zeros(7), device="fr3")  # type: ignore[arg-type]


# --- the path between waypoints ------------------------------------------------------------------
def test_a_rotation_in_place_is_checked_every_10_degrees_ending_exactly_at_the_goal() -> None:
    kin = RecordingKinematics(INSIDE)
    goal = ToolPose(0.45, 0.0, 0.3, pitch_deg=40.0)
    _check([goal], kin)
    poses = kin.poses()
    assert [p.pitch_deg for p in poses] == pytest.approx([10.0, 20.0, 30.0, 40.0], abs=1e-6)
    assert all(p.position() == pytest.approx(INSIDE.position(), abs=1e-12) for p in poses)
    np.testing.assert_allclose(kin.targets[-1], pose_to_matrix(goal), atol=1e-9)


def test_a_rotation_follows_the_max_step_deg_given() -> None:
    kin = RecordingKinematics(INSIDE)
    _check([ToolPose(0.45, 0.0, 0.3, yaw_deg=-30.0)], kin, max_step_deg=7.5)
    assert [p.yaw_deg for p in kin.poses()] == pytest.approx([-7.5, -15.0, -22.5, -30.0], abs=1e-6)


def test_a_straight_move_is_checked_every_5_cm() -> None:
    kin = RecordingKinematics(INSIDE)
    _check([ToolPose(0.57, 0.0, 0.3)], kin)
    assert [p.x_m for p in kin.poses()] == pytest.approx([0.49, 0.53, 0.57], abs=1e-9)
    _check([ToolPose(0.57, 0.0, 0.3)], kin2 := RecordingKinematics(INSIDE), max_step_m=0.02)
    assert len(kin2.targets) == 6


def test_the_finer_of_distance_and_rotation_sets_the_sampling() -> None:
    kin = RecordingKinematics(INSIDE)
    _check([ToolPose(0.50, 0.0, 0.3, pitch_deg=45.0)], kin)  # 5 cm → 1 step, 45° → 5 steps
    poses = kin.poses()
    assert len(poses) == 5
    assert [p.x_m for p in poses] == pytest.approx([0.46, 0.47, 0.48, 0.49, 0.50], abs=1e-9)
    assert [p.pitch_deg for p in poses] == pytest.approx([9.0, 18.0, 27.0, 36.0, 45.0], abs=1e-6)


def test_a_waypoint_equal_to_the_start_is_still_checked_once() -> None:
    kin = RecordingKinematics(INSIDE)
    assert len(_check([INSIDE], kin)) == 1
    assert len(kin.targets) == 1


START = ToolPose(0.5, 0.0, 0.25)  # binary fractions, so that the sample counts are exact
STEP_M = 0.0625


def test_legs_after_the_first_start_at_the_previous_waypoint_not_at_the_seed_pose() -> None:
    kin = RecordingKinematics(START)
    first = ToolPose(0.5, 0.0, 0.375)  # 12.5 cm up: two samples
    second = ToolPose(0.5, 0.0, 0.375, pitch_deg=20.0)  # then a 20° turn in place: two samples
    _check([first, second], kin, max_step_m=STEP_M, max_step_deg=10.5)
    poses = kin.poses()
    assert [p.z_m for p in poses] == pytest.approx([0.3125, 0.375, 0.375, 0.375], abs=1e-9)
    assert [p.pitch_deg for p in poses] == pytest.approx([0.0, 0.0, 10.0, 20.0], abs=1e-6)


def test_a_rotation_on_a_later_leg_turns_from_the_previous_waypoints_orientation() -> None:
    kin = RecordingKinematics(START)
    path = [ToolPose(0.5, 0.0, 0.25, pitch_deg=30.0), ToolPose(0.5, 0.0, 0.25, pitch_deg=40.0)]
    _check(path, kin, max_step_deg=10.5)
    assert [p.pitch_deg for p in kin.poses()] == pytest.approx([10.0, 20.0, 30.0, 40.0], abs=1e-6)


def test_each_ik_is_seeded_from_the_last_solution_and_one_is_returned_per_waypoint() -> None:
    kin = RecordingKinematics(START)
    seed = np.full(7, 0.5)
    path = [Waypoint(ToolPose(0.5, 0.0, 0.375)), ToolPose(0.5, 0.0, 0.4375)]
    joints = check_path(path, ZONE, kin, seed, max_step_m=STEP_M)  # type: ignore[arg-type]
    assert len(kin.seeds) == 3
    np.testing.assert_array_equal(kin.seeds[0], seed)
    for i in range(1, len(kin.seeds)):
        np.testing.assert_array_equal(kin.seeds[i], np.full(7, float(i)))
    assert len(joints) == 2
    np.testing.assert_array_equal(joints[0], np.full(7, 2.0))  # after the two samples of leg 1
    np.testing.assert_array_equal(joints[1], np.full(7, 3.0))


def test_an_unreachable_point_on_the_way_names_the_waypoint_and_where_the_path_fails() -> None:
    kin = RecordingKinematics(START, unreachable=0.3)
    goal = ToolPose(0.5, 0.0, 0.375)
    with pytest.raises(PathViolation) as info:
        _check([goal], kin, max_step_m=STEP_M)
    assert info.value.index == 0
    assert info.value.pose == goal
    assert info.value.reason.startswith("path towards it passes (x=0.5000 m, y=0.0000 m, z=0.3125 m, ")
    assert info.value.reason.endswith("out of reach (best IK residual 12.3 mm, 3.0°); joint(s) 4, 6 at their limits")


def test_an_unreachable_waypoint_itself_is_named_without_a_path_remark() -> None:
    kin = RecordingKinematics(START, unreachable=0.35)
    with pytest.raises(PathViolation) as info:
        _check([ToolPose(0.5, 0.0, 0.3125), ToolPose(0.5, 0.0, 0.375)], kin, max_step_m=STEP_M)
    assert info.value.index == 1
    assert info.value.reason == "out of reach (best IK residual 12.3 mm, 3.0°); joint(s) 4, 6 at their limits"


def test_on_the_real_fr3_a_turn_between_waypoints_that_cannot_be_followed_is_refused() -> None:
    kin = Fr3Kinematics()
    wide = SafeZone(x_min_m=-2, x_max_m=2, y_min_m=-2, y_max_m=2, z_min_m=-1, z_max_m=2)
    near = ToolPose(0.45, 0.0, 0.3)
    assert len(check_path([near, ToolPose(0.45, 0.0, 0.35)], wide, kin, READY_Q)) == 2
    with pytest.raises(PathViolation) as info:
        check_path([near, ToolPose(1.2, 0.0, 0.3)], wide, kin, READY_Q)
    assert info.value.index == 1
    assert "path towards it passes" in info.value.reason


def test_format_pose_gives_metres_to_0_1_mm_and_degrees_to_0_1() -> None:
    pose = ToolPose(0.123456, -0.5, 0.02, roll_deg=1.25, pitch_deg=-40.04, yaw_deg=180.0)
    assert format_pose(pose) == (
        "(x=0.1235 m, y=-0.5000 m, z=0.0200 m, roll=1.2°, pitch=-40.0°, yaw=180.0°)"
    )


def test_a_roll_between_waypoints_is_followed_about_the_x_axis() -> None:
    kin = RecordingKinematics(INSIDE)
    _check([ToolPose(0.45, 0.0, 0.3, roll_deg=20.0, yaw_deg=10.0)], kin, max_step_deg=7.5)
    last = kin.poses()[-1]
    assert (last.roll_deg, last.pitch_deg, last.yaw_deg) == pytest.approx((20.0, 0.0, 10.0), abs=1e-6)
    rolls = [p.roll_deg for p in kin.poses()]
    assert rolls == sorted(rolls) and len(rolls) == 3


def test_by_default_a_21_degree_turn_is_checked_in_three_steps() -> None:
    kin = RecordingKinematics(INSIDE)
    _check([ToolPose(0.45, 0.0, 0.3, pitch_deg=21.0)], kin)
    assert len(kin.targets) == 3


def test_an_unreachable_waypoint_reports_its_residual_in_mm_and_joints_within_0_02_rad_of_a_limit() -> None:
    kin = RecordingKinematics(INSIDE, unreachable=0.0)
    kin.residual_m = 0.1
    with pytest.raises(PathViolation) as info:
        check_path([INSIDE], ZONE, kin, np.zeros(7), device="fr3")  # type: ignore[arg-type]
    assert str(info.value).startswith("fr3: waypoint 0 ")
    assert info.value.reason.startswith("out of reach (best IK residual 100.0 mm, 3.0°)")
    assert kin.limit_tolerances == [0.02]


def test_a_nan_coordinate_is_reported_for_the_device_named() -> None:
    with pytest.raises(PathViolation, match="^fr3: waypoint 0 .*: non-finite coordinate$"):
        check_path([ToolPose(math.nan, 0, 0.3)], ZONE, RecordingKinematics(INSIDE), np.zeros(7), device="fr3")  # type: ignore[arg-type]
