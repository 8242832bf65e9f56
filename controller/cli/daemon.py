"""`powderbot daemon` and its clients: submit, jobs, job, cancel, abort, hold, resume, refill, watch, plot.

The clients use the public `powderbot.controller.service.client.Client`, with `--url` (default
$POWDERBOT_URL or http://127.0.0.1:8765) and a token from `--token-file`, $POWDERBOT_TOKEN or `--token`
(the last is visible to every user of the machine in the process list, /proc/PID/cmdline).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from powderbot.controller.cli.arg_types import daemon_url, finite_float, port_number, seed_int, token_args
from powderbot.controller.cli.common import (
    from_schema,
    integer,
    json_parent,
    lab_parent,
    materials_parent,
    number,
    seed_parent,
    use,
)
from powderbot.controller.cli.exit_codes import EXIT_FAILED, EXIT_OK, job_exit
from powderbot.drivers.errors import ConfigError

if TYPE_CHECKING:  # the CLI's start-up imports only argparse; each command imports what it runs
    from powderbot.controller.service.client import Client, Job


FINISHED = ("done", "failed", "aborted", "cancelled", "interrupted")


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    _register_daemon(subparsers)
    _register_clients(subparsers)


# --- the daemon --------------------------------------------------------------------------------
def _register_daemon(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = subparsers.add_parser(
        "daemon",
        help="run the controller and its HTTP API (simulated lab by default)",
        description="Take weighing jobs over HTTP and run them one at a time, in order. Loopback only "
        "unless a token is configured. SIGTERM/SIGINT abort the running job safely and exit 0.",
    )
    use(p, lab_parent(help='lab file (default: the simulated lab)'))
    use(p, materials_parent(help='TOML file with extra [[material]] tables'))
    p.add_argument("--host", default=None, help="address to bind (default: [daemon] host, 127.0.0.1)")
    p.add_argument("--port", type=port_number, default=None, help="port (default: [daemon] port, 8765; 0 picks one)")
    p.add_argument("--db", type=Path, default=None, help="job store (default: the lab file's results_db)")
    p.add_argument("--log-file", type=Path, default=None, help="also write JSON-line logs here")
    p.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    token_args(p, default=os.environ.get("POWDERBOT_TOKEN") or None, fallback="$POWDERBOT_TOKEN, then [daemon] token")
    p.add_argument("--speedup",
        type=from_schema("SimConfig", "speedup"),
        default=None,
        help="simulated robot time per wall second (default: [sim] speedup; real devices: 1)",
    )
    p.add_argument(
        "--record",
        type=Path,
        default=None,
        metavar="DIR",
        help="record every job as a replayable session in DIR/<job id>/ (see docs/replay.md)",
    )
    p.add_argument(
        "--faults",
        default=None,
        metavar="SPEC",
        help="inject faults into every job: 'random', 'none', or 'kind=rate,...' (replaces the lab's [faults])",
    )
    p.add_argument("--fault-seed", type=seed_int, default=0, help="seed of the injected faults (default 0)")
    p.set_defaults(func=_run_daemon)


def _run_daemon(args: argparse.Namespace) -> int:
    import asyncio

    from powderbot.controller.lab.config import load_lab
    from powderbot.controller.lab.logs import configure_logging
    from powderbot.controller.service.server import ServeOptions, serve
    from powderbot.drivers.faults import parse_faults
    from powderbot.drivers.lab.materials import library_with

    configure_logging(json=True, level=args.log_level, file=args.log_file)
    lab = load_lab(args.lab)
    if args.speedup is not None and not lab.is_simulated and args.speedup != 1.0:
        raise ConfigError("--speedup applies to a fully simulated lab only: real devices run in real time")
    if args.speedup is not None and args.speedup <= 0:
        raise ConfigError(f"--speedup must be positive, got {args.speedup}")
    if args.record is not None and args.record.exists() and not args.record.is_dir():
        raise ConfigError(f"--record {args.record}: not a directory")
    speedup = (args.speedup or lab.sim.speedup) if lab.is_simulated else 1.0
    options = ServeOptions(
        lab=lab,
        lab_dir=None if args.lab is None else args.lab.resolve().parent,
        library=library_with(args.materials),
        db=args.db or Path(lab.results_db),
        host=args.host or lab.daemon.host,
        port=lab.daemon.port if args.port is None else args.port,
        token=args.token or lab.daemon.token,  # --token, --token-file or $POWDERBOT_TOKEN first
        speedup=speedup,
        record_dir=args.record,
        faults=None if args.faults is None else parse_faults(args.faults, args.fault_seed),
    )
    return asyncio.run(serve(options))


def _client_args(p: argparse.ArgumentParser) -> None:
    from powderbot.controller.service.client import DEFAULT_URL

    p.add_argument(
        "--url",
        type=daemon_url,
        default=os.environ.get("POWDERBOT_URL") or DEFAULT_URL,
        help=f"daemon URL (default $POWDERBOT_URL or {DEFAULT_URL})",
    )
    token_args(p, default=os.environ.get("POWDERBOT_TOKEN") or None, fallback="$POWDERBOT_TOKEN")
    use(p, json_parent(help="print the daemon's JSON answer"))


def _register_clients(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from powderbot.controller.modes import Mode

    p = subparsers.add_parser("submit", help="queue a weighing job (or a batch, --vials) on a running daemon")
    p.add_argument("--material", required=True, help="powder name or alias")
    dose = p.add_mutually_exclusive_group(required=True)
    dose.add_argument("--target-mg", type=number(0, 100_000, lo_open=True), help="mass to dispense, mg")
    dose.add_argument(
        "--vials",
        type=_vial_targets,
        metavar="MG,MG,…",
        help="a batch: these targets (mg) into the rack's vials in order, in one trip",
    )
    p.add_argument(
        "--tolerance-mg", type=from_schema("DispenseConfig", "tolerance_mg"), default=None,
        help="accepted |error| (default: lab file)",
    )
    p.add_argument("--mode", default="adaptive-dual", choices=[m.value for m in Mode])
    p.add_argument("--label", default="", help="free text kept with the job")
    use(p, seed_parent(None, help='simulated lab seed'))
    p.add_argument("--wait", action="store_true", help="follow the job until it ends (exit status as `watch`)")
    _client_args(p)
    p.set_defaults(func=_submit)

    p = subparsers.add_parser("jobs", help="list the daemon's jobs (the most recent --limit, oldest first)")
    p.add_argument("--status", default=None, help="only jobs with this status")
    p.add_argument(
        "--limit", type=integer(0, 100_000), default=50, help="how many of the most recent jobs (default 50; 0: all)"
    )
    _client_args(p)
    p.set_defaults(func=_jobs)

    p = subparsers.add_parser("job", help="show one job and its result")
    p.add_argument("id")
    _client_args(p)
    p.set_defaults(func=_job)

    p = subparsers.add_parser("cancel", help="cancel a queued job")
    p.add_argument("id")
    _client_args(p)
    p.set_defaults(func=lambda a: _refusable(a, lambda c: c.cancel(a.id), _job_text))

    p = subparsers.add_parser("abort", help="abort the running job (the arm retreats)")
    _client_args(p)
    p.set_defaults(func=lambda a: _refusable(a, lambda c: c.abort(), _abort_text))

    p = subparsers.add_parser("hold", help="hold the cell: no job starts until resume")
    p.add_argument("--reason", default="", help="why (shown in the daemon's state)")
    _client_args(p)
    p.set_defaults(func=lambda a: _refusable(a, lambda c: c.hold(a.reason), state_text))

    p = subparsers.add_parser("resume", help="leave held and carry on with the queue")
    _client_args(p)
    p.set_defaults(func=lambda a: _refusable(a, lambda c: c.resume(), state_text))

    p = subparsers.add_parser("refill", help="tell the daemon a source container was refilled (simulated lab)")
    p.add_argument("--material", required=True, help="powder name or alias")
    p.add_argument(
        "--mass-g", type=from_schema("SimConfig", "container_mass_g"), default=None,
        help="grams now in it (default: the lab file's fill)",
    )
    _client_args(p)
    p.set_defaults(func=_refill)

    p = subparsers.add_parser("watch", help="follow the daemon's events with a progress display")
    p.add_argument("--job", default=None, help="follow one job and exit when it ends")
    _client_args(p)
    p.set_defaults(func=_watch)

    p = subparsers.add_parser("plot", help="plot a job's mass against time to a PNG (from the daemon)")
    p.add_argument("id", help="job id")
    p.add_argument("--out", type=Path, default=None, help="PNG file to write (default: <id>.png)")
    _client_args(p)
    p.set_defaults(func=_plot)


def _client(args: argparse.Namespace) -> Client:
    from powderbot.controller.service.client import Client

    return Client(args.url, args.token)


def _print(args: argparse.Namespace, data: dict[str, Any], text: str) -> None:
    print(json.dumps(data) if args.json else text)


def _vial_targets(text: str) -> list[float]:
    """`--vials 15,20,15`: one positive finite target per vial."""
    targets = [finite_float(part.strip()) for part in text.split(",")]
    if any(t <= 0 for t in targets):
        raise argparse.ArgumentTypeError(f"every vial's target must be positive, got {text!r}")
    return targets


def _submit(args: argparse.Namespace) -> int:
    options = {"tolerance_mg": args.tolerance_mg, "mode": args.mode, "label": args.label, "seed": args.seed}
    client = _client(args)
    if args.vials is not None:
        job = client.submit_batch(args.material, args.vials, **options)
    else:
        job = client.submit(args.material, args.target_mg, **options)
    _print(args, dict(job), job["id"])
    if args.wait:
        args.job = job["id"]
        return _watch(args)
    return EXIT_OK


def _jobs(args: argparse.Namespace) -> int:
    """The most recent `--limit` jobs (following the cursors), printed oldest first."""
    client = _client(args)
    jobs = []
    for job in client.iter_jobs(status=args.status, order="desc", page_size=min(args.limit or 200, 200)):
        jobs.append(job)
        if args.limit and len(jobs) >= args.limit:
            break
    jobs.reverse()
    lines = [f"{'id':<13} {'status':<12} {'outcome':<17} {'material':<10} {'target':>8} {'final':>8}  label"]
    for job in jobs:
        req = job["request"]
        final = "—" if job.get("final_mg") is None else f"{job['final_mg']:.1f}"
        outcome = job.get("outcome") or "—"  # `done` says the job ran to the end; the outcome says how it went
        lines.append(
            f"{job['id']:<13} {job['status']:<12} {outcome:<17} {req['material']:<10} {req['target_mg']:>8g} "
            f"{final:>8}  {req.get('label', '')}"
        )
    _print(args, {"jobs": jobs}, "\n".join(lines))
    return EXIT_OK


def _job(args: argparse.Namespace) -> int:
    job = _client(args).job(args.id)
    _print(args, dict(job), _job_text(job))
    return EXIT_OK


def _job_text(job: Job | dict[str, Any]) -> str:
    req = job["request"]
    result: Mapping[str, Any] = job.get("result") or {}
    final = "—" if result.get("final_mg") is None else f"{result['final_mg']:.1f} mg"
    error = "" if result.get("error_mg") is None else f" (error {result['error_mg']:+.2f} mg)"
    text = f"job {job['id']}: {job['status']}; {req['material']} {req['target_mg']:g} mg → {final}{error}"
    if job.get("outcome"):
        text += f", outcome {job['outcome']}"
    reason = job.get("note") or result.get("reason")
    text += f"\n  {reason}" if reason else ""
    for vial in result.get("vials", []):  # a batch: one line per vial
        mass = "—" if vial["final_mg"] is None else f"{vial['final_mg']:.1f} mg"
        error = "" if vial["error_mg"] is None else f" (error {vial['error_mg']:+.2f} mg)"
        queued = f" as job {vial['queued_as']}" if vial.get("queued_as") else ""
        text += f"\n  vial {vial['vial']} (rack {vial['rack']}): {vial['target_mg']:g} mg → {mass}{error}, "
        text += f"{vial['status']}{queued}"
    return text


def state_text(state: dict[str, Any]) -> str:
    """The cell's state for a person: held or not and why, a pending hold, the job, the queue, the stock."""
    if state.get("held"):
        head = f"cell held: {state.get('held_reason') or 'no reason given'}"
    elif state.get("hold_pending"):
        head = f"hold pending: the cell holds once job {state.get('current_job')} ends"
    elif state.get("current_job"):
        head = f"cell running job {state['current_job']} ({state.get('state')})"
    else:
        head = f"cell {state.get('state')}"
    queued = state.get("queued", 0)
    text = f"{head}; {queued} job{'s' if queued != 1 else ''} queued"
    stock = state.get("containers_g") or {}
    if stock:
        text += "\n  containers: " + ", ".join(
            f"{name} {grams:.1f} g" if isinstance(grams, int | float) else f"{name} —" for name, grams in stock.items()
        )
    return text


