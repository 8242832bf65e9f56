"""The daemon's job runner: a persistent queue, one job at a time, hold/resume and crash recovery.

Jobs run in submission order. The queue and every job's events live in the `JobStore` as they
happen, so a daemon killed mid-job finds the job `running` on its next start: it records it as
`interrupted` (with what its events say), starts the cell `held`, and moves nothing until an
operator resumes; the queued jobs behind it are untouched and run after the resume.

Each job gets a fresh `WeighingController` over devices built for its material. On a simulated
arm the lab persists across jobs (`SimStock`): each job gets a new world and an empty vial, but
its container starts where the last job of that material left it, and a job without a seed draws
the next one from the lab's seed stream; the store records each job's seed and starting container
(`sim`) so that it can be replayed. A depleted container stays depleted until an operator refills
it (`refill`), which the depletion alert asks for. The cell's statechart state outlives the job:
the last job's controller stays the "cell" (idle or held) until the next job starts, and before
the first job a `StandbyCell` runs the same chart. A job starts only from `idle`, so `held` always stops the queue.
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Callable, Coroutine
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Protocol, TypeVar

import structlog

from powderbot.controller.controller import DispensePolicy, WeighingController, validate_request
from powderbot.controller.events import EventBus
from powderbot.controller.lab.config import LabConfig
from powderbot.controller.lab.devices import SimStock, build_devices
from powderbot.controller.motion_audit import AuditedArm
from powderbot.controller.results import JobRejected, JobRequest, JobResult, Outcome
from powderbot.controller.scoop_planner import ScoopPlanner, build_scoop_planner, check_planner_setup
from powderbot.controller.service.batch import (
    BatchRequest,
    is_batch,
    rack_lab,
    single_request,
    validate_batch,
    vial_summaries,
)
from powderbot.controller.service.job_run import BatchEnd, finish_batch, power_on_failure, record_outcome
from powderbot.controller.service.recovery import interrupted_batch, interrupted_result
from powderbot.controller.service.standby import StandbyCell
from powderbot.controller.service.store import JobStore
from powderbot.controller.service.wire import Job, RefillResult, State
from powderbot.controller.sessions.record import start_recording
from powderbot.drivers.clock import FastForwardLoop, LoopClock, SimulatedTime
from powderbot.drivers.devices import Devices
from powderbot.drivers.errors import ConfigError, PowderbotError
from powderbot.drivers.faults import FaultsConfig
from powderbot.drivers.lab.materials import Material, MaterialLibrary
from powderbot.drivers.protocols import Clock
from powderbot.statecharts.model import WeighingEvent

log = structlog.get_logger("powderbot.daemon")


START_WAIT_WALL_S = 10.0  # how long abort waits for a just-started job to reach execute
T = TypeVar("T")


class JobNotFound(PowderbotError):
    """No job with that id in the store."""


class Conflict(PowderbotError):
    """The request is valid but not in the daemon's current state (cancel a running job, …)."""


@dataclass
class _JobRun:
    """What a running job has made that its end must see to, whichever thread it ran on."""

    world: Any = None  # the simulated world, until the stock keeps what was taken out of it
    controller: WeighingController | None = None
    injected: list[str] = field(default_factory=list)  # the faults injected into the job's devices


class Cell(Protocol):
    """What the daemon needs of whichever model carries the cell's statechart."""

    held_reason: str

    @property
    def state(self) -> str: ...
    async def fire(self, event: WeighingEvent, **kwargs: Any) -> None: ...


