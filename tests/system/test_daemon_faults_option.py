"""`powderbot daemon --faults`: the fault option reaches every job the daemon runs."""

from __future__ import annotations

import time
from pathlib import Path

from powderbot.controller.service.client import Client
from tests.lab_processes import daemon


def test_a_silent_scale_injected_from_the_command_line_ends_the_job_as_a_fault(tmp_path: Path) -> None:
    with daemon(tmp_path, speedup=50.0, extra=("--faults", "scale_silent=1.0", "--fault-seed", "3")) as url:
        client = Client(url, None, timeout_s=30.0)
        job_id = client.submit("sugar", 15.0)["id"]
        deadline = time.monotonic() + 120.0
        while (finished := client.job(job_id))["status"] in ("queued", "running"):
            assert time.monotonic() < deadline, finished
            time.sleep(0.2)
    assert finished["status"] == "failed", finished
    assert finished["outcome"] == "fault", finished


def test_a_bad_fault_spec_is_refused_at_start(tmp_path: Path) -> None:
    import subprocess
    import sys

    result = subprocess.run(
        [sys.executable, "-m", "powderbot.controller.cli.main", "daemon", "--port", "0", "--db",
         str(tmp_path / "j.sqlite"), "--faults", "scale_melted=0.5"],
        capture_output=True, text=True, timeout=60,
    )
    assert result.returncode == 2
    assert "scale_melted" in result.stderr
