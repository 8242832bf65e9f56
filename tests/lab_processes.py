"""Subprocesses for the integration tests: a `powderbot daemon` on the simulated lab, `powderbot sila`.

Each is a context manager that waits for the process's readiness line (with a deadline, so a hung
start fails instead of blocking) and always stops the process on exit — SIGTERM, then SIGKILL —
even when the test body or the start itself failed.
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
from pathlib import Path

START_S = 60.0  # two shared cores: importing the stack can take a while


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextmanager
def powderbot_process(args: list[str], log: Path, ready: str) -> Iterator[tuple[subprocess.Popen[bytes], str]]:
    """Run `powderbot ARGS`; yields (process, readiness line) once it printed a line containing `ready`."""
    stderr = open(log, "wb")  # noqa: SIM115 - closed below, after the child is gone
    proc = subprocess.Popen(
        [sys.executable, "-m", "powderbot.controller.cli.main", *args], stdout=subprocess.PIPE, stderr=stderr
    )
    try:
        assert proc.stdout is not None
        line = _readline(proc, START_S)
        assert ready in line, f"{args[0]} did not start: {line!r}\n{log.read_text()[-3000:]}"
        yield proc, line.strip()
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(10)
        stderr.close()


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


@contextmanager
def daemon(tmp: Path, speedup: float = 100.0, extra: tuple[str, ...] = ()) -> Iterator[str]:
    """A daemon on the simulated lab with its own job store; yields its URL."""
    args = ["daemon", "--port", "0", "--db", str(tmp / "jobs.sqlite"), "--speedup", str(speedup)]
    args += ["--log-file", str(tmp / "daemon.jsonl"), *extra]
    with powderbot_process(args, tmp / "daemon-stderr.txt", " listening on http://") as (_, line):
        yield line.rsplit(" on ", 1)[1].strip()