class Daemon:
    """Owns the queue and the cell; the HTTP API calls only the public methods here."""

    def __init__(
        self,
        lab: LabConfig,
        store: JobStore,
        library: MaterialLibrary,
        policy: DispensePolicy,
        clock: Clock | SimulatedTime,
        *,
        record_dir: Path | None = None,
        lab_dir: Path | None = None,
        faults: FaultsConfig | None = None,
    ) -> None:
        """`faults` (the daemon's fault option) replaces the lab file's `[faults]` for every job."""
        lab = lab if faults is None else lab.model_copy(update={"faults": faults})
        self.lab = lab = check_planner_setup(lab, recording=record_dir is not None)  # before any job
        self.record_dir = record_dir
        self.lab_dir = lab_dir
        self.store = store
        self.library = library
        self.policy = policy
        self.clock = clock
        self.events = EventBus(store, log_events=True)
        self.cell: Cell = StandbyCell(lab, self.events)
        self.controller: WeighingController | None = None  # the running job's controller
        self.current_job: str | None = None
        self.hold_pending: str | None = None  # operator asked to hold while a job ran
        self.abort_requested = False  # an abort came while the current job was still starting
        self._starting = False  # the current job is claimed but its controller not yet running
        self._wake = asyncio.Event()
        self._stopping = False
        self._shutdown_abort = False
        self._runner: asyncio.Task[None] | None = None
        self._job_task: asyncio.Task[None] | None = None
        # The simulated lab across jobs; its seed stream continues after the jobs already stored.
        self.stock: SimStock | None = (
            SimStock(lab, jobs_seeded=store.count()) if lab.devices.arm.driver == "sim" else None
        )
        self._job_material: str | None = None  # the running job's material (refill must wait for it)
        self._claiming: str | None = None  # the job whose claim is being written (cancel must wait)
        self._persisted_hold: str | None = None  # the hold reason the store has (None: not held)
        # SQLite work the daemon waits for runs on one worker thread, never on the event loop.
        self._db_pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="jobstore")
        self._loop: asyncio.AbstractEventLoop | None = None
        self._tasks: set[asyncio.Task[Any]] = set()
        # Simulated time: each job on its own FastForwardLoop paced at this many robot s per wall s.
        self._pace: float | None = None
        if isinstance(clock, SimulatedTime):
            if not lab.is_simulated:
                raise ConfigError("simulated time needs a fully simulated lab: real devices run in real time")
            self._pace = clock.speedup
        self._job_loop: asyncio.AbstractEventLoop | None = None  # the running job's loop (simulated time)
        self._start_lock = threading.Lock()  # the hand-over from building a job's devices to running it

    # --- lifecycle -----------------------------------------------------------------------------
    async def start(self, *, take_jobs: bool = True) -> None:
        """Recover from a crash (if any), bring the cell up (held again if it was held), take jobs.

        With `take_jobs=False` the queue waits for `take_jobs()`: the server calls it once its port
        is bound, so a daemon that cannot listen never claims a queued job."""
        self._loop = asyncio.get_running_loop()
        loop = self._loop
        self.events.bind_loop()  # subscribers are served here, whichever thread a job emits from

        def on_failure(message: str) -> None:  # from the store's writer thread
            loop.call_soon_threadsafe(self._store_failed, message)

        self.store.on_failure = on_failure
        self.store.start_writer()
        self._persisted_hold = await self._db(self.store.held_reason)
        interrupted = self._recover()  # its writes go to the background writer
        await self.cell.fire(WeighingEvent.POWER_ON)
        if interrupted:
            ids = ", ".join(interrupted)
            crash = f"job {ids} was interrupted by a daemon crash: make the cell safe, then resume"
            # An operator's hold (asked for before the crash) keeps its reason; the crash adds its own.
            earlier = self._persisted_hold
            reason = f"{earlier}; {crash}" if earlier and earlier != "held" else crash
            await self.cell.fire(WeighingEvent.HOLD, reason=reason)
        elif self._persisted_hold is not None:
            await self.cell.fire(WeighingEvent.HOLD, reason=self._persisted_hold)
        self._sync_hold()
        if self.store.failure is not None:
            self._store_failed(self.store.failure)
        await self._db(self.store.drain)  # the crash record and the hold are on disk before any request
        if take_jobs:
            self.take_jobs()

    def take_jobs(self) -> None:
        """Start the queue runner (once, after `start`): from now on queued jobs run in order."""
        if self._loop is None:
            raise RuntimeError("Daemon.take_jobs() before Daemon.start()")
        if self._runner is None:
            self._runner = self._loop.create_task(self._run_queue(), name="job-runner")
        self._wake.set()

    async def _db(self, fn: Callable[..., T], *args: Any) -> T:
        """Run a job-store call on the store's worker thread (the event loop never waits on SQLite).

        On simulated time (`FastForwardLoop`) it runs inline: a thread's wall time would let the
        simulated timers race past it (the same rule as the simulated arm's IK)."""
        loop = asyncio.get_running_loop()
        if isinstance(loop, FastForwardLoop):
            return fn(*args)
        return await loop.run_in_executor(self._db_pool, fn, *args)

    def _sync_hold(self) -> None:
        """Persist the cell's hold (or its absence) whenever it changed: a restart comes back held.

        A hold asked for while a job runs is persisted at once, so that it survives a shutdown
        (the job is aborted) or a crash (the job is interrupted) before the job ends."""
        if self.cell.state == "held":
            reason: str | None = self.cell.held_reason or "held"
        else:
            reason = self.hold_pending
        if reason != self._persisted_hold:
            self.store.set_hold(reason)
            self._persisted_hold = reason

    def _store_failed(self, message: str) -> None:
        """A store write failed (disk full, locked, I/O): alert, and hold the cell (after the running job)."""
        reason = f"{message}: free space (or release the database), then resume"
        log.error("store_write_failed", error=message)
        self._emit_for(self.current_job, "operator_alert", alert="store_write_failed", message=reason)
        if self.cell.state == "held":
            return
        if self.current_job is not None or self.cell.state != "idle":
            self.hold_pending = reason
        else:
            self._spawn(self._hold_now(reason))

    def store_unusable(self, exc: Exception) -> str:
        """A request found the job store unusable (SQLite raised: locked, full, read-only, corrupt):
        alert and hold as for a failed write; returns the one-line answer for the client (409)."""
        message = f"the job store {self.store.path} cannot be used ({exc})"
        if self.store.failure is None:
            self.store.failure = message
            self._store_failed(message)
        return f"{message}: free space, release or repair the database, then resume"

    async def _hold_now(self, reason: str) -> None:
        if self.cell.state == "idle" and self.current_job is None:
            await self.cell.fire(WeighingEvent.HOLD, reason=reason)
            self._sync_hold()

    def _spawn(self, coro: Any) -> None:
        task = asyncio.get_running_loop().create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def stop(self) -> None:
        """Shutdown: abort the running job (safe retreat), wait for its result to be stored, stop."""
        self._stopping = True
        self._wake.set()
        if self._job_task is not None and not self._job_task.done():
            self._shutdown_abort = True
            try:
                await self._abort_current()
            except Conflict:
                pass  # already ending on its own (retreat, unload): let it finish
            except TimeoutError:
                log.warning("shutdown_abort_timed_out", job_id=self.current_job)  # let it end on its own
            await asyncio.wait({self._job_task})
        if self._runner is not None:
            self._runner.cancel()
            await asyncio.gather(self._runner, return_exceptions=True)
        if self._tasks:
            await asyncio.gather(*self._tasks, return_exceptions=True)
        await self._db(self.store.drain)
        self._db_pool.shutdown(wait=True)

    def _recover(self) -> list[str]:
        """Mark jobs left `running` by a dead daemon as `interrupted`, with what their events say (one
        whose result was stored before the daemon died gets the status that result says)."""
        ids = []
        queued = self.store.with_status("queued")
        for job in self.store.with_status("running"):
            if job["outcome"] is not None:  # it ended and its result is stored; the daemon died before the status
                status = Outcome(job["outcome"]).job_status
                self.store.set_status(job["id"], status)
                self._emit_for(job["id"], "job_status", status=status)
                continue
            events, tolerance = self.store.events(job["id"]), self.lab.dispense.tolerance_mg
            if is_batch(job["request"]):
                record, remainder = interrupted_batch(BatchRequest.from_row(job["request"]), events, tolerance)
                if any(q["request"].get("remainder_of") == job["id"] for q in queued):
                    remainder = None  # the daemon died just after queueing it: once is enough
                else:
                    self._queue_remainder(remainder)
                result: JobResult = record
            else:
                result = interrupted_result(job, events, tolerance)
            self.store.record_result(result, "interrupted")
            self.store.set_status(job["id"], "interrupted", note=result.reason)
            self._emit_for(job["id"], "job_status", status="interrupted", reason=result.reason)
            log.warning("job_interrupted", job_id=job["id"], reason=result.reason)
            ids.append(job["id"])
        return ids

    # --- operator requests ---------------------------------------------------------------------
    def submit(self, request: JobRequest) -> Job:
        """Queue a job (a `BatchRequest`: one job for several vials) after the checks the
        controller would make; JobRejected names the field."""
        try:
            material = self.library.get(request.material)
        except ConfigError as exc:
            raise JobRejected(str(exc), "material") from None
        request = replace(request, material=material.name)
        if isinstance(request, BatchRequest):
            validate_batch(self.lab, request)
            if self.record_dir is not None:
                raise JobRejected(
                    "this daemon records every job as a session (--record), and a session holds one dose: "
                    "submit the vials as single jobs",
                    "vials",
                )
        else:
            validate_request(self.lab, request)
        if self.store.failure is not None:
            raise Conflict(f"{self.store.failure}: no job is accepted until space is freed and the cell resumed")
        self.store.add(request)
        extra = {"vials": len(request.vials)} if isinstance(request, BatchRequest) else {}
        self._emit_for(
            request.id, "job_status", status="queued", material=request.material, target_mg=request.target_mg, **extra
        )
        self._wake.set()
        return self.job(request.id)

    def _queue_remainder(self, remainder: BatchRequest | None) -> None:
        """Queue what a stopped batch left (it runs before the other queued jobs: see `_next_job`)."""
        if remainder is None:
            return
        self.store.add(remainder)
        self._emit_for(
            remainder.id,
            "job_status",
            status="queued",
            material=remainder.material,
            target_mg=remainder.target_mg,
            vials=len(remainder.vials),
            remainder_of=remainder.remainder_of,
        )
        log.info("batch_remainder_queued", job_id=remainder.id, remainder_of=remainder.remainder_of)

    def cancel(self, job_id: str) -> Job:
        job = self.job(job_id)
        if job_id == self._claiming:
            raise Conflict(f"job {job_id} is starting: abort it once it runs")
        if job["status"] != "queued":
            raise Conflict(f"job {job_id} is {job['status']}: only queued jobs can be cancelled (abort a running one)")
        self.store.set_status(job_id, "cancelled", note="cancelled by operator")
        self._emit_for(job_id, "job_status", status="cancelled")
        return self.job(job_id)

    async def abort(self) -> str:
        """Abort the running job: its activity is cancelled and the arm retreats (result `aborted`)."""
        return await self._abort_current()

    async def hold(self, reason: str = "") -> State:
        """Idle → held now; while a job runs, hold once it ends (a hold never interrupts motion)."""
        reason = reason or "operator hold"
        if self.cell.state == "held":
            return self.snapshot()
        if self.current_job is not None:
            self.hold_pending = reason
            self._sync_hold()
        elif self.cell.state == "idle":
            await self.cell.fire(WeighingEvent.HOLD, reason=reason)
            self._sync_hold()
        else:
            raise Conflict(f"the cell is {self.cell.state}; hold applies to an idle cell or a running queue")
        return self.snapshot()

    async def resume(self) -> State:
        """Held → idle and carry on with the queue; cancels a pending hold. Idempotent."""
        if self.store.failure is not None or self.store.pending:
            if not await self._db(self.store.retry):
                raise Conflict(f"still held: {self.store.failure}; free space (or release the database), then resume")
        self.hold_pending = None
        task = self._job_task
        if self._pace is not None and self.cell.state == "held" and task is not None and not task.done():
            await asyncio.wait({task})  # the job's controller is held on the job's loop: resume its successor
        if self.cell.state == "held":
            await self.cell.fire(WeighingEvent.RESUME)
        self._sync_hold()
        self._wake.set()
        return self.snapshot()

    def refill(self, material_name: str, mass_g: float | None = None) -> RefillResult:
        """The operator refilled a source container: the simulated lab's container holds `mass_g`
        (default: the lab file's fill) from the next job on. Never while a job uses that container."""
        try:
            material = self.library.get(material_name)
        except ConfigError as exc:
            raise JobRejected(str(exc), "material") from None
        if self.stock is None:
            raise Conflict("this lab's arm is real: refill the container by hand, then resume")
        if self.current_job is not None and self._job_material == material.name:
            raise Conflict(f"job {self.current_job} is using the {material.name} container: refill after it ends")
        before_g = self.stock.container_mass_g(material)
        try:
            after_g = self.stock.refill(material, mass_g)
        except ValueError as exc:
            raise JobRejected(str(exc), "mass_g") from None
        self._emit_for(None, "refill", material=material.name, before_g=before_g, container_mass_g=after_g)
        log.info("container_refilled", material=material.name, before_g=before_g, container_mass_g=after_g)
        return {"material": material.name, "before_g": before_g, "container_mass_g": after_g}

    def containers(self) -> dict[str, float]:
        """Grams in each simulated container a job has used (empty for a real lab)."""
        return self.stock.snapshot() if self.stock is not None else {}

    # --- views ---------------------------------------------------------------------------------
    def job(self, job_id: str) -> Job:
        job = self.store.get(job_id)
        if job is None:
            raise JobNotFound(f"no job {job_id!r}")
        return job

    def snapshot(self) -> State:
        """The cell as GET /state and the event stream's first event show it."""
        state = self.cell.state
        return {
            "state": state,
            "held": state == "held",
            "held_reason": self.cell.held_reason if state == "held" else "",
            "hold_pending": self.hold_pending is not None,
            "current_job": self.current_job,
            "queued": len(self.store.with_status("queued")),
            "lab": self.lab.name,
            "simulated": self.lab.is_simulated,
            "speedup": getattr(self.clock, "speedup", 1.0),
            "containers_g": self.containers(),
        }

    # --- the runner ----------------------------------------------------------------------------
    async def _run_queue(self) -> None:
        while not self._stopping:
            await self._wake.wait()
            self._wake.clear()
            while not self._stopping:
                if self.hold_pending is not None and self.cell.state == "idle":
                    reason, self.hold_pending = self.hold_pending, None
                    await self.cell.fire(WeighingEvent.HOLD, reason=reason)
                    self._sync_hold()
                if self.cell.state != "idle":
                    break
                job = self._next_job()
                if job is None:
                    break
                # Claimed here, synchronously and only if still queued: a cancel that lands before
                # this wins, and from here on an abort finds the job (see _abort_current).
                self._claiming = job["id"]
                try:
                    claimed = await self._db(self.store.claim, job["id"])
                finally:
                    self._claiming = None
                if self.store.failure is not None:
                    break  # _store_failed holds the cell
                if not claimed or self._stopping or self.cell.state != "idle":
                    if claimed:  # stopping or held meanwhile: back in the queue, it never started
                        self.store.set_status(job["id"], "queued")
                    continue
                self.current_job, self.abort_requested, self._starting = job["id"], False, True
                self._emit_for(job["id"], "job_status", status="running")
                self._job_task = asyncio.get_running_loop().create_task(self._run_job(job), name=f"job-{job['id']}")
                await asyncio.wait({self._job_task})

    def _next_job(self) -> Job | None:
        """The next job to run: a stopped batch's remainder first (it continues a job that was
        already running, on the rack positions it left), else the oldest queued job."""
        queued = self.store.with_status("queued")
        return next((j for j in queued if j["request"].get("remainder_of")), queued[0] if queued else None)

    async def _run_job(self, job: Job) -> None:
        """Run a job `_run_queue` has claimed (the store already says `running`).

        On simulated time (`SimulatedTime`) the job runs on its own paced `FastForwardLoop` in a
        worker thread: its robot time is that loop's, which the simulated devices' computing never
        advances, while this loop keeps serving the API in real time."""
        try:
            batch = BatchRequest.from_row(job["request"]) if is_batch(job["request"]) else None
            request = batch.vial_requests()[0] if batch is not None else single_request(job["request"])
        except (TypeError, ValueError, KeyError) as exc:  # a stored request this daemon cannot read
            unreadable = f"the stored request cannot be read ({type(exc).__name__}: {exc}); nothing moved"
            log.error("job_request_unreadable", job_id=job["id"], error=str(exc))
            self.store.set_status(job["id"], "failed", note=unreadable)
            self._emit_for(job["id"], "job_status", status="failed", note=unreadable)
            self.current_job = None
            return
        status: str = "failed"
        note: str | None = None
        run = _JobRun()
        try:
            material = self.library.get(request.material)
            self._job_material = material.name
            seed, container_g = request.seed, None
            if self.stock is not None:
                seed = self.stock.next_seed() if seed is None else seed
                container_g = self.stock.container_mass_g(material)
                self.store.record_sim(request.id, {"seed": seed, "container_mass_g": container_g})  # queued write
                self._emit_for(request.id, "sim_world", seed=seed, container_mass_g=container_g)
            drive = self._drive(request, batch, material, seed, container_g, run)
            if self._pace is None:
                status, note = await drive
            else:
                status, note = await asyncio.to_thread(self._drive_in_thread, drive)
        except Exception as exc:  # the job could not run (devices would not connect, …): record why
            note = f"{type(exc).__name__}: {exc}"
            log.exception("job_failed_to_run", job_id=request.id)
        finally:
            if run.world is not None and self.stock is not None:  # what was taken out stays out, whatever the outcome
                self.stock.keep(run.world)
            self._starting = False
            self._job_material = None
            if self._pace is not None and run.controller is not None:
                self.cell = StandbyCell.after(self.lab, self.events, run.controller, request.id)
            self._sync_hold()  # before the status: a crash between them must not lose the hold
            self.store.set_status(request.id, status, note=note)
            self._emit_for(request.id, "job_status", status=status, note=note)
            self.controller = None
            self.current_job = None
            self.abort_requested = False

    def _drive_in_thread(self, drive: Coroutine[Any, Any, T]) -> T:
        """Run `drive` to its end on a fresh paced FastForwardLoop (this is the job's thread)."""
        loop = FastForwardLoop(self._pace)
        try:
            with asyncio.Runner(loop_factory=lambda: loop) as runner:
                self._job_loop = loop
                return runner.run(drive)
        finally:
            self._job_loop = None

    async def _drive(
        self,
        request: JobRequest,
        batch: BatchRequest | None,
        material: Material,
        seed: int | None,
        container_g: float | None,
        run: _JobRun,
    ) -> tuple[str, str | None]:
        """Build the job's devices, run it, record its outcome; (status, note). On the job's loop."""
        threaded = self._pace is not None
        status: str = "failed"
        note: str | None = None
        devices: Devices | None = None
        clock: Clock = LoopClock() if threaded else self.clock  # type: ignore[assignment]

        def build() -> tuple[Devices, ScoopPlanner | None]:
            built = build_devices(self.lab, material, clock, seed=seed, container_mass_g=container_g)
            if built.sim is not None:  # the camera-noise bank (~0.3 s of CPU), not in power_on
                built.sim.camera.prepare()
            return built, build_scoop_planner(self.lab, material, built, seed, self.lab_dir)

        try:
            # Building the devices (a simulated world, its camera-noise bank) and loading the scoop
            # model is CPU work: off the API's loop (the job's own thread already is).
            devices, planner = build() if threaded else await asyncio.to_thread(build)
            run.injected = devices.injected_faults  # appended to as the job runs (drivers/faults.py)
            run.world = devices.sim.world if devices.sim is not None and self.stock is not None else None
            with self._start_lock:  # an abort from another thread sees either the flag or the controller
                if self.abort_requested:  # the last await before run_job: honour an abort that came meanwhile
                    return self._aborted_before_start(request, batch)
                if self.record_dir is not None and batch is None:  # a batch is never recorded (see submit)
                    devices = start_recording(
                        devices,
                        self.record_dir / request.id,
                        self.lab,
                        material,
                        request,
                        self.lab.dispense.policy_model,
                        self.lab_dir,
                        embed_policy=True,
                    )
                devices.arm = AuditedArm(devices.arm, self.events)
                # No await from here into run_job: an abort from now on reaches the controller.
                self._starting = False
                lab = self.lab if batch is None else rack_lab(self.lab, batch)
                controller = WeighingController(
                    lab, devices, self.policy, self.events, scoop_planner=planner, materials=self.library
                )
                self.controller = run.controller = controller
                self.cell = controller
            await controller.power_on_if_needed()
            results: list[JobResult] = []
            if controller.state != "idle":  # a device failed at power-on: the cell is held with its error
                result = power_on_failure(request, self.lab, controller.held_reason)
                self._emit_for(request.id, "job_result", outcome=result.outcome.value, reason=result.reason)
                results = [result]
            elif batch is not None:
                results = (await controller.run_batch(batch.vial_requests())).results
                result = results[-1]
            else:
                result = await controller.run_job(request)
            if run.world is not None and self.stock is not None:
                self.stock.keep(run.world)  # what was taken out stays out, whatever the outcome
                run.world = None
            end: BatchEnd | None = None
            if batch is not None:
                end = self._finish_batch(batch, results)
                status = end.status
            else:
                status = record_outcome(result, devices, self.store, final=False)
            if result.outcome is Outcome.DEPLETED:
                self._alert_refill(request.id, material.name, end)
            if self._shutdown_abort and result.outcome is Outcome.ABORTED:
                note = "aborted by daemon shutdown"
            if end is not None and end.remainder is not None:
                queued = f"{len(end.remainder.vials)} vial(s) queued as job {end.remainder.id}"
                note = f"{note}; {queued}" if note else queued
            return status, note
        finally:
            if run.injected:  # what the fault option did to this job, for the soak's audit and the operator
                self._emit_for(request.id, "faults_injected", kinds=list(run.injected))
            if devices is not None:
                await devices.close()

    def _finish_batch(self, batch: BatchRequest, results: list[JobResult]) -> BatchEnd:
        """Record a batch's vials; what it left (a depletion, fault or shutdown) is queued again,
        before the batch's own record names it (a crash in between is caught by `_recover`)."""
        end = finish_batch(batch, results, requeue=self._shutdown_abort or results[-1].outcome is not Outcome.ABORTED)
        self._queue_remainder(end.remainder)
        self.store.record_result(end.record, "running")  # _run_job writes end.status after the last event
        self._emit_for(
            batch.id,
            "batch_result",
            outcome=end.record.outcome.value,
            vials=vial_summaries(end.record),
            remainder=end.record.remainder,
        )
        return end

    def _alert_refill(self, job_id: str, material: str, end: BatchEnd | None = None) -> None:
        """The depletion alert asks for the operator's refill (then resume: the cell is held)."""
        how = (
            f"POST /refill {{\"material\": \"{material}\"}} or `powderbot refill --material {material}`"
            if self.stock is not None
            else "refill it by hand"
        )
        rest = ""
        if end is not None and end.remainder is not None:
            rest = (
                f" (the batch's {len(end.remainder.vials)} vial(s) left wait as job {end.remainder.id}, "
                "which runs first: cancel it to skip them)"
            )
        self._emit_for(
            job_id,
            "operator_alert",
            alert="refill_needed",
            material=material,
            message=f"the {material} container is depleted: {how}, then resume{rest}",
        )

    def _aborted_before_start(self, request: JobRequest, batch: BatchRequest | None = None) -> tuple[str, str]:
        """Record a job aborted while its devices were being built: nothing moved."""
        note = "aborted by daemon shutdown" if self._shutdown_abort else "aborted by operator"
        note += " before the job started (nothing moved)"
        tolerance = request.tolerance_mg if request.tolerance_mg is not None else self.lab.dispense.tolerance_mg
        result = JobResult(
            request.id, request.material, request.target_mg, tolerance, request.mode, Outcome.ABORTED, note
        )
        if batch is not None:
            end = self._finish_batch(batch, [result])
            log.info("job_aborted_before_start", job_id=request.id)
            rest = f"; {len(end.remainder.vials)} vial(s) queued as job {end.remainder.id}" if end.remainder else ""
            return "aborted", note + rest
        self.store.record_result(result, "running")  # _run_job writes "aborted" after the last event
        log.info("job_aborted_before_start", job_id=request.id)
        return "aborted", note

    async def _abort_current(self) -> str:
        with self._start_lock:  # against the job's thread handing over from building to running
            controller, job_id = self.controller, self.current_job
            if job_id is None:
                raise Conflict("no job is running")
            if controller is None:
                if not self._starting:
                    raise Conflict(f"job {job_id} is already ending")
                self.abort_requested = True  # still building its devices: it ends before anything moves
                return job_id
        if controller.job is None and controller.last_result is None:
            # run_job has not started the job yet (power-on): wait for it to reach execute
            await asyncio.wait_for(self._on_job_loop(controller.machine.wait_for("execute", "held")), START_WAIT_WALL_S)
        if not controller.state.startswith("execute"):
            raise Conflict(f"job {job_id} is already ending ({controller.state})")
        reason = "aborted by daemon shutdown" if self._shutdown_abort else "aborted by operator"
        await self._on_job_loop(controller.abort_job(reason))
        return job_id

    async def _on_job_loop(self, coro: Coroutine[Any, Any, T]) -> T:
        """Await `coro` on the running job's loop (its own thread on simulated time, else this one)."""
        if self._pace is None:
            return await coro
        loop, task = self._job_loop, self._job_task
        try:
            if loop is None or task is None:
                raise RuntimeError("no job loop")
            future = asyncio.wrap_future(asyncio.run_coroutine_threadsafe(coro, loop))
        except RuntimeError:  # the job's loop has closed: the job is ending
            coro.close()
            raise Conflict(f"job {self.current_job} is already ending") from None
        waiters: set[asyncio.Future[Any]] = {future, task}
        await asyncio.wait(waiters, return_when=asyncio.FIRST_COMPLETED)
        if not future.done():
            future.cancel()
            raise Conflict(f"job {self.current_job} is already ending")
        return future.result()

    def _emit_for(self, job_id: str | None, kind: str, **data: Any) -> None:
        """Emit an event for `job_id` whatever job the controller is on (from any thread)."""
        self.events.emit_for(job_id, kind, **data)
