"""The weighing controller: the model the statechart drives, one job at a time.

`statecharts/weighing.py` says *when* each thing happens; this class says *what* happens: each
`do_*` activity is one stage of the procedure (load container → grasp tool → scoop loop →
transfer → dispense → unload), each `is_*` guard one decision of Algorithm 2. It talks to the
world only through the drivers, and tracks what it holds from its own actions.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import structlog
from transitions.core import EventData

from powderbot.controller.audio_settle import StepListener
from powderbot.controller.events import EventBus
from powderbot.controller.fill_sampler import FillMeasurement, FillSampler
from powderbot.controller.lab.config import LabConfig
from powderbot.controller.load_aim import (
    AimedBand,
    aimed_band,
    classify_load,
    estimated_mass_mg,
    load_estimate_mg,
    visible_max_mg,
)
from powderbot.controller.manipulation import Manipulator
from powderbot.controller.modes import Mode, dispense_dynamics
from powderbot.controller.results import DispenseStep, JobRequest, JobResult, Outcome, ScoopAttempt
from powderbot.controller.scoop_loop import (
    ScoopParams,
    ScoopVerdict,
    carries_share,
    classify,
    corrected,
    floor_overs,
    initial_params,
    is_most_aggressive,
    limit_unders,
)
from powderbot.drivers.devices import Devices
from powderbot.drivers.errors import DeviceFault
from powderbot.drivers.lab.materials import Material, MaterialLibrary, builtin_library
from powderbot.drivers.protocols import DynamicsFactor, ScaleReading, ToolPose, Waypoint
from powderbot.models.flip_actions import DispenseContext, apply_incline, is_done
from powderbot.models.load_bands import LoadBands
from powderbot.statecharts.factory import build_machine
from powderbot.statecharts.model import WeighingEvent, WeighingModel

if TYPE_CHECKING:
    from powderbot.controller.scoop_planner import PlannedStroke, ScoopPlanner

log = structlog.get_logger("powderbot.controller")

FIXED_SCOOP = ScoopParams(40.0, 15.0)  # the baselines' fixed trajectory, Section 3.4
FINAL_STATES = ("idle", "held")


def validate_request(lab: LabConfig, request: JobRequest) -> None:
    """Refuse a job before anything moves: target range, tolerance, mode (JobRejected names the field)."""
    from powderbot.controller.results import JobRejected

    d = lab.dispense
    if not (isinstance(request.target_mg, (int, float)) and math.isfinite(request.target_mg)):
        raise JobRejected(f"target_mg must be a finite number, got {request.target_mg!r}", "target_mg")
    if not d.target_min_mg <= request.target_mg <= d.target_max_mg:
        raise JobRejected(
            f"target {request.target_mg} mg is outside this lab's range "
            f"[{d.target_min_mg}, {d.target_max_mg}] mg ({lab.source}, [dispense])",
            "target_mg",
        )
    if request.tolerance_mg is not None and not (0 < request.tolerance_mg <= request.target_mg):
        raise JobRejected(f"tolerance_mg must be in (0, target_mg], got {request.tolerance_mg}", "tolerance_mg")
    try:
        Mode.parse(request.mode)
    except ValueError as exc:
        raise JobRejected(str(exc), "mode") from None


class RetreatIncomplete(DeviceFault):
    """The safe retreat could not put the tool and container back: the cell needs the operator."""

    def __init__(self, message: str) -> None:
        super().__init__("controller", message)


class DispensePolicy(Protocol):
    def reset(self, context: DispenseContext | None = None) -> None: ...
    def act(self, w_current_mg: float, pitch_deg: float, w_goal_mg: float) -> Any: ...


@dataclass
class _JobState:
    """Working memory of the job in progress (what Algorithm 2 keeps in its variables)."""

    request: JobRequest
    mode: Mode
    result: JobResult
    params: ScoopParams
    last_fill: FillMeasurement | None = None
    verdict: ScoopVerdict | None = None
    exhausted: bool = False  # the next correction would take D outside its limits
    pitch_deg: float = 0.0
    w_current_mg: float = 0.0
    dispense_dynamics: DynamicsFactor = field(default_factory=DynamicsFactor)
    step_started_s: float = 0.0
    pending_action: tuple[tuple[float, float], float, float, float] | None = None
    aborted: bool = False
    depleted: bool = False
    fault: str = ""
    state_entered_s: float = 0.0
    vial: int = 0  # index into `locations.vials`
    needs_tare: bool = True  # False while topping up a vial already tared
    topups: int = 0  # rescoops for this vial after the spatula ran short
    episode_first_step: int = 0  # index of this dispense episode's first step
    goal_mg: float = 0.0  # issue 16's planner: the spoon load it plans the next stroke for ...
    need_mg: float = 0.0  # ... and the least a stroke must be predicted to take
    plan: PlannedStroke | None = None  # the stroke last planned (None: Algorithm 2 at point A)
    plan_unreachable: bool = False  # no feasible stroke is predicted to take need_mg: deplete, no stroke
    band: AimedBand | None = None  # `[scoop] aim = "load"`: the loads this job's scoops aim at
    mass_estimate_mg: float | None = None  # the last scoop's mass from its fill (None: saturated)
    at_limit_unders: int = 0  # the planner's largest stroke under-scooping, times in a row
    floor_overs: int = 0  # over-scoops with the goal at the band's low end, times in a row
    short_load: bool = False  # that stroke's scoop was accepted short of the dose: the vial is topped up


@dataclass
class BatchResult:
    """A batch job's answer: one result per vial dosed (or stopped at), and the vials never started."""

    results: list[JobResult]
    queued: list[JobRequest]


