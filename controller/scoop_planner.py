"""Issue 16's scoop planner inside the scoop loop: the bed's height map in, one planned stroke out.

Each scoop asks the bed's surface (`drivers/surface.py`) for a height map and runs CEM
(`models/scoopmodel/planner.py`) for a goal load on the spatula: start point A, θ, D and L of
eqn (1). Algorithm 2's fill check still judges the stroke; its verdict moves the goal (under →
more, over → less) instead of θ and D. When no feasible stroke is predicted to take at least what
the job needs, the plan says so and the controller raises the depletion alert without a stroke;
when the largest stroke it can find still under-scoops, the alert follows that stroke (as
Algorithm 2's "most aggressive parameters" rule).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from powderbot.controller.lab.config import LabConfig
from powderbot.controller.scoop_loop import ScoopVerdict
from powderbot.drivers.devices import Devices
from powderbot.drivers.errors import ConfigError
from powderbot.drivers.lab.heightgrid import ContainerGrid
from powderbot.drivers.lab.materials import Material
from powderbot.drivers.protocols import ToolPose
from powderbot.drivers.surface import BedSurface
from powderbot.models.scoopmodel.planner import ActionRanges, MassPredictor, ScoopConstraints, plan_scoop

BUILTIN_PREFIX = "builtin:"
GOAL_STOP_FRACTION = 0.05  # CEM stops once its elites predict within this share of the goal


@dataclass(frozen=True)
class PlannedStroke:
    """One planned scoop, in the lab frame, with what the model expects it to take."""

    start: ToolPose  # point A
    pitch_deg: float
    depth_mm: float
    length_mm: float
    goal_mg: float
    predicted_mg: float
    x_mm: float  # A in the container frame
    y_mm: float
    at_limit: bool  # nothing feasible was predicted to reach the goal: this is the largest stroke found


def model_file(spec: str, lab_dir: Path | None = None) -> Path:
    """`builtin:NAME` (shipped in powderbot.models) or a path, relative to the lab file's folder."""
    if spec.startswith(BUILTIN_PREFIX):
        from powderbot.models.policy import shipped_model_path

        return shipped_model_path(spec.removeprefix(BUILTIN_PREFIX))
    path = Path(spec)
    return lab_dir / path if not path.is_absolute() and lab_dir is not None else path


def onnx_predictor(spec: str, material: Material, lab_dir: Path | None = None) -> MassPredictor:
    """The shipped (or named) scoop model as the planner's mass predictor, onnxruntime only."""
    from powderbot.models.scoopmodel.planner import model_predictor
    from powderbot.models.scoopmodel.runtime import ScoopModel

    path = model_file(spec, lab_dir)
    if not path.exists():
        raise ConfigError(f"[scoop] planner_model: no such file {path}")
    return model_predictor(ScoopModel(path).predict, material)


def constraints_for(lab: LabConfig) -> ScoopConstraints:
    """The container's walls and floor and the safe zone, in the container frame (mm)."""
    c, z, station = lab.container, lab.safe_zone, lab.locations.scoop_station
    cx, cy, floor = station.x_m, station.y_m, c.bottom_z_m
    box = (
        (z.x_min_m - cx) * 1000.0,
        (z.x_max_m - cx) * 1000.0,
        (z.y_min_m - cy) * 1000.0,
        (z.y_max_m - cy) * 1000.0,
        (z.z_min_m - floor) * 1000.0,
        (z.z_max_m - floor) * 1000.0,
    )
    return ScoopConstraints(ContainerGrid(c.inner_radius_mm, c.depth_mm), safe_box_mm=box)


