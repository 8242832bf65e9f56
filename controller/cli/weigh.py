"""`powderbot weigh`: run one weighing job, on the simulated lab unless the lab file says otherwise."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from powderbot.controller.cli.arg_types import positive_int
from powderbot.controller.cli.common import (
    from_schema,
    json_parent,
    lab_parent,
    materials_parent,
    number,
    seed_parent,
    use,
)
from powderbot.controller.cli.exit_codes import OUTCOME_EXIT
from powderbot.drivers.errors import ConfigError

if TYPE_CHECKING:  # the CLI's start-up imports only argparse; each command imports what it runs
    from powderbot.controller.events import Event, EventBus
    from powderbot.controller.lab.config import LabConfig
    from powderbot.controller.results import JobRequest, JobResult
    from powderbot.controller.scoop_planner import ScoopPlanner
    from powderbot.controller.service.store import JobStore
    from powderbot.drivers.devices import Devices
    from powderbot.drivers.lab.materials import Material




def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from powderbot.controller.modes import Mode
    from powderbot.drivers.replay.frames import FRAME_FORMATS

    p = subparsers.add_parser(
        "weigh",
        help="weigh out one dose (simulated lab by default)",
        description="Run one weighing job: load container, grasp tool, adaptive scoop loop, transfer, "
        "FLIP dispensing, unload. Exit 0 only when the dose is within tolerance.",
    )
    p.add_argument("--material", required=True, help="powder name or alias (flour, NaCl, sand, …)")
    p.add_argument("--target-mg", type=number(0, 100_000, lo_open=True), required=True, help="mass to dispense, mg")
    p.add_argument(
        "--tolerance-mg", type=from_schema("DispenseConfig", "tolerance_mg"), default=None,
        help="accepted |error| (default: lab file)",
    )
    use(p, lab_parent(help='lab file (default: the simulated lab)'))
    use(p, materials_parent(help='TOML file with extra [[material]] tables'))
    p.add_argument(
        "--mode",
        default="adaptive-dual",
        choices=[m.value for m in Mode],
        help="method of Tables 2–3 (default adaptive-dual)",
    )
    use(p, seed_parent(None, help='simulated lab seed (default: lab file)'))
    p.add_argument("--container-mass-g",
        type=from_schema("SimConfig", "container_mass_g"),
        default=None,
        help="simulated container's starting grams (default: full); with --seed, replays a daemon job's `sim`",
    )
    p.add_argument("--realtime", action="store_true", help="run the simulated lab in real time")
    p.add_argument(
        "--vials",
        type=positive_int,
        default=1,
        help="batch: dose the target into this many vials of [locations] vials in one trip (default 1)",
    )
    p.add_argument(
        "--baseline",
        action="store_true",
        help="turn the throughput savings off (fixed-gap fill sampling, one velocity, tare at the vial, "
        "no warm start, no top-up): today's method, for comparison",
    )
    p.add_argument(
        "--scoop-planner",
        default=None,
        choices=["algorithm2", "cem"],
        help="cem: plan each stroke (start point, θ, D, L) on the bed's height map with the scoop model, "
        "Algorithm 2's fill check still judging it (default: the lab file's [scoop] planner)",
    )
    p.add_argument(
        "--sim-bed",
        action="store_true",
        help="simulated lab: keep the bed as a height field the strokes carve (always on with the cem "
        "planner; for Algorithm 2 on the same bed)",
    )
    use(p, json_parent(help='print the result as one JSON object'))
    p.add_argument("--db", type=Path, default=None, help="results database (default: the lab file's)")
    p.add_argument("--quiet", action="store_true", help="no live progress")
    p.add_argument(
        "--record",
        type=Path,
        default=None,
        metavar="DIR",
        help="record every driver call, frames and a manifest into DIR (docs/replay.md)",
    )
    p.add_argument(
        "--record-frames",
        default="rois",
        choices=FRAME_FORMATS,
        help="frames of --record: rois (npz, ROIs only; default), full (npz), db3 (RealSense)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import asyncio

    from powderbot.controller.controller import validate_request
    from powderbot.controller.lab.config import load_lab
    from powderbot.controller.lab.logs import configure_logging
    from powderbot.controller.results import JobRequest
    from powderbot.controller.service.store import JobStore, json_safe
    from powderbot.drivers.clock import run_fast
    from powderbot.drivers.lab.materials import library_with

    configure_logging(json=False, level="WARNING")
    lab = load_lab(args.lab)
    if args.baseline:
        lab = lab.baseline()
    if args.scoop_planner is not None:
        lab.scoop = lab.scoop.model_copy(update={"planner": args.scoop_planner})
    args.library = library_with(args.materials)
    material = args.library.get(args.material)
    requests = [
        JobRequest(
            material=material.name,
            target_mg=args.target_mg,
            tolerance_mg=args.tolerance_mg,
            mode=args.mode,
            label="" if args.vials == 1 else f"vial {i + 1} of {args.vials}",
            seed=args.seed,
        )
        for i in range(args.vials)
    ]
    request = requests[0]
    validate_request(lab, request)  # before anything is built or recorded: a rejected job leaves nothing
    if args.vials > len(lab.locations.vials):
        raise ConfigError(f"--vials {args.vials}: the lab file lists {len(lab.locations.vials)} ([locations] vials)")
    if args.vials > 1 and args.record is not None:
        raise ConfigError("--record records one job: leave out --vials")
    if args.record is not None and args.record.exists() and not args.record.is_dir():
        raise ConfigError(f"--record {args.record}: is a file; record into a folder (new, or empty)")
    _check_planner(lab, request, args)
    if args.container_mass_g is not None and args.container_mass_g <= 0:
        raise ConfigError(f"--container-mass-g must be positive, got {args.container_mass_g}")
    simulated_time = lab.is_simulated and not args.realtime
    store = JobStore(args.db or Path(lab.results_db))
    try:
        results = (run_fast if simulated_time else asyncio.run)(_weigh(lab, material, requests, store, args))
    finally:
        store.close()
    for result in results:
        if args.json:
            print(json.dumps(json_safe(result.summary()), allow_nan=False))
        else:
            _print_result(result)
    if len(results) < len(requests) and not args.json:
        print(f"  {len(requests) - len(results)} vial(s) not started: left queued (see the job store)")
    return max(OUTCOME_EXIT[r.outcome.value] for r in results)


async def _weigh(
    lab: LabConfig, material: Material, requests: list[JobRequest], store: JobStore, args: argparse.Namespace
) -> list[JobResult]:
    """Run the job (or the batch, one request per vial); results in vial order, those reached."""
    import asyncio

    from powderbot.controller.controller import WeighingController
    from powderbot.controller.events import EventBus
    from powderbot.controller.lab.devices import build_devices
    from powderbot.controller.policies import load_policy
    from powderbot.controller.scoop_memory import learned_start
    from powderbot.controller.service.job_run import power_on_failure, record_outcome
    from powderbot.controller.sessions.record import start_recording
    from powderbot.drivers.clock import LoopClock

    request = requests[0]
    start = learned_start(store.recent(500), material.name, lab.scoop) if lab.throughput.warm_start else None
    events = EventBus(store, log_events=False)
    policy = load_policy(lab.dispense.policy_model, _lab_dir(args.lab))
    devices = build_devices(lab, material, LoopClock(), seed=request.seed, container_mass_g=args.container_mass_g)
    if args.record is not None:
        devices = start_recording(
            devices,
            args.record,
            lab,
            material,
            request,
            lab.dispense.policy_model,
            _lab_dir(args.lab),
            frames=args.record_frames,
        )
    planner = _scoop_planner(lab, material, devices, request, args)
    controller = WeighingController(lab, devices, policy, events, scoop_planner=planner, materials=args.library)
    controller.validate_batch(requests)
    for r in requests:
        store.add(r, status="running" if r is request else "queued")
    progress = None if args.quiet else asyncio.create_task(_show_progress(events))
    try:
        await controller.power_on_if_needed()
        if controller.state != "idle":  # a device failed at power-on: a fault with its own error, exit 3
            results = [power_on_failure(request, lab, controller.held_reason)]
        elif len(requests) == 1:
            results = [await controller.run_job(request, start=start)]
        else:
            results = (await controller.run_batch(requests, start=start)).results
    finally:
        if progress is not None:
            progress.cancel()
        await devices.close()
    for result in results:
        record_outcome(result, devices, store)
    return results


def _planner_choice(lab: LabConfig, args: argparse.Namespace, request: JobRequest | None = None) -> str:
    """The flag, else the lab's planner; a lab's `cem` leaves fixed modes and recordings to Algorithm 2
    (a fixed stroke plans nothing, and a session does not record the planner's height maps yet)."""
    if args.scoop_planner:
        return str(args.scoop_planner)
    if lab.scoop.planner == "cem" and request is not None:
        from powderbot.controller.modes import Mode

        if args.record is not None or not Mode.parse(request.mode).adaptive:
            return "algorithm2"
    return str(lab.scoop.planner)


def _check_planner(lab: LabConfig, request: JobRequest, args: argparse.Namespace) -> None:
    """Refuse what the planner cannot do before anything is built or recorded."""
    from powderbot.controller.modes import Mode

    if args.scoop_planner != "cem":
        return
    if not Mode.parse(request.mode).adaptive:
        raise ConfigError(f"--scoop-planner cem plans the adaptive scoop loop; mode {request.mode} has a fixed stroke")
    if args.record is not None:
        raise ConfigError("--record does not record the planner's height maps yet: leave out --scoop-planner cem")


def _scoop_planner(
    lab: LabConfig, material: Material, devices: Devices, request: JobRequest, args: argparse.Namespace
) -> ScoopPlanner | None:
    """Issue 16's planner when `--scoop-planner cem` (or `[scoop] planner = "cem"`); the simulated
    bed becomes a carved height field for it (and for `--sim-bed`)."""
    from powderbot.controller.lab.surface import carve_sim_bed

    if _planner_choice(lab, args, request) != "cem":
        if args.sim_bed:
            carve_sim_bed(devices)
        return None
    from powderbot.controller.scoop_planner import build_scoop_planner

    return build_scoop_planner(lab, material, devices, request.seed, _lab_dir(args.lab))


def _lab_dir(path: Path | None) -> Path | None:
    return None if path is None else path.resolve().parent


async def _show_progress(events: EventBus) -> None:
    """One line per stage, scoop attempt and dispense step, on stderr."""
    queue = events.subscribe()
    try:
        while True:
            line = _progress_line(await queue.get())
            if line:
                print(line, file=sys.stderr, flush=True)
    finally:
        events.unsubscribe(queue)


def _progress_line(event: Event) -> str | None:
    d = event.data
    if (
        event.kind == "transition"
        and d.get("state")
        and "scoopLoop" not in d["state"]
        and "dispense_" not in d["state"]
    ):
        return f"· {d['state']}"
    if event.kind == "scoop_attempt":
        return (
            f"  scoop {d['index']}: θ={d['pitch_deg']:.0f}° D={d['depth_mm']:.0f} mm "
            f"P_fill={d['p_fill']:.1f}% → {d['verdict']}"
        )
    if event.kind == "dispense_step":
        return (
            f"  dispense {d['index']}: pitch {d['pitch_deg']:.1f}° shake {d['shake_mm']:.1f} mm "
            f"→ {d['reading_mg']:.1f} mg (error {d['error_mg']:+.1f})"
        )
    if event.kind in ("fault", "operator_alert"):
        return f"! {event.kind}: {d.get('reason') or d.get('message')}"
    return None


def _print_result(result: JobResult) -> None:
    final = "—" if result.final_mg is None else f"{result.final_mg:.1f} mg"
    error = "" if result.error_mg is None else f" (error {result.error_mg:+.2f} mg)"
    print(
        f"{result.material}: target {result.target_mg:g} ± {result.tolerance_mg:g} mg → {final}{error}: "
        f"{result.outcome.value}"
    )
    if result.reason:
        print(f"  reason: {result.reason}")
    print(
        f"  scoop attempts {len(result.scoop_attempts)}, dispense steps {len(result.dispense_steps)} "
        f"({result.dispense_velocity or '—'} velocity), robot time {result.total_s:.0f} s, job {result.job_id}"
    )
