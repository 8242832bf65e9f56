"""The robot's manipulation primitives over the drivers: safe moves, pick, place and the scoop.

One implementation shared by the weighing controller, the calibration procedure and the scoop rig,
so a safety check added here protects all of them. Every path is checked against the safe zone
(and a scoop against the container) before it is sent; the arm driver checks reach again.
"""

from __future__ import annotations

from powderbot.controller import motions
from powderbot.controller.lab.config import LabConfig
from powderbot.drivers.errors import DeviceFault
from powderbot.drivers.lab.geometry import PoseConfig
from powderbot.drivers.protocols import Arm, DynamicsFactor, Gripper, ToolPose, Waypoint

GRASP_CLEARANCE_M = 0.08  # approach and leave holders from this far above


class Manipulator:
    """Moves an arm and a gripper between the lab's registered locations."""

    def __init__(self, lab: LabConfig, arm: Arm, gripper: Gripper) -> None:
        self.lab = lab
        self.arm = arm
        self.gripper = gripper

    @property
    def transfer_dynamics(self) -> DynamicsFactor:
        return DynamicsFactor(*self.lab.velocity.transfer)

    async def move(self, waypoints: list[Waypoint], what: str, dynamics: DynamicsFactor | None = None) -> None:
        motions.check_safe_zone(waypoints, self.lab.safe_zone, what)
        await self.arm.move_path(waypoints, dynamics or self.transfer_dynamics)

    async def pose(self) -> ToolPose:
        return (await self.arm.state()).pose

    async def go_to(self, target: ToolPose, what: str) -> None:
        """Up to the transit height, across and down: the registered safe way between locations."""
        start = await self.pose()
        await self.move(motions.transfer_path(start, target, self.lab.locations.transit_z_m), what)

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

    async def scoop(self, pitch_deg: float, depth_mm: float, length_mm: float, what: str = "scoop") -> None:
        """SCOOP(θ, D) of Algorithm 2: eqn (1) from point A, then lift the blade into the camera's view.

        The whole stroke is checked (container walls and floor, safe zone) before the arm moves.
        """
        cfg, loc = self.lab.scoop, self.lab.locations
        start = loc.scoop_start.pose()
        path = motions.scoop_path(start, pitch_deg, depth_mm, length_mm, cfg.waypoints)
        motions.check_scoop_in_container(path, self.lab.container, (loc.scoop_station.x_m, loc.scoop_station.y_m))
        approach = motions.scoop_approach(start, pitch_deg)
        lift = motions.scoop_lift(path[-1].pose, cfg.lift_mm)
        for waypoints in (approach, path, lift):
            motions.check_safe_zone(waypoints, self.lab.safe_zone, what)
        await self.go_to(approach[0].pose, f"{what} approach")
        for waypoints in (approach[1:], path, lift):
            await self.arm.move_path(waypoints, self.transfer_dynamics, self.lab.velocity.scoop_stiffness)
