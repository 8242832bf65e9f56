"""Where a calibration scoop's (P_fill, mass) pair comes from: the simulated rig or the robot.

`ScoopTrialSource` is the seam that lets the calibration run unchanged on the simulated lab and on
hardware. Both implementations measure P_fill the way the controller does (Algorithm 1 through
`FillSampler`, N samples Δt_update apart); they differ in how they learn the mass:

- `SimRigSource` reads it from the simulated world (ground truth, what SimScoopRig returns);
- `DeviceScoopSource` uses only the Arm/Gripper/Scale/Camera protocols: scoop, measure the fill,
  carry the spatula over the tared vial, tip it out and take the stable reading.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

from powderbot.controller.fill_sampler import FillSampler
from powderbot.controller.lab.config import LabConfig
from powderbot.controller.manipulation import Manipulator
from powderbot.controller.research.experiments.rig import SimScoopRig
from powderbot.drivers.devices import Devices
from powderbot.drivers.protocols import Camera, Clock, DynamicsFactor, Waypoint

DUMP_SHAKE_MM = 10.0  # within the FR3's reach at the dump pitch over the vial
DUMP_MAX_SHAKES = 60
DUMP_DONE_MG = 0.3  # three shakes running that add less than this: the blade is empty


@dataclass(frozen=True)
class ScoopMeasurement:
    """One calibration trial: the motion, what the camera said, and what the scoop weighed."""

    pitch_deg: float
    depth_mm: float
    length_mm: float
    p_fill: float  # Algorithm 1: mean of N samples, %
    mass_mg: float
    lumps: int | None = None  # known only in simulation


class ScoopTrialSource(Protocol):
    """Scoops once with (θ, D, L) and reports the fill estimate and the scooped mass."""

    async def trial(self, pitch_deg: float, depth_mm: float, length_mm: float) -> ScoopMeasurement: ...


def fill_sampler(lab: LabConfig, devices_camera: Camera, clock: Clock) -> FillSampler:
    return FillSampler(
        devices_camera, clock, lab.fill, lab.camera, t_empty=lab.scoop.t_empty, t_clumps=lab.scoop.t_clumps
    )


class SimRigSource:
    """SimScoopRig's scoops along real paths, with P_fill from the same sampler the controller uses."""

    def __init__(self, rig: SimScoopRig) -> None:
        self.rig = rig

    async def trial(self, pitch_deg: float, depth_mm: float, length_mm: float) -> ScoopMeasurement:
        scooped = await self.rig.scoop(pitch_deg, depth_mm, length_mm)
        sim = self.rig.sim
        measurement = await fill_sampler(self.rig.lab, sim.camera, sim.clock).measure()
        return ScoopMeasurement(pitch_deg, depth_mm, length_mm, measurement.p_fill, scooped.mass_mg, scooped.lumps)


class DeviceScoopSource:
    """The hardware-capable trial over the controller's device protocols (tested on the sim drivers).

    `prepare()` puts the container on the scoop station and the spatula in the gripper; every
    `trial()` then scoops, measures, weighs the load by tipping it into the tared vial, and comes
    back; `finish()` returns everything. The weighed mass misses whatever stays stuck to the blade.
    """

    def __init__(
        self,
        lab: LabConfig,
        devices: Devices,
        *,
        dump_pitch_deg: float | None = None,
        max_shakes: int = DUMP_MAX_SHAKES,
    ) -> None:
        self.lab = lab
        self.devices = devices
        # 5° short of the steepest dispensing pitch: the FR3 still reaches the shakes there.
        self.dump_pitch_deg = lab.dispense.pitch_max_deg - 5.0 if dump_pitch_deg is None else dump_pitch_deg
        self.max_shakes = max_shakes
        self.hands = Manipulator(lab, devices.arm, devices.gripper)
        self._shake_dynamics = DynamicsFactor(*lab.velocity.fast)  # harder pulses free cohesive powder

    async def prepare(self) -> None:
        d = self.devices
        await d.connect()
        await d.gripper.activate()
        await d.gripper.open()
        loc = self.lab.locations
        await self.hands.pick(loc.container_holder, "container holder")
        await self.hands.place(loc.scoop_station, "scoop station")
        await self.hands.pick(loc.tool_holder, "tool holder")

    async def finish(self) -> None:
        loc = self.lab.locations
        await self.hands.place(loc.tool_holder, "tool holder")
        await self.hands.pick(loc.scoop_station, "scoop station")
        await self.hands.place(loc.container_holder, "container holder")
        await self.hands.go_to(loc.home.pose(), "home")

    async def trial(self, pitch_deg: float, depth_mm: float, length_mm: float) -> ScoopMeasurement:
        await self.hands.scoop(pitch_deg, depth_mm, length_mm, "calibration scoop")
        fill = await fill_sampler(self.lab, self.devices.camera, self.devices.clock).measure()
        mass = await self._weigh_load()
        return ScoopMeasurement(pitch_deg, depth_mm, length_mm, fill.p_fill, mass)

    async def _weigh_load(self) -> float:
        """Over the tared vial: tip the blade out and shake until the stable reading stops rising."""
        d, settle = self.devices, self.lab.dispense.settle_timeout_s
        vial = self.lab.locations.vial.pose()
        await self.hands.go_to(vial.with_pitch(0.0), "calibration: to vial")
        await d.scale.tare(settle)
        await self.hands.move([Waypoint(vial.with_pitch(self.dump_pitch_deg))], "calibration: tip out")
        mass, quiet = (await d.scale.read_stable(settle)).mass_mg, 0
        for _ in range(self.max_shakes):
            await d.arm.shake(DUMP_SHAKE_MM / 1000.0, self._shake_dynamics)
            reading = (await d.scale.read_stable(settle)).mass_mg
            quiet = quiet + 1 if reading - mass < DUMP_DONE_MG else 0
            mass = reading
            if quiet >= 3:
                break
        await self.hands.move([Waypoint(vial.with_pitch(0.0))], "calibration: level")
        return mass