def _abort_text(data: dict[str, Any]) -> str:
    job = data.get("aborting")
    return f"aborting job {job}: the arm retreats; `powderbot watch --job {job}` follows it to the end"


def _refusable(
    args: argparse.Namespace, action: Callable[[Client], Any], text: Callable[[dict[str, Any]], str]
) -> int:
    """Run one client call; the daemon's 409 (not possible now) is exit 1 with its reason."""
    from powderbot.controller.service.client import DaemonError

    try:
        data = dict(action(_client(args)))
    except DaemonError as exc:
        if exc.status != 409:
            raise
        print(f"powderbot: refused: {exc.detail}", file=sys.stderr)
        return EXIT_FAILED
    _print(args, data, text(data))
    return EXIT_OK


def _refill(args: argparse.Namespace) -> int:
    """POST /refill; the cell stays held after a depletion until `powderbot resume`."""
    from powderbot.controller.service.client import DaemonError

    try:
        data = _client(args).refill(args.material, args.mass_g)
    except DaemonError as exc:
        if exc.status != 409:
            raise
        print(f"powderbot: refused: {exc.detail}", file=sys.stderr)
        return EXIT_FAILED
    text = f"{data['material']}: {data['before_g']:.3f} g → {data['container_mass_g']:.3f} g"
    _print(args, dict(data), text)
    return EXIT_OK