class ScoopPlanner:
    """Plans each stroke of a job's scoop loop; the goal moves with Algorithm 2's verdicts."""

    def __init__(
        self,
        lab: LabConfig,
        surface: BedSurface,
        predict: MassPredictor,
        seed: int = 0,
    ) -> None:
        self.lab = lab
        self.surface = surface
        self.predict = predict
        self.rng = np.random.default_rng(seed)
        self.constraints = constraints_for(lab)
        s = lab.scoop
        default = ActionRanges()
        self.ranges = ActionRanges(
            pitch_deg=(s.pitch_min_deg, s.pitch_max_deg),
            depth_mm=(s.depth_min_mm, s.depth_max_mm),
            length_mm=default.length_mm,  # the strokes the model was trained on
            # A may start up to D_min − 1 mm above the surface, so a stroke can dip a few mm into a
            # nearly empty container's thin bed (the model was trained to 6 mm; the fill check judges).
            clearance_mm=(default.clearance_mm[0], max(default.clearance_mm[1], s.depth_min_mm - 1.0)),
        )

    def initial_goal_mg(self, target_mg: float) -> float:
        """The first goal: `[scoop] planner_load_factor` × the dose (room for what stays on the blade)."""
        return self.lab.scoop.planner_load_factor * target_mg

    def corrected_goal_mg(self, goal_mg: float, verdict: ScoopVerdict, p_fill: float) -> float:
        """Move the goal toward the middle of the accepted fill band.

        The camera sees a heap's area, which grows as volume^(2/3): a fill f short of the band's
        middle m asks for (m/f)^(3/2) times the load, bounded by `[scoop] planner_goal_step_max`.
        """
        s = self.lab.scoop
        step = s.planner_goal_step_max
        middle = (s.t_empty + s.t_clumps) / 2.0
        ratio = (middle / max(p_fill, 1e-6)) ** 1.5
        if verdict is ScoopVerdict.UNDER:
            return goal_mg * float(np.clip(ratio, 1.0 + 1e-3, step))
        if verdict is ScoopVerdict.OVER:
            return goal_mg * float(np.clip(ratio, 1.0 / step, 1.0 - 1e-3))
        return goal_mg

    def corrected_goal_for_mass(
        self, goal_mg: float, verdict: ScoopVerdict, mass_mg: float | None, middle_mg: float
    ) -> float:
        """Aiming by load: scale the goal by how far the scoop's estimated mass fell from the band's
        middle (bounded by `[scoop] planner_goal_step_max`); a saturated reading halves it at most."""
        step = self.lab.scoop.planner_goal_step_max
        if verdict is ScoopVerdict.ACCEPTED:
            return goal_mg
        ratio = 1.0 / step if mass_mg is None else middle_mg / max(mass_mg, 1e-6)
        if verdict is ScoopVerdict.UNDER:
            return goal_mg * float(np.clip(ratio, 1.0 + 1e-3, step))
        return goal_mg * float(np.clip(ratio, 1.0 / step, 1.0 - 1e-3))

    async def plan(self, goal_mg: float, need_mg: float) -> PlannedStroke | None:
        """A stroke for `goal_mg` on the bed as it is now, or None when no feasible stroke is
        predicted to take at least `need_mg` (the alert comes before a wasted stroke)."""
        hm = await self.surface.height_map()
        try:
            plan = plan_scoop(
                self.predict,
                hm.height_mm,
                hm.valid,
                goal_mg,
                self.constraints,
                self.rng,
                ranges=self.ranges,
                tolerance_mg=max(GOAL_STOP_FRACTION * goal_mg, 0.5),
            )
        except ValueError:  # no feasible stroke at all: the bed is below the reach of the shallowest one
            return None
        if plan.predicted_mg < need_mg:
            return None
        at_limit = plan.predicted_mg < goal_mg - max(GOAL_STOP_FRACTION * goal_mg, 0.5)
        a = plan.action
        station, start = self.lab.locations.scoop_station, self.lab.locations.scoop_start.pose()
        pose = ToolPose(
            station.x_m + a.x_mm / 1000.0,
            station.y_m + a.y_mm / 1000.0,
            self.lab.container.bottom_z_m + a.z_mm / 1000.0,
            start.roll_deg,
            a.pitch_deg,
            start.yaw_deg,
        )
        return PlannedStroke(
            pose, a.pitch_deg, a.depth_mm, a.length_mm, goal_mg, plan.predicted_mg, a.x_mm, a.y_mm, at_limit
        )

    def view_pose(self) -> ToolPose:
        """Where the camera's spoon ROI expects the blade: the lift after Algorithm 2's stroke from
        point A. A planned stroke ends elsewhere, so the blade is brought here to be measured."""
        s, start = self.lab.scoop, self.lab.locations.scoop_start.pose()
        return ToolPose(start.x_m + s.length_mm / 1000.0, start.y_m, start.z_m + s.lift_mm / 1000.0,
                        start.roll_deg, 0.0, start.yaw_deg)  # fmt: skip


def check_planner_setup(lab: LabConfig, *, recording: bool) -> LabConfig:
    """The lab to run: refuse, before any job, a `[scoop] planner = "cem"` this lab cannot run
    (ConfigError); a recording session scoops with Algorithm 2 (the planner's height maps are not
    recorded yet), and says so in the log."""
    if lab.scoop.planner != "cem":
        return lab
    if lab.devices.camera.driver != "sim":
        raise ConfigError(
            "[scoop] planner = cem needs the bed's height map: on a real cell that is the D405's depth in "
            "the container frame, and the lab file has no camera pose over the container yet (docs/scoopmodel.md)"
        )
    if recording:
        import structlog

        structlog.get_logger("powderbot.scoop_planner").warning(
            "recording_without_planner",
            detail="a recorded session does not keep the scoop planner's height maps yet: it scoops with "
            "Algorithm 2 ([scoop] planner = algorithm2)",
        )
        return lab.model_copy(update={"scoop": lab.scoop.model_copy(update={"planner": "algorithm2"})})
    return lab


def build_scoop_planner(
    lab: LabConfig, material: Material, devices: Devices, seed: int | None, lab_dir: Path | None = None
) -> ScoopPlanner | None:
    """The planner for one job when the lab file asks for it (`[scoop] planner = "cem"`), else None.

    The simulated bed becomes a carved height field for it, so a job's strokes change the surface
    its next stroke is planned on."""
    if lab.scoop.planner != "cem":
        return None
    from powderbot.controller.lab.surface import bed_surface

    surface = bed_surface(lab, devices)
    predict = onnx_predictor(lab.scoop.planner_model, material, lab_dir)
    return ScoopPlanner(lab, surface, predict, lab.sim.seed if seed is None else seed)
