"""A scoop-and-pour rig over the simulated lab, for exploring a powder and for the paper's grids.

It sets the world up as after 'load container' and 'grasp tool' and then drives the simulated
arm along real paths (eqn 1), so outcomes come from executed motion. Masses are read from the
world directly: this is a simulator tool, not part of the controller.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from powderbot.controller.lab.config import LabConfig
from powderbot.controller.manipulation import Manipulator
from powderbot.drivers.lab.materials import Material
from powderbot.drivers.sim.lab import SimLab, build_sim_lab
from powderbot.drivers.sim.world import Place
from powderbot.models.fill import estimate_fill


@dataclass(frozen=True)
class ScoopTrial:
    pitch_deg: float
    depth_mm: float
    length_mm: float
    mass_mg: float
    lumps: int
    p_fill: float  # the fill estimator's answer on the rendered frame
    frame: np.ndarray | None = None


class SimScoopRig:
    """Scoops from a container at the scoop station with the spatula already in the gripper.

    Run it on a `FastForwardLoop` (`drivers.clock.run_fast`) so robot time costs no wall time.
    """

    def __init__(
        self,
        lab: LabConfig,
        material: Material,
        seed: int = 0,
        *,
        lux: float | None = None,
        fill_height_mm: float | None = None,
    ) -> None:
        self.lab = lab
        self.material = material
        self.sim: SimLab = build_sim_lab(lab, material, seed=seed, lux=lux, fill_height_mm=fill_height_mm)
        self.sim.world.container_place = Place.STATION
        self.sim.world.tool_place = Place.GRIPPER
        self.hands = Manipulator(lab, self.sim.arm, self.sim.gripper)
        self._connected = False

    async def scoop(
        self, pitch_deg: float, depth_mm: float, length_mm: float, *, keep_frame: bool = False
    ) -> ScoopTrial:
        if not self._connected:
            await self.sim.arm.connect()
            self._connected = True
        await self.hands.scoop(pitch_deg, depth_mm, length_mm, "rig scoop")
        world = self.sim.world
        frame = self.sim.camera.render()
        cam, fill = self.lab.camera, self.lab.fill
        estimate = estimate_fill(
            frame,
            cam.spoon_roi,
            cam.container_roi,
            fill.tau_colour,
            max_reference_spread=fill.max_reference_spread,
        )
        return ScoopTrial(
            pitch_deg,
            depth_mm,
            length_mm,
            world.spoon.mass_mg(self.material),
            len(world.spoon.lumps_mg),
            estimate.p_fill,
            frame if keep_frame else None,
        )