def _plot(args: argparse.Namespace) -> int:
    """GET /jobs/{id}/plot.png into a file; prints its path."""
    png = _client(args).job_plot(args.id)
    out: Path = args.out or Path(f"{args.id}.png")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(png)
    _print(args, {"id": args.id, "plot": str(out), "bytes": len(png)}, str(out))
    return EXIT_OK


WATCH_RECONNECT_S = 30.0  # how long `watch` keeps trying to get back to a daemon that went away


def _watch(args: argparse.Namespace) -> int:
    """Follow the event stream; if it breaks off, reconnect and resume after the last event seen."""
    from powderbot.controller.service.client import DaemonError, DaemonUnavailable

    client = _client(args)
    query = f"?job={args.job}" if args.job else ""
    last_seq: int | None = None
    connected, deadline = False, 0.0  # deadline: when to stop reconnecting (0: connected now)
    while True:
        try:
            for kind, data in client.stream(f"/events{query}", last_event_id=last_seq):
                connected, deadline = True, 0.0
                if kind == "closing":  # an orderly shutdown of the daemon
                    print(data.get("reason", "the daemon closed the stream"), file=sys.stderr)
                    return EXIT_OK
                if isinstance(data.get("seq"), int):
                    last_seq = data["seq"]
                if (status := _watch_event(client, args, kind, data)) is not None:
                    return status
        except DaemonUnavailable as exc:
            if not connected or isinstance(exc, DaemonError):  # an answer (404: no such job) is final
                raise
            deadline = deadline or time.monotonic() + WATCH_RECONNECT_S
            if time.monotonic() > deadline:
                raise
            print(f"lost the daemon ({exc}); reconnecting …", file=sys.stderr, flush=True)
            time.sleep(1.0)


