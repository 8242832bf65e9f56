"""The daemon's API against its own OpenAPI document with schemathesis, as a user of it would run it:
`schemathesis run --checks all` with every phase (examples, coverage, fuzzing, stateful), against
a daemon subprocess on the simulated lab, once without a token and once with one.

Bounded in examples (`--max-examples`), not in time; the seed is fixed so a failure reproduces.
`tests/schemathesis.toml` says which operations may answer 422 to schema-valid data, and why.

The document states the lab's own limits (its powders as an enum, its target range, its rack), so
schema-valid submissions are jobs the daemon takes: the stateful phase creates jobs and follows
the links from each new job to the operations on it, and this test counts them.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path
from urllib.parse import urlsplit

import pytest

from powderbot.controller.service.client import Client, DaemonError
from tests import TESTS
from tests.lab_processes import daemon

TOKEN = "schemathesis-token-0123456789"
CONFIG = TESTS / "schemathesis.toml"
MAX_EXAMPLES = 10
SEED = 1


def run_schemathesis(url: str, tmp: Path, token: str | None) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "schemathesis.cli", "--config-file", str(CONFIG), "run", f"{url}/openapi.json"]
    cmd += ["--checks", "all", "--phases", "examples,coverage,fuzzing,stateful"]
    cmd += ["--max-examples", str(MAX_EXAMPLES), "--seed", str(SEED), "--workers", "1"]
    cmd += ["--generation-database", "none", "--no-color", "--report", "har", "--report-dir", str(tmp / "report")]
    if token is not None:
        cmd += ["--header", f"Authorization: Bearer {token}"]
    # A hang of the daemon would show here; the bound on the work is --max-examples.
    return subprocess.run(cmd, capture_output=True, text=True, timeout=900, cwd=tmp)


def summary(out: str) -> str:
    return out[out.find("=== SUMMARY"):] if "=== SUMMARY" in out else out[-6000:]


@pytest.mark.timeout(900)  # the run is bounded by --max-examples; two shared cores make it slow
@pytest.mark.parametrize("token", [None, TOKEN], ids=["no-token", "token"])
def test_schemathesis_all_checks_every_phase_is_green(tmp_path: Path, token: str | None) -> None:
    extra = ("--token", token) if token else ()
    with daemon(tmp_path, speedup=50.0, extra=extra) as url:
        spec = Client(url, token).openapi()
        # The document says what this daemon does: a bearer token only when it has one.
        assert ("security" in spec) == (token is not None)
        assert ("securitySchemes" in spec["components"]) == (token is not None)
        assert all(("401" in op["responses"]) == (token is not None and op.get("security") != [])
                   for item in spec["paths"].values() for op in item.values())
        if token is not None:
            with pytest.raises(DaemonError) as refused:
                Client(url).state()
            assert refused.value.status == 401
        material = spec["components"]["schemas"]["JobSubmission"]["properties"]["material"]
        assert set(material["enum"]) >= {"flour", "NaCl", "sugar"}, material  # the lab's library, not free text
        started = time.monotonic()
        result = run_schemathesis(url, tmp_path, token)
        elapsed_s = time.monotonic() - started
        client = Client(url, token)
        client.state()  # the daemon still answers after the run
        created = sum(1 for _ in client.iter_jobs(page_size=1000))  # this daemon's store began empty
    out = result.stdout + result.stderr
    assert result.returncode == 0, summary(out)
    assert "✅ Stateful" in out and "✅ Fuzzing" in out and "✅ Coverage" in out, summary(out)
    assert " passed" in out and "failed" not in summary(out), summary(out)
    # Schema-valid submissions were jobs the daemon took, and the stateful phase followed the
    # links from them (not only 404s on made-up ids).
    assert created >= 1, f"schemathesis created no job\n{summary(out)}"
    covered = next(line for line in out.splitlines() if "API Links:" in line)
    assert int(covered.split(":")[1].split("covered")[0]) > 0, covered
    posts = requests_sent(tmp_path / "report", "POST", "/jobs")
    assert posts >= created, (posts, created)
    print(f"schemathesis: {requests_sent(tmp_path / 'report')} requests ({posts} POST /jobs), {created} jobs created, "
          f"{elapsed_s:.0f} s; {covered.strip()}")


def requests_sent(report: Path, method: str | None = None, path: str | None = None) -> int:
    """Requests in the run's HAR report (those of `method` on `path`, when given)."""
    entries = [e["request"] for har in report.glob("har-*.json") for e in json.loads(har.read_text())["log"]["entries"]]
    return sum(
        1
        for r in entries
        if (method is None or r["method"] == method) and (path is None or urlsplit(r["url"]).path == path)
    )
