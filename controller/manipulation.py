"""The robot's manipulation primitives over the drivers: safe moves, pick, place and the scoop.

One implementation shared by the weighing controller, the calibration procedure and the scoop rig,
so a safety check added here protects all of them. Every path is checked against the safe zone
(and a scoop against the container) before it is sent; the arm driver checks reach again.
"""

from __future__ import annotations

import math

from powderbot.controller import motions
from powderbot.controller.lab.config import LabConfig
from powderbot.drivers.errors import DeviceFault
from powderbot.drivers.lab.geometry import PoseConfig
from powderbot.drivers.protocols import Arm, DynamicsFactor, Gripper, ToolPose, Waypoint

GRASP_CLEARANCE_M = 0.08  # approach and leave holders from this far above
LOCAL_RADIUS_M = 0.06  # a rescoop starting this close (horizontally) to point A skips the transit climb
RIM_MARGIN_M = 0.005  # ... provided both ends stay this far above the container's rim


class Manipulator:
    """Moves an arm and a gripper between the lab's registered locations."""

    def __init__(self, lab: LabConfig, arm: Arm, gripper: Gripper) -> None:
        self.lab = lab
        self.arm = arm
        self.gripper = gripper
        # Set by the controller: the spatula carries powder (from its first scoop until it is put
        # back), so moves keep the authors' transfer dynamics; otherwise `[throughput] unladen`.
        self.laden = False

    @property
    def transfer_dynamics(self) -> DynamicsFactor:
        return DynamicsFactor(*self.lab.velocity.transfer)

    @property
    def move_dynamics(self) -> DynamicsFactor:
        """Dynamics of a move between locations: faster when no powder is on the spatula."""
        unladen = self.lab.throughput.unladen
        if unladen is None or self.laden:
            return self.transfer_dynamics
        return DynamicsFactor(*unladen)

    async def move(self, waypoints: list[Waypoint], what: str, dynamics: DynamicsFactor | None = None) -> None:
        motions.check_safe_zone(waypoints, self.lab.safe_zone, what)
        await self.arm.move_path(waypoints, dynamics or self.move_dynamics)

    async def pose(self) -> ToolPose:
        return (await self.arm.state()).pose

    async def go_to(self, target: ToolPose, what: str) -> None:
        """Up to the transit height, across and down: the registered safe way between locations."""
        start = await self.pose()
        path = motions.transfer_path(start, target, self.lab.locations.transit_z_m)
        if abs(start.pitch_deg) > 1e-6:
            # A tilted blade (after dispensing) is levelled where it is before it rises: the FR3 cannot
            # reach the far vials of the rack at the transit height with the blade still tilted.
            level = start.with_pitch(0.0)
            path = [Waypoint(level), *motions.transfer_path(level, target, self.lab.locations.transit_z_m)]
        await self.move(path, what)

    async def pick(self, location: PoseConfig, what: str) -> None:
        """Approach from above, descend, close on the object and insist it is held."""
        above = motions.approach(location, GRASP_CLEARANCE_M)
        await self.go_to(above, f"approach {what}")
        await self.move([Waypoint(location.pose())], f"descend to {what}")
        status = await self.gripper.grip()
        if not status.holding:
            await self.gripper.open()
            raise DeviceFault(self.gripper.name, f"closed on nothing at the {what}")
        await self.move([Waypoint(above)], f"lift {what}")

    async def place(self, location: PoseConfig, what: str) -> None:
        above = motions.approach(location, GRASP_CLEARANCE_M)
        await self.go_to(above, f"approach {what}")
        await self.move([Waypoint(location.pose())], f"lower onto {what}")
        await self.gripper.open()
        await self.move([Waypoint(above)], f"leave {what}")

    async def scoop(
        self, pitch_deg: float, depth_mm: float, length_mm: float, what: str = "scoop", start: ToolPose | None = None
    ) -> None:
        """SCOOP(θ, D) of Algorithm 2: eqn (1) from point A, then lift the blade into the camera's view.

        `start`: a planned point A (issue 16's planner); default the lab's `scoop_start`.
        The whole stroke is checked (container walls and floor, safe zone) before the arm moves.
        """
        cfg, loc = self.lab.scoop, self.lab.locations
        start = start or loc.scoop_start.pose()
        path = motions.scoop_path(start, pitch_deg, depth_mm, length_mm, cfg.waypoints)
        motions.check_scoop_in_container(path, self.lab.container, (loc.scoop_station.x_m, loc.scoop_station.y_m))
        approach = motions.scoop_approach(start, pitch_deg)
        lift = motions.scoop_lift(path[-1].pose, cfg.lift_mm)
        for waypoints in (approach, path, lift):
            motions.check_safe_zone(waypoints, self.lab.safe_zone, what)
        here = await self.pose()
        if self.lab.throughput.local_moves and self._is_local(here, approach[0].pose):
            await self.move([approach[0]], f"{what} approach (from the last lift)", self.transfer_dynamics)
        else:
            await self.go_to(approach[0].pose, f"{what} approach")
        self.laden = True  # from the stroke on, powder rides on the blade
        for waypoints in (approach[1:], path, lift):
            await self.arm.move_path(waypoints, self.transfer_dynamics, self.lab.velocity.scoop_stiffness)

    def _is_local(self, here: ToolPose, above_a: ToolPose) -> bool:
        """Already over the container (the last lift): a straight move to above A clears the rim."""
        station = self.lab.locations.scoop_station
        rim_z = self.lab.container.bottom_z_m + self.lab.container.depth_mm / 1000.0 + RIM_MARGIN_M
        near = all(math.hypot(p.x_m - station.x_m, p.y_m - station.y_m) <= LOCAL_RADIUS_M for p in (here, above_a))
        return near and min(here.z_m, above_a.z_m) >= rim_z