def _watch_event(client: Client, args: argparse.Namespace, kind: str, data: dict[str, Any]) -> int | None:
    """Show one event; the exit status once the followed job has finished, else None."""
    if kind == "state":  # connected: a job may have ended before we subscribed
        print(f"daemon {data['state']}" + (f" ({data['held_reason']})" if data.get("held_reason") else ""))
        if args.job and (job := client.job(args.job))["status"] in FINISHED:
            return _finished(job)
        return None
    if args.json:
        print(json.dumps(data), flush=True)
    elif (line := watch_line(kind, data)) is not None:
        print(line, flush=True)
    if args.job and kind == "job_status" and data["data"]["status"] in FINISHED:
        return _finished(client.job(args.job))
    return None


def _finished(job: Job) -> int:
    print(_job_text(job))
    return job_exit(job["status"], job.get("outcome"))


def watch_line(kind: str, event: dict[str, Any]) -> str | None:
    """One display line per job status, stage, scoop attempt and dispense step (None: not shown)."""
    d, job = event.get("data", {}), event.get("job_id") or "-"
    if kind == "job_status":
        return f"[{job}] {d['status']}" + (f": {d['note']}" if d.get("note") else "")
    if kind == "transition" and d.get("state"):
        return f"[{job}] · {d['state']}"
    if kind == "scoop_attempt":
        return (
            f"[{job}]   scoop {d['index']}: θ={d['pitch_deg']:.0f}° D={d['depth_mm']:.0f} mm "
            f"P_fill={d['p_fill']:.1f}% → {d['verdict']}"
        )
    if kind == "dispense_step":
        target = d["reading_mg"] - d["error_mg"]
        filled = 0 if target <= 0 else max(0, min(20, round(20 * d["reading_mg"] / target)))
        return (
            f"[{job}]   dispense {d['index']}: [{'#' * filled}{'.' * (20 - filled)}] "
            f"{d['reading_mg']:.1f}/{target:g} mg (error {d['error_mg']:+.1f})"
        )
    if kind in ("fault", "operator_alert", "hold"):
        return f"[{job}] ! {kind}: {d.get('reason') or d.get('message')}"
    return None
