"""The daemon process: one event loop running the job runner and the HTTP API, until SIGTERM/SIGINT.

Shutdown is a normal outcome, not an error: the running job is aborted (its activity cancelled,
the arm retreated), its result stored, the HTTP streams closed, and the process exits 0.
"""

from __future__ import annotations

import asyncio
import errno
import ipaddress
import logging
import os
import signal
import sys
from dataclasses import dataclass
from pathlib import Path

import structlog
from aiohttp import web

from powderbot.controller.lab.config import LabConfig
from powderbot.controller.policies import load_policy
from powderbot.controller.service.api import CLOSING, GUARD, build_app
from powderbot.controller.service.daemon import Daemon
from powderbot.controller.service.limits import GuardedRunner
from powderbot.controller.service.loop_lag import LoopLagMonitor
from powderbot.controller.service.store import JobStore
from powderbot.drivers.clock import ScaledClock, SimulatedTime
from powderbot.drivers.errors import ConfigError
from powderbot.drivers.faults import FaultsConfig
from powderbot.drivers.lab.materials import MaterialLibrary
from powderbot.models import fill

log = structlog.get_logger("powderbot.server")


@dataclass(frozen=True)
class ServeOptions:
    lab: LabConfig
    lab_dir: Path | None  # relative policy paths in the lab file are resolved against it
    library: MaterialLibrary
    db: Path
    host: str
    port: int
    token: str | None
    speedup: float
    record_dir: Path | None = None  # record every job as a replayable session under this folder
    faults: FaultsConfig | None = None  # `--faults`: replaces the lab file's [faults] for every job


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name: it may resolve to anything


def check_exposure(host: str, token: str | None) -> None:
    """Loopback needs nothing; any other address only with a token (the API moves a robot)."""
    if not is_loopback(host) and not token:
        raise ConfigError(
            f"--host {host} is not a loopback address: give a token with --token, POWDERBOT_TOKEN "
            "or [daemon] token in the lab file (every request must then send Authorization: Bearer <token>)"
        )
    if token is not None and len(token) < 16:
        raise ConfigError("the daemon token must be at least 16 characters")


def listen_error(host: str, port: int, exc: BaseException) -> str:
    """One line for a failed bind: which address, and the system's reason without asyncio's wrapping."""
    code = getattr(exc, "errno", None)
    if isinstance(code, int) and code > 0:
        reason = os.strerror(code).lower()
    else:  # a resolver error (negative errno) or the IDNA codec's
        reason = getattr(exc, "strerror", None) or str(exc)
    hint = " (another daemon? choose another --port)" if code == errno.EADDRINUSE else ""
    return f"cannot listen on {host} port {port}: {reason}{hint}"


async def serve(options: ServeOptions) -> int:
    """Run until SIGTERM/SIGINT; returns the exit status (0 after an orderly shutdown)."""
    lab = options.lab
    check_exposure(options.host, options.token)
    logging.getLogger("transitions").setLevel(logging.ERROR)  # per-job "skip binding" notices
    fill.warm_up()  # OpenCV's one-time setup, before any request can wait behind it
    lag = LoopLagMonitor()
    lag.start()
    # WAL + NORMAL: every event survives a killed daemon (what recovery needs) without an fsync
    # per event, which costs ~5 ms of event-loop time each on an ordinary disk.
    store = JobStore(options.db, synchronous="NORMAL")
    daemon = Daemon(
        lab,
        store,
        options.library,
        load_policy(lab.dispense.policy_model, options.lab_dir),
        SimulatedTime(options.speedup) if lab.is_simulated else ScaledClock(options.speedup),
        record_dir=options.record_dir,
        lab_dir=options.lab_dir,
        faults=options.faults,
    )
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    await daemon.start(take_jobs=False)  # the queue starts only once the port is ours
    app = build_app(daemon, token=options.token, max_body_bytes=lab.daemon.max_body_bytes, lag=lag)
    runner = GuardedRunner(app, access_log=None, handle_signals=False)
    await runner.setup()
    try:
        try:
            await web.TCPSite(runner, options.host, options.port).start()
        except (OSError, UnicodeError) as exc:  # port in use or not ours, an unknown host
            await daemon.stop()  # nothing was claimed: the queue stays as it was
            raise ConfigError(listen_error(options.host, options.port, exc)) from None
        daemon.take_jobs()
        host, port = runner.addresses[0][:2]
        app[GUARD].bind(options.host, port)  # from now on only this address's Host is answered
        url = f"http://{host}:{port}" if ":" not in host else f"http://[{host}]:{port}"
        log.info(
            "daemon_listening",
            url=url,
            db=str(options.db),
            lab=lab.source,
            speedup=options.speedup,
            state=daemon.cell.state,
            auth=options.token is not None,
        )
        print(f"powderbot daemon listening on {url}", flush=True)  # the one stdout line: readiness
        await stop.wait()
        log.info("daemon_stopping", state=daemon.cell.state, current_job=daemon.current_job)
        await daemon.stop()
    finally:
        app[CLOSING].set()
        await runner.cleanup()
        await lag.stop()
        store.close()
    log.info("daemon_stopped")
    sys.stdout.flush()
    return 0
