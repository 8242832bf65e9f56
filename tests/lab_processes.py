"""The one harness for `powderbot` subprocesses in tests: a daemon on the simulated lab, `powderbot sila`.

`DaemonProcess` is a daemon on a job store of its own that outlives it (so a test can kill it and
start it again on the same store and port); `daemon()` is one for the length of a `with`. Every
start waits for the process's readiness line (with a hang guard, so a hung start fails instead of
blocking) and every stop ends the process whatever state it is in — SIGTERM, then SIGKILL — even
when the test body or the start itself failed. `STARTED` lists the daemons running now; the
`no_daemon_left_behind` fixture (tests/conftest.py) stops those a test started and left.
"""

from __future__ import annotations

import selectors
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

# Hang guards, never verdicts: on two shared cores importing the stack, or finishing a job's
# weighing before an orderly exit, can take minutes.
START_S = 600.0
WAIT_S = 600.0


def free_port() -> int:
    """A loopback TCP port that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _spawn(args: list[str], log: Path) -> tuple[subprocess.Popen[bytes], IO[bytes]]:
    stderr = open(log, "wb")  # noqa: SIM115 - closed by _end, after the child is gone
    proc = subprocess.Popen(
        [sys.executable, "-m", "powderbot.controller.cli.main", *args], stdout=subprocess.PIPE, stderr=stderr
    )
    return proc, stderr


def _readline(proc: subprocess.Popen[bytes], timeout_s: float) -> str:
    assert proc.stdout is not None
    deadline = time.monotonic() + timeout_s
    with selectors.DefaultSelector() as sel:
        sel.register(proc.stdout, selectors.EVENT_READ)
        while time.monotonic() < deadline:
            if sel.select(timeout=0.5):
                return proc.stdout.readline().decode()
            if proc.poll() is not None:
                return ""
    return ""


def _await_ready(proc: subprocess.Popen[bytes], args: list[str], log: Path, ready: str) -> str:
    line = _readline(proc, START_S)
    assert ready in line, f"{args[0]} did not start: {line!r}\n{log.read_text()[-3000:]}"
    return line.strip()


def _end(proc: subprocess.Popen[bytes], stderr: IO[bytes] | None) -> None:
    """SIGTERM, then SIGKILL if it does not exit; a no-op for a process that has exited."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(WAIT_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(WAIT_S)
    if stderr is not None:
        stderr.close()


@contextmanager
def powderbot_process(args: list[str], log: Path, ready: str) -> Iterator[tuple[subprocess.Popen[bytes], str]]:
    """Run `powderbot ARGS`; yields (process, readiness line) once it printed a line containing `ready`."""
    proc, stderr = _spawn(args, log)
    try:
        yield proc, _await_ready(proc, args, log, ready)
    finally:
        _end(proc, stderr)


@dataclass(eq=False)  # one daemon is itself only: STARTED finds it by identity
class DaemonProcess:
    """A `powderbot daemon` subprocess on the simulated lab, on a job store in `tmp` that outlives it."""

    tmp: Path
    speedup: float = 100.0
    token: str | None = None
    port: int = 0  # 0: any free port; fixed when a client must find the daemon again after a restart
    record: Path | None = None
    extra: tuple[str, ...] = ()  # more `powderbot daemon` options
    proc: subprocess.Popen[bytes] | None = None
    url: str = ""
    starts: int = field(default=0)
    _stderr: IO[bytes] | None = field(default=None, repr=False)

    @property
    def db(self) -> Path:
        return self.tmp / "jobs.sqlite"

    def args(self) -> list[str]:
        args = ["daemon", "--port", str(self.port), "--db", str(self.db), "--speedup", str(self.speedup)]
        args += ["--log-file", str(self.tmp / "daemon.jsonl")]
        if self.token:
            args += ["--token", self.token]
        if self.record:
            args += ["--record", str(self.record)]
        return [*args, *self.extra]

    def start(self) -> DaemonProcess:
        """Start (or start again) and wait for the readiness line, "... listening on URL"."""
        self.starts += 1
        if self._stderr is not None:  # the log of the run before a kill
            self._stderr.close()
        log = self.tmp / f"stderr-{self.starts}.txt"
        self.proc, self._stderr = _spawn(self.args(), log)
        if self not in STARTED:
            STARTED.append(self)
        try:
            line = _await_ready(self.proc, self.args(), log, " listening on http://")
        except BaseException:
            self.stop()  # a daemon that did not come up must not outlive the failed start
            raise
        self.url = line.rsplit(" on ", 1)[1].strip()
        return self

    def stop(self) -> None:
        """End the process whatever state it is in (SIGTERM, then SIGKILL); a no-op once it has exited."""
        if self.proc is not None:
            _end(self.proc, self._stderr)
            self._stderr = None
        if self in STARTED:
            STARTED.remove(self)

    def terminate(self) -> int:
        """SIGTERM, and the exit status of the orderly shutdown."""
        assert self.proc is not None
        self.proc.send_signal(signal.SIGTERM)
        return self.proc.wait(WAIT_S)

    def kill(self) -> None:
        """SIGKILL: a crash, no cleanup at all (the job store stays as it was)."""
        assert self.proc is not None
        self.proc.kill()
        self.proc.wait(WAIT_S)

    def headers(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.token}"} if self.token else {}


STARTED: list[DaemonProcess] = []  # the daemons started and not yet stopped, so that none outlives its test


def client_command(url: str, *args: str) -> subprocess.CompletedProcess[str]:
    """Run `powderbot ARGS --url URL` (a client command against a daemon) as a user would."""
    cmd = [sys.executable, "-m", "powderbot.controller.cli.main", *args, "--url", url]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=WAIT_S)


@contextmanager
def daemon(tmp: Path, speedup: float = 100.0, extra: tuple[str, ...] = ()) -> Iterator[str]:
    """A daemon on the simulated lab with its own job store for the length of the `with`; yields its URL."""
    d = DaemonProcess(tmp, speedup=speedup, extra=extra).start()
    try:
        yield d.url
    finally:
        d.stop()