@dataclass
class _Spoon:
    """What the controller knows about the load on the spatula, from its fill and the balance."""

    fill: float = 0.0  # P_fill of the accepted scoop now on the blade
    load_mg: float | None = None  # its estimated mass when accepted (fill, else the planner's prediction)
    dispensed_mg: float = 0.0  # weighed out of it so far
    mg_per_fill: float | None = None  # learned when a scoop ran short: what a % of fill delivers
    flow_pitch_deg: float | None = None  # the steepest pitch at which this load still poured

    def remaining_mg(self) -> float | None:
        return None if self.mg_per_fill is None else self.fill * self.mg_per_fill - self.dispensed_mg


STALL_STEPS = 3  # steps in a row that add less than STALL_GAIN_MG ...
STALL_GAIN_MG = 0.3  # ... at a pitch steeper than where the load last poured: the spatula is spent
CONFIRM_S = 0.2  # a stable reading is trusted once a second one this much later agrees ...
CONFIRM_MG = 0.2  # ... within this (two digits of a 0.1 mg balance)
CONFIRM_MAX = 20  # confirmations before the latest stable reading is taken as it is
RACK_RADIUS_M = 0.10  # from a vial to another this close, the spatula crosses the rack without the transit climb


class WeighingController:
    """Runs weighing jobs on a set of devices; `run_job` is the whole procedure for one job."""

    state: str  # set by the statechart machine (nested names joined by "_")

    def __init__(
        self,
        lab: LabConfig,
        devices: Devices,
        policy: DispensePolicy,
        events: EventBus | None = None,
        scoop_planner: ScoopPlanner | None = None,
        materials: MaterialLibrary | None = None,
        load_bands: LoadBands | None = None,
    ) -> None:
        self.lab = lab
        # The powders jobs may name: their table features go to the policy and the load aim.
        self.materials = materials or builtin_library()
        # `[scoop] aim = "load"`: the policy's measured error against load (None: aim by fill).
        if load_bands is None and lab.scoop.aim == "load":
            from powderbot.controller.policies import load_bands_for

            lab_file = Path(lab.source)
            load_bands = load_bands_for(lab.scoop.load_bands, policy, lab_file.parent if lab_file.is_file() else None)
        self.load_bands = load_bands
        self.devices = devices
        self.policy = policy
        self.scoop_planner = scoop_planner  # issue 16: plans each stroke of adaptive modes on the height map
        self._warned_no_planner = False  # warned once, at the first adaptive job (fixed modes plan nothing)
        self.events = events or EventBus()
        self.clock = devices.clock
        self.hands = Manipulator(lab, devices.arm, devices.gripper)
        speedup = getattr(self.clock, "speedup", 1.0)
        model: WeighingModel = self  # the type check: the controller has every callback the chart names
        self.machine = build_machine(model, lab.watchdogs.model_dump(), time_scale=1.0 / speedup)
        self.job: _JobState | None = None
        self.holding_tool = False
        self.container_at_station = False
        self.last_result: JobResult | None = None
        self.held_reason = ""
        self._tare_task: asyncio.Task[ScaleReading] | None = None  # a tare running during the transfer
        self._queue: list[JobRequest] = []  # a batch's vials still to dose, after the current one
        self._done: list[JobResult] = []  # a batch's finished vials
        self._spoon = _Spoon()
        self.last_batch: BatchResult | None = None

    # --- public API ---------------------------------------------------------------------------
    async def power_on_if_needed(self) -> None:
        if self.state == "off":
            await self.fire(WeighingEvent.POWER_ON)
            await self.machine.wait_for("idle", "held")

    async def run_job(
        self, request: JobRequest, mode: Mode | None = None, start: ScoopParams | None = None
    ) -> JobResult:
        """Validate the job, run it to its end, and return the result (never raises on a fault).

        `start`: the first scoop's θ and D (what the store learned, `scoop_memory.learned_start`);
        used by adaptive modes when `[throughput] warm_start` is on.
        """
        self.validate(request)
        await self.power_on_if_needed()
        if self.state != "idle":
            raise RuntimeError(f"controller is {self.state}, not idle: clear it before starting a job")
        self.last_result = None
        await self.fire(WeighingEvent.START, job=request, mode=mode or Mode.parse(request.mode), start=start)
        if self.job is None and self.last_result is None:  # begin_job failed: the job never started
            raise RuntimeError(f"job {request.id} did not start (controller is {self.state})")
        await self.machine.wait_for(*FINAL_STATES)
        if self.last_result is None:
            raise RuntimeError(f"job {request.id} ended in {self.state} without a result")
        return self.last_result

    async def run_batch(
        self, requests: list[JobRequest], mode: Mode | None = None, start: ScoopParams | None = None
    ) -> BatchResult:
        """Dose one powder into `len(requests)` vials (`locations.vials`, in order) in one trip.

        The container and spatula stay out for the whole batch and the spatula is refilled only when
        it runs short. Returns one result per vial reached; on depletion, abort or fault the vials
        not yet started come back as `queued`.
        """
        self.validate_batch(requests)
        await self.power_on_if_needed()
        if self.state != "idle":
            raise RuntimeError(f"controller is {self.state}, not idle: clear it before starting a job")
        self.last_result = self.last_batch = None
        first = requests[0]
        mode = mode or Mode.parse(first.mode)
        await self.fire(WeighingEvent.START, job=first, mode=mode, start=start, batch=requests)
        if self.job is None and self.last_result is None:
            raise RuntimeError(f"job {first.id} did not start (controller is {self.state})")
        await self.machine.wait_for(*FINAL_STATES)
        if self.last_batch is None:
            raise RuntimeError(f"batch {first.id} ended in {self.state} without a result")
        return self.last_batch

    def validate_batch(self, requests: list[JobRequest]) -> None:
        """One powder, one mode, no more vials than the lab's rack holds; each target as `validate`."""
        from powderbot.controller.results import JobRejected

        if not requests:
            raise JobRejected("a batch needs at least one vial", "vials")
        if len(requests) > len(self.lab.locations.vials):
            raise JobRejected(
                f"{len(requests)} vials asked for, the lab file lists {len(self.lab.locations.vials)} "
                f"([locations] vials, {self.lab.source})",
                "vials",
            )
        for r in requests:
            self.validate(r)
            if r.material != requests[0].material or r.mode != requests[0].mode:
                raise JobRejected("a batch doses one powder in one mode", "vials")

    def validate(self, request: JobRequest) -> None:
        """Refuse a job before anything moves: target range, tolerance, mode."""
        validate_request(self.lab, request)
        self._material(request)

    def _material(self, request: JobRequest) -> Material:
        from powderbot.controller.results import JobRejected
        from powderbot.drivers.errors import ConfigError

        try:
            return self.materials.get(request.material)
        except ConfigError as exc:
            raise JobRejected(str(exc), "material") from None

    async def abort_job(self, reason: str = "aborted by operator") -> None:
        """Stop the job now: cancels the running stage, retreats safely, records `aborted` with `reason`."""
        if self.state.startswith("execute"):
            await self.fire(WeighingEvent.ABORT, reason=reason)

    async def clear_hold(self) -> None:
        """Operator acknowledgement: leave `held` for `idle`."""
        if self.state == "held":
            await self.fire(WeighingEvent.CLEAR)

    async def fire(self, event: WeighingEvent, **kwargs: Any) -> None:
        """Send an event to the statechart (`trigger` is bound onto this model by transitions)."""
        await self.trigger(event, **kwargs)  # type: ignore[attr-defined]

    # --- helpers -------------------------------------------------------------------------------
    @property
    def _job(self) -> _JobState:
        if self.job is None:
            raise RuntimeError("no job in progress")
        return self.job

    def _emit(self, kind: str, **data: Any) -> None:
        self.events.emit(kind, **data)

    def _durations(self, stage: str) -> None:
        job = self._job
        now = self.clock.now()
        job.result.durations_s[stage] = job.result.durations_s.get(stage, 0.0) + now - job.state_entered_s
        job.state_entered_s = now

    # --- machine-wide callbacks ----------------------------------------------------------------
    async def record_transition(self, event: EventData) -> None:
        state = self.state
        if self.job is not None:
            self.job.result.state_trace.append(state)
        self._emit("transition", state=state, trigger=event.event.name if event.event else None)
        if state in FINAL_STATES and self.job is not None:
            self._finish_job()

    def _finish_job(self) -> None:
        result = self._finish_vial()
        self.last_result = result
        self.last_batch = BatchResult([*self._done, result], list(self._queue))
        self._done, self._queue = [], []
        self.job = None
        self.events.job_id = None

    def _finish_vial(self) -> JobResult:
        """Close the current vial's result: its robot time, outcome and the `job_result` event."""
        job = self._job
        result = job.result
        result.total_s = self.clock.now() - result.started_at_s
        if job.fault:  # first: a fault, or an abort or depletion whose retreat failed
            result.outcome = Outcome.FAULT
            result.reason = job.fault
        elif job.aborted:
            result.outcome = Outcome.ABORTED
        elif job.depleted:
            result.outcome = Outcome.DEPLETED
            result.reason = result.reason or "source container depleted"
        elif result.error_mg is not None and abs(result.error_mg) <= result.tolerance_mg:
            result.outcome = Outcome.OK
        else:
            result.outcome = Outcome.OUT_OF_TOLERANCE
        self.last_result = result
        self._emit(
            "job_result",
            outcome=result.outcome.value,
            final_mg=result.final_mg,
            error_mg=result.error_mg,
            reason=result.reason,
            scoop_attempts=len(result.scoop_attempts),
            dispense_steps=len(result.dispense_steps),
            vial=job.vial,
        )
        return result

    # --- transition actions --------------------------------------------------------------------
    async def connect_devices(self, event: EventData) -> None:
        await self.devices.connect()
        await self.devices.gripper.activate()
        await self.devices.gripper.open()

    async def begin_job(self, event: EventData) -> None:
        request: JobRequest = event.kwargs["job"]
        mode: Mode = event.kwargs["mode"]
        tolerance = request.tolerance_mg or self.lab.dispense.tolerance_mg
        result = JobResult(request.id, request.material, request.target_mg, tolerance, mode.value)
        result.started_at_s = self.clock.now()
        params = initial_params(self.lab.scoop) if mode.adaptive else FIXED_SCOOP
        start: ScoopParams | None = event.kwargs.get("start")
        if mode.adaptive and start is not None and self.lab.throughput.warm_start and start.within(self.lab.scoop):
            params = start
        self.job = _JobState(request, mode, result, params, state_entered_s=self.clock.now())
        self.job.band = self._band(request)
        self._start_goal(self.job)
        batch: list[JobRequest] = event.kwargs.get("batch") or [request]
        self._queue, self._done, self._spoon = list(batch[1:]), [], _Spoon()
        self.events.job_id = request.id
        self._emit(
            "job_started",
            material=request.material,
            target_mg=request.target_mg,
            tolerance_mg=tolerance,
            mode=mode.value,
        )

    async def raise_aggression(self, event: EventData) -> None:
        self._adjust()

    async def lower_aggression(self, event: EventData) -> None:
        self._adjust()

    def _band(self, request: JobRequest) -> AimedBand | None:
        """The load band of this job's powder and target, when the lab aims by load."""
        if self.lab.scoop.aim != "load" or self.load_bands is None:
            return None
        material = self._material(request)
        band = self.load_bands.band(material, request.target_mg)
        aimed = aimed_band(band, request.target_mg, material.bulk_density_g_per_cm3, self.lab.scoop)
        self._emit("load_band", lo_mg=aimed.lo_mg, hi_mg=aimed.hi_mg, profile=aimed.profile,
                   expected_error_mg=band.expected_error_mg, curve_of=band.powder)  # fmt: skip
        return aimed

    def _start_goal(self, job: _JobState) -> None:
        planner_missing = self.lab.scoop.planner == "cem" and self.scoop_planner is None
        if job.mode.adaptive and planner_missing and not self._warned_no_planner:
            self._warned_no_planner = True
            log.warning(
                "scoop_planner_not_built",
                lab=self.lab.source,
                detail="[scoop] planner = cem, but this caller built no planner (see build_scoop_planner): "
                "Algorithm 2 alone",
            )
        if self.scoop_planner is not None and job.mode.adaptive:
            if job.band is not None:
                job.goal_mg = job.band.middle_mg
            else:
                job.goal_mg = self.scoop_planner.initial_goal_mg(job.request.target_mg)
            job.need_mg = job.request.target_mg  # a load short of the dose cannot dose it

    def _planning(self) -> bool:
        return self.scoop_planner is not None and self._job.mode.adaptive

    def _adjust(self) -> None:
        job = self._job
        assert job.verdict is not None
        if self.scoop_planner is not None and self._planning() and job.last_fill is not None:
            # The planner's correction: the fill verdict moves the goal, not θ and D.
            before_goal = job.goal_mg
            if job.band is not None:  # never aim below the band: a goal short of it cannot be accepted
                job.goal_mg = max(job.band.lo_mg, self.scoop_planner.corrected_goal_for_mass(
                    job.goal_mg, job.verdict, job.mass_estimate_mg, job.band.middle_mg
                ))  # fmt: skip
            else:
                job.goal_mg = self.scoop_planner.corrected_goal_mg(job.goal_mg, job.verdict, job.last_fill.p_fill)
            self._emit(
                "scoop_correction",
                verdict=job.verdict.value,
                goal_mg=job.goal_mg,
                previous_goal_mg=before_goal,
                need_mg=job.need_mg,
            )
            return
        before = job.params
        job.params = corrected(before, job.verdict, self.lab.scoop)
        self._emit(
            "scoop_correction",
            verdict=job.verdict.value,
            pitch_deg=job.params.pitch_deg,
            depth_mm=job.params.depth_mm,
            previous_pitch_deg=before.pitch_deg,
            previous_depth_mm=before.depth_mm,
        )

    async def record_depleted(self, event: EventData) -> None:
        job = self._job
        job.depleted = True
        n = len(job.result.scoop_attempts)
        where = f"θ={job.params.pitch_deg}°, D={job.params.depth_mm} mm"
        if job.plan_unreachable:
            why = (
                f"the scoop planner finds no stroke predicted to take {job.need_mg:.1f} mg anywhere in the "
                f"container (goal {job.goal_mg:.1f} mg; {n} attempts before)"
            )
        elif job.plan is not None and job.plan.at_limit:
            why = (
                f"under-scoop on the largest stroke the scoop planner finds ({job.plan.predicted_mg:.1f} mg "
                f"predicted for a goal of {job.plan.goal_mg:.1f} mg) after {n} attempts"
            )
        elif is_most_aggressive(job.params, self.lab.scoop):
            why = f"under-scoop at the most aggressive parameters ({where}) after {n} attempts"
        else:
            why = f"still under-scooping after {n} attempts (the limit, [scoop] max_attempts; last {where})"
        job.result.reason = f"source container depleted: {why}"
        self._emit("operator_alert", alert="source_depleted", message=job.result.reason)

    async def record_abort(self, event: EventData) -> None:
        reason = str(event.kwargs.get("reason") or "aborted by operator")  # or the daemon's shutdown
        if self.job is not None:
            self.job.aborted = True
            self.job.result.reason = reason
        self._emit("abort_requested", reason=reason)

    async def record_fault(self, event: EventData) -> None:
        error = event.kwargs.get("error")
        reason = f"{type(error).__name__}: {error}" if error is not None else "fault"
        if self.job is not None and isinstance(error, RetreatIncomplete):
            aborted = f"{self.job.result.reason or 'aborted by operator'}; "
            before = aborted if self.job.aborted else (f"{self.job.fault}; " if self.job.fault else "")
            self.job.fault = before + reason
        elif self.job is not None and not self.job.fault:
            self.job.fault = reason
        self.held_reason = reason
        self._emit("fault", reason=reason, origin=event.kwargs.get("origin"))

    async def clear_fault(self, event: EventData) -> None:
        self._emit("fault_cleared", reason=self.held_reason)
        self.held_reason = ""

    async def record_hold(self, event: EventData) -> None:
        self.held_reason = event.kwargs.get("reason") or "operator hold"
        self._emit("hold", reason=self.held_reason)

    # --- guards --------------------------------------------------------------------------------
    def is_scoop_accepted(self, event: EventData) -> bool:
        job = self._job
        if job.plan_unreachable:
            return False
        if job.verdict is ScoopVerdict.ACCEPTED or not job.mode.adaptive or job.short_load:
            return True
        # Algorithm 2 leaves the loop when D leaves its limits; on the over side it goes on to dispense.
        return job.verdict is ScoopVerdict.OVER and (job.exhausted or self._out_of_attempts())

    def is_source_depleted(self, event: EventData) -> bool:
        job = self._job
        spent = job.exhausted or self._out_of_attempts()
        return job.verdict is ScoopVerdict.UNDER and spent and not job.short_load

    def is_under_scoop(self, event: EventData) -> bool:
        return self._job.verdict is ScoopVerdict.UNDER

    def is_over_scoop(self, event: EventData) -> bool:
        return self._job.verdict is ScoopVerdict.OVER

    def _out_of_attempts(self) -> bool:
        return len(self._job.result.scoop_attempts) >= self.lab.scoop.max_attempts

    def is_dispense_finished(self, event: EventData) -> bool:
        job = self._job
        d = self.lab.dispense
        steps = len(job.result.dispense_steps) - job.episode_first_step
        done = is_done(job.w_current_mg, job.request.target_mg, steps, d.error_threshold_mg, d.episode_length)
        return done or (self._may_top_up() and self._ran_dry())

    def _ran_dry(self) -> bool:
        """This load poured before, yet STALL_STEPS steps at a steeper pitch added nothing: it is spent."""
        job = self._job
        flow = self._spoon.flow_pitch_deg
        steps = job.result.dispense_steps[job.episode_first_step :]
        if flow is None or len(steps) < STALL_STEPS + 1:
            return False
        recent = steps[-(STALL_STEPS + 1) :]
        gains = [b.reading_mg - a.reading_mg for a, b in zip(recent, recent[1:], strict=False)]
        return all(g < STALL_GAIN_MG for g in gains) and all(s.pitch_deg > flow + 1.0 for s in recent[1:])

    def _may_top_up(self) -> bool:
        """A batch's later vials (they dose from a load the earlier vials have spent) and a scoop accepted
        short of the dose. Otherwise a dose pours from a fresh accepted scoop, and refilling it mid-dose
        risks a dump."""
        job = self._job
        later_or_short = job.vial > 0 or job.short_load
        return later_or_short and job.topups < self.lab.throughput.max_topups and job.mode.adaptive

    def is_spatula_short(self, event: EventData) -> bool:
        """The episode ended more than the tolerance short (or the load ran dry short of E_threshold):
        refill the spatula and top the vial up."""
        job = self._job
        if not self._may_top_up():
            return False
        short = job.request.target_mg - job.w_current_mg
        return short > job.result.tolerance_mg or (short > self.lab.dispense.error_threshold_mg and self._ran_dry())

    def has_next_vial(self, event: EventData) -> bool:
        return bool(self._queue)

    def needs_rescoop(self, event: EventData) -> bool:
        """What is left on the spatula (as learned from a scoop that ran short) will not dose the next vial."""
        remaining = self._spoon.remaining_mg()
        return remaining is not None and remaining < self._job.request.target_mg

    def was_aborted(self, event: EventData) -> bool:
        return self.job is not None and self.job.aborted

    def was_depleted(self, event: EventData) -> bool:
        return self.job is not None and self.job.depleted

    # --- activities: the procedure -------------------------------------------------------------
    async def do_load_container(self, event: EventData) -> None:
        """Stage 1: take the source container from its holder to the scoop station by the camera."""
        loc = self.lab.locations
        if not self.container_at_station:
            await self.hands.pick(loc.container_holder, "container holder")
            await self.hands.place(loc.scoop_station, "scoop station")
            self.container_at_station = True
        self._durations("load_container")

    async def do_grasp_tool(self, event: EventData) -> None:
        """Stage 2: take the spatula from its holder."""
        if not self.holding_tool:
            self.hands.laden = False  # a parked spatula is brushed clean
            await self.hands.pick(self.lab.locations.tool_holder, "tool holder")
            self.holding_tool = True
        self._durations("grasp_tool")

    async def do_scoop(self, event: EventData) -> None:
        """Algorithm 2 line 4: SCOOP(θ, D) along eqn (1) from point A, then lift into view."""
        job = self._job
        job.step_started_s = self.clock.now()
        if self.scoop_planner is not None and self._planning():
            await self._planned_scoop(self.scoop_planner)
            return
        await self.hands.scoop(job.params.pitch_deg, job.params.depth_mm, self.lab.scoop.length_mm)

    async def _planned_scoop(self, planner: ScoopPlanner) -> None:
        """Issue 16: plan start point, θ, D and L on the bed's height map, then stroke; no stroke at all
        when nothing feasible is predicted to take what the job needs (do_measure then depletes)."""
        job = self._job
        plan = await planner.plan(job.goal_mg, job.need_mg)
        if plan is None:
            job.plan_unreachable = True
            self._emit("scoop_plan", reachable=False, goal_mg=job.goal_mg, need_mg=job.need_mg)
            return
        job.plan = plan
        job.params = ScoopParams(plan.pitch_deg, plan.depth_mm)
        self._emit(
            "scoop_plan",
            reachable=True,
            goal_mg=plan.goal_mg,
            predicted_mg=plan.predicted_mg,
            x_mm=plan.x_mm,
            y_mm=plan.y_mm,
            pitch_deg=plan.pitch_deg,
            depth_mm=plan.depth_mm,
            length_mm=plan.length_mm,
        )
        await self.hands.scoop(plan.pitch_deg, plan.depth_mm, plan.length_mm, start=plan.start)
        await self.hands.move([Waypoint(planner.view_pose())], "into the camera's view", self.hands.transfer_dynamics)

    async def do_measure(self, event: EventData) -> None:
        """Algorithm 2 line 5: MEASUREVOLUME() with the concurrent fill sampler (Algorithm 1)."""
        job = self._job
        if job.plan_unreachable:  # nothing was scooped: nothing to measure, the loop depletes
            job.verdict, job.exhausted = ScoopVerdict.UNDER, True
            return
        sampler = FillSampler(
            self.devices.camera,
            self.clock,
            self.lab.fill,
            self.lab.camera,
            on_sample=lambda s: self._emit(
                "fill_sample", index=s.index, p_fill=s.p_fill, low_confidence=s.low_confidence
            ),
            t_empty=self.lab.scoop.t_empty,
            t_clumps=self.lab.scoop.t_clumps,
        )
        measurement = await sampler.measure()
        job.last_fill = measurement
        density = self._material(job.request).bulk_density_g_per_cm3
        job.mass_estimate_mg = estimated_mass_mg(measurement.p_fill, density, self.lab.scoop)
        if job.band is not None and job.mode.adaptive:
            job.verdict = classify_load(job.mass_estimate_mg, job.band)
        else:
            job.verdict = classify(measurement.p_fill, self.lab.scoop.t_empty, self.lab.scoop.t_clumps)
        if self._planning():
            # The largest stroke the planner finds still under-scoops, again and again: the bed is spent.
            # One low reading (a misread fill on a carved bed) is not enough to call the container empty.
            at_limit = job.plan is not None and job.plan.at_limit
            job.at_limit_unders, job.exhausted = limit_unders(
                job.at_limit_unders, at_limit, job.verdict, self.lab.scoop.depletion_confirmations
            )
            mass = job.mass_estimate_mg
            job.short_load = (
                job.exhausted
                and job.band is not None
                and mass is not None
                and carries_share(mass, job.need_mg, self.lab.scoop.short_load_fraction)
            )
            if job.short_load:
                self._emit("scoop_short_accepted", mass_mg=job.mass_estimate_mg, need_mg=job.need_mg)
            # Over with the goal already at the band's low end: a lower goal is refused, so the next plan
            # may be this stroke again. After a retry, dispense it rather than repeat it to max_attempts.
            at_floor = job.band is not None and job.goal_mg <= job.band.lo_mg + 1e-9
            job.floor_overs, over_at_floor = floor_overs(
                job.floor_overs, at_floor, job.verdict, self.lab.scoop.floor_over_confirmations
            )
            job.exhausted = job.exhausted or over_at_floor
        else:
            job.exhausted = not corrected(job.params, job.verdict, self.lab.scoop).within(self.lab.scoop)
        attempt = ScoopAttempt(
            index=len(job.result.scoop_attempts) + 1,
            pitch_deg=job.params.pitch_deg,
            depth_mm=job.params.depth_mm,
            length_mm=job.plan.length_mm if job.plan is not None else self.lab.scoop.length_mm,
            p_fill=measurement.p_fill,
            samples=[s.p_fill for s in measurement.samples],
            verdict=job.verdict.value,
            low_confidence=measurement.low_confidence,
            duration_s=self.clock.now() - job.step_started_s,
        )
        job.result.scoop_attempts.append(attempt)
        self._emit("scoop_attempt", **{k: v for k, v in attempt.__dict__.items() if k != "samples"})
        if self.is_scoop_accepted(event):
            job.floor_overs = 0  # a top-up's scoop loop counts its own
            self._spoon.fill, self._spoon.dispensed_mg, self._spoon.flow_pitch_deg = measurement.p_fill, 0.0, None
            self._spoon.load_mg = self._load_estimate()
            self._durations("scoop_loop")

    async def do_transfer(self, event: EventData) -> None:
        """Stage 4: carry the loaded spatula, level, over the vial on the scale.

        With `[throughput] overlap_tare` the balance tares while the arm travels (the pan is still
        empty of this dose and the arm is away from it); prepare awaits that tare.
        """
        job = self._job
        if self.lab.throughput.overlap_tare and job.needs_tare and self._tare_task is None:
            self._tare_task = asyncio.create_task(
                self.devices.scale.tare(self.lab.dispense.settle_timeout_s), name="tare-during-transfer"
            )
            await asyncio.sleep(0)  # the tare is sent first: one call order, recorded and replayed alike
        target = self._vial_pose().with_pitch(0.0)
        here = await self.hands.pose()
        over_rack = math.hypot(here.x_m - target.x_m, here.y_m - target.y_m) <= RACK_RADIUS_M
        if self.lab.throughput.local_moves and over_rack and here.z_m >= target.z_m - 1e-6:
            # From the last vial to the next one of the rack: level the blade there, then straight across.
            path = [Waypoint(here.with_pitch(0.0)), Waypoint(target)]
            await self.hands.move(path, f"across the rack to vial {job.vial + 1}")
        else:
            await self.hands.go_to(target, f"transfer to vial {job.vial + 1}")
        profile = job.band.profile if job.band is not None else None
        name, job.dispense_dynamics = dispense_dynamics(job.mode, job.params.pitch_deg, self.lab.velocity, profile)
        job.result.dispense_velocity = name
        self._durations("transfer")

    async def do_prepare_dispense(self, event: EventData) -> None:
        """Algorithm 2 lines 24–26: tare (w ← 0), move to θ_dispensing, reset the policy."""
        job = self._job
        d = self.lab.dispense
        task, self._tare_task = self._tare_task, None
        if job.needs_tare:
            reading = await task if task is not None else await self.devices.scale.tare(d.settle_timeout_s)
            why = "tare"
        else:  # topping up after a rescoop: the balance still reads this vial's dose so far
            reading = await self.devices.scale.read_stable(d.settle_timeout_s)
            why = "top-up"
        job.needs_tare = False
        job.w_current_mg = reading.mass_mg
        job.episode_first_step = len(job.result.dispense_steps)
        self._emit("scale_reading", mass_mg=reading.mass_mg, stable=reading.stable, why=why)
        vial = self._vial_pose()
        await self.hands.move([Waypoint(vial.with_pitch(d.pitch_start_deg))], "dispense start", job.dispense_dynamics)
        job.pitch_deg = d.pitch_start_deg
        self.policy.reset(self._dispense_context(reading.mass_mg))

    def _load_estimate(self) -> float:
        """What the accepted scoop carries, as best the controller can tell (mg)."""
        job = self._job
        predicted = job.plan.predicted_mg if job.plan is not None else None
        if job.band is not None:
            return load_estimate_mg(job.mass_estimate_mg, job.band, predicted)
        if job.mass_estimate_mg is not None:
            return job.mass_estimate_mg
        density = self._material(job.request).bulk_density_g_per_cm3
        return predicted if predicted is not None else visible_max_mg(density, self.lab.scoop)

    def _dispense_context(self, start_mg: float) -> DispenseContext:
        """The policy's view of this episode: the load left on the spoon, the powder, the profile."""
        job, spoon = self._job, self._spoon
        carried = spoon.load_mg if spoon.load_mg is not None else self._load_estimate()
        left = max(0.0, carried - spoon.dispensed_mg)
        context = DispenseContext.for_material(
            self._material(job.request), left, job.dispense_dynamics.velocity, start_mg
        )
        self._emit("dispense_context", load_mg=left, velocity=context.velocity, start_mg=start_mg)
        return context

    async def do_dispense_step(self, event: EventData) -> None:
        """Lines 28–29: the policy's incline, then its shake, at the job's dispensing velocity."""
        job = self._job
        d = self.lab.dispense
        job.step_started_s = self.clock.now()
        action = self.policy.act(job.w_current_mg, job.pitch_deg, job.request.target_mg)
        new_pitch = apply_incline(job.pitch_deg, action.incline_deg, d.pitch_min_deg, d.pitch_max_deg)
        if new_pitch != job.pitch_deg:
            vial = self._vial_pose()
            await self.devices.arm.move_path([Waypoint(vial.with_pitch(new_pitch))], job.dispense_dynamics)
            job.pitch_deg = new_pitch
        shake_mm = action.shake_mm  # already 0 when shorter than the policy's minimum shake
        if shake_mm > 0.0:
            await self.devices.arm.shake(shake_mm / 1000.0, job.dispense_dynamics)
        job.pending_action = (tuple(action.raw), action.incline_deg, new_pitch, shake_mm)

    # Issue 17: the microphone's step listener, built at the first settle that listens.
    _listener: StepListener | None = None

    async def do_settle(self, event: EventData) -> None:
        """Line 29's weight: the settled reading after both actions of the step.

        With `[audio] settle`, a step the microphone heard nothing fall in is shortened (one
        stable reading, unconfirmed) or skipped (the last stable reading stands), unless it is the
        episode's first step or the loop would stop on it: every final mass is a stable reading.
        """
        job = self._job
        audio = self.lab.audio
        listener = self._step_listener()
        heard: float | None = None
        if listener is not None:
            if len(job.result.dispense_steps) == job.episode_first_step:
                listener.pause()  # a new episode: the audio since the last settle is not this step's
            heard = await listener.heard_mg()
        quiet = heard is not None and heard < audio.nothing_fell_mg
        if quiet and audio.settle == "skip" and not self._would_finish_at(job.w_current_mg, event):
            self._emit("audio_settle", heard_mg=heard, settle="skipped", mass_mg=job.w_current_mg)
            self._record_step(job.w_current_mg, event)
        else:
            reading = await self._settled_reading(confirm=not (quiet and audio.settle == "shorten"))
            if heard is not None:
                self._emit("audio_settle", heard_mg=heard, settle="shortened" if quiet else "full",
                           mass_mg=reading.mass_mg)
            gain = reading.mass_mg - job.w_current_mg
            self._spoon.dispensed_mg += gain
            if gain >= STALL_GAIN_MG:
                pitch = job.pending_action[2] if job.pending_action is not None else job.pitch_deg
                self._spoon.flow_pitch_deg = max(self._spoon.flow_pitch_deg or 0.0, pitch)
            job.w_current_mg = reading.mass_mg
            self._record_step(reading.mass_mg, event)
        if listener is not None:
            await listener.caught_up()  # the next step's audio starts where this settle ended

    def _step(self, reading_mg: float) -> DispenseStep:
        job = self._job
        assert job.pending_action is not None
        raw, incline, pitch, shake = job.pending_action
        return DispenseStep(
            index=len(job.result.dispense_steps) + 1,
            raw_action=(float(raw[0]), float(raw[1])),
            incline_deg=incline,
            pitch_deg=pitch,
            shake_mm=shake,
            reading_mg=reading_mg,
            error_mg=reading_mg - job.request.target_mg,
            duration_s=self.clock.now() - job.step_started_s,
        )

    def _record_step(self, reading_mg: float, event: EventData) -> None:
        job = self._job
        step = self._step(reading_mg)
        job.result.dispense_steps.append(step)
        job.result.final_mg = reading_mg
        job.result.error_mg = step.error_mg
        self._emit("dispense_step", **step.__dict__)
        if self.is_dispense_finished(event):
            self._durations("dispense")

    def _would_finish_at(self, reading_mg: float, event: EventData) -> bool:
        """Would the loop stop after a step that read `reading_mg`? (Asked before skipping its settle.)"""
        steps = self._job.result.dispense_steps
        steps.append(self._step(reading_mg))
        try:
            return self.is_dispense_finished(event)
        finally:
            steps.pop()

    def _step_listener(self) -> StepListener | None:
        """The microphone's listener when `[audio] settle` is on and the lab has a microphone."""
        microphone = self.devices.microphone
        if self.lab.audio.settle == "off" or microphone is None:
            return None
        if self._listener is None or self._listener.microphone is not microphone:
            source = Path(self.lab.source)
            lab_dir = source.parent if source.is_file() else None
            self._listener = StepListener.for_model(microphone, self.lab.audio, self.clock, lab_dir)
        return self._listener

    async def _settled_reading(self, confirm: bool = True) -> ScaleReading:
        """The balance's stable reading, confirmed by a second one CONFIRM_S later (`[throughput]
        confirm_stable`): a balance can call itself stable just as a load step begins to show, and a
        dose steered by that reading overshoots. `confirm=False`: the microphone heard nothing fall."""
        scale, timeout = self.devices.scale, self.lab.dispense.settle_timeout_s
        reading = await scale.read_stable(timeout)
        if not (confirm and self.lab.throughput.confirm_stable):
            return reading
        # Fixed arguments (no deadline arithmetic): a recorded session replays call for call.
        for _ in range(CONFIRM_MAX):
            await self.clock.sleep(CONFIRM_S)
            again = await scale.read_stable(timeout)
            if abs(again.mass_mg - reading.mass_mg) <= CONFIRM_MG:
                return again
            reading = again
        return reading

    def _vial_pose(self) -> ToolPose:
        return self.lab.locations.vials[self._job.vial].pose()

    async def record_topup(self, event: EventData) -> None:
        """The spatula ran short in this vial: learn what its scoop delivered, then rescoop."""
        job = self._job
        job.topups += 1
        job.need_mg = max(0.0, job.request.target_mg - job.w_current_mg)  # the rescoop need only top it up
        spoon = self._spoon
        if spoon.fill > 0.0 and spoon.dispensed_mg > 0.0:
            spoon.mg_per_fill = spoon.dispensed_mg / spoon.fill
        self._emit("spatula_short", vial=job.vial, mass_mg=job.w_current_mg, target_mg=job.request.target_mg)

    async def do_next_vial(self, event: EventData) -> None:
        """Batch: close this vial's result and start the next vial's, keeping tool, container and θ, D."""
        previous = self._job
        self._done.append(self._finish_vial())
        request = self._queue.pop(0)
        result = JobResult(
            request.id,
            request.material,
            request.target_mg,
            request.tolerance_mg or self.lab.dispense.tolerance_mg,
            previous.mode.value,
        )
        now = self.clock.now()
        result.started_at_s = now
        result.dispense_velocity = previous.result.dispense_velocity
        self.job = _JobState(
            request,
            previous.mode,
            result,
            previous.params,
            verdict=previous.verdict,
            dispense_dynamics=previous.dispense_dynamics,
            state_entered_s=now,
            vial=previous.vial + 1,
        )
        self.job.band = self._band(request)
        self._start_goal(self.job)
        self.events.job_id = request.id
        self._emit(
            "job_started",
            material=request.material,
            target_mg=request.target_mg,
            tolerance_mg=result.tolerance_mg,
            vial=previous.vial + 1,
        )

    async def do_unload(self, event: EventData) -> None:
        """Stage 6: spatula and container back to their holders, robot home."""
        await self._return_everything()
        self._durations("unload")

    async def _return_everything(self) -> None:
        loc = self.lab.locations
        if self.holding_tool:
            await self.hands.place(loc.tool_holder, "tool holder")
            self.holding_tool = False
            self.hands.laden = False
        if self.container_at_station:
            await self.hands.pick(loc.scoop_station, "scoop station")
            await self.hands.place(loc.container_holder, "container holder")
            self.container_at_station = False
        await self.hands.go_to(loc.home.pose(), "home")

    async def do_report_complete(self, event: EventData) -> None:
        job = self._job
        self._emit("job_complete", final_mg=job.result.final_mg, error_mg=job.result.error_mg)

    async def do_retreat(self, event: EventData) -> None:
        """Safe retreat: stop, recover, lift clear, then put things back if the devices allow it."""
        await self._cancel_tare()
        arm = self.devices.arm
        await arm.stop()
        await arm.recover()
        pose = await self.hands.pose()
        lifted = pose.with_position(pose.x_m, pose.y_m, max(pose.z_m, self.lab.locations.transit_z_m))
        await self.hands.move([Waypoint(lifted.with_pitch(0.0))], "retreat lift")
        self._emit("retreat", stage="lifted")
        try:
            await self._return_everything()
        except Exception as exc:
            # The tool or container may still be in the gripper: never go on to `idle` (and the next
            # job) from here. Raising takes the statechart's fault edge from retreat to `held`.
            self._emit("retreat", stage="stopped", reason=str(exc))
            raise RetreatIncomplete(f"retreat could not return the tool and container: {exc}") from exc
        self._emit("retreat", stage="home")

    async def _cancel_tare(self) -> None:
        task, self._tare_task = self._tare_task, None
        if task is None:
            return
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await task

    async def do_report_aborted(self, event: EventData) -> None:
        self._emit("job_aborted")

    async def do_alert_depleted(self, event: EventData) -> None:
        self.held_reason = self._job.result.reason if self.job else "source container depleted"
