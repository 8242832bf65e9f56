"""Peer tests: the OpenAPI document judged by openapi-spec-validator, and driven by a client that
openapi-python-client generates from it, against a real daemon on the simulated lab.

The generated client is what an integrator gets from our `/openapi.json` without reading our code:
it must build, its models must parse what the daemon answers, and its operations must round-trip.
It drops the PNG and SVG responses (it has no model for images), so those are not called here.
Both tools are pinned in the `test` extra.
"""

from __future__ import annotations

import importlib
import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

pytest.importorskip("openapi_spec_validator", reason="peer test needs openapi-spec-validator (test extra)")
pytest.importorskip("openapi_python_client", reason="peer test needs openapi-python-client (test extra)")

from openapi_spec_validator import validate  # noqa: E402

from powderbot.controller.service.api import openapi  # noqa: E402
from tests.lab_processes import daemon  # noqa: E402


def test_the_document_is_valid_openapi() -> None:
    validate(openapi())  # raises OpenAPIValidationError naming the first fault


@pytest.fixture(scope="module")
def generated(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ModuleType]:
    """`openapi-python-client generate` on our document; yields the imported package."""
    tmp = tmp_path_factory.mktemp("client")
    (tmp / "spec.json").write_text(json.dumps(openapi()))
    # no post hooks: it would run ruff on the output, which is not what is tested here
    (tmp / "config.yml").write_text("post_hooks: []\npackage_name_override: pbclient\n")
    done = subprocess.run(
        [sys.executable, "-m", "openapi_python_client", "generate", "--path", "spec.json", "--config", "config.yml",
         "--meta", "none", "--output-path", "pbclient"],
        cwd=tmp, capture_output=True, text=True, timeout=300, check=False,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    sys.path.insert(0, str(tmp))
    try:
        yield importlib.import_module("pbclient")
    finally:
        sys.path.remove(str(tmp))
        for name in [n for n in sys.modules if n == "pbclient" or n.startswith("pbclient.")]:
            del sys.modules[name]


@pytest.fixture(scope="module")
def url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    with daemon(tmp_path_factory.mktemp("daemon"), speedup=200.0) as u:
        yield u


def _op(pkg: ModuleType, name: str) -> Any:
    return importlib.import_module(f"{pkg.__name__}.api.default.{name}")


def test_the_generated_client_holds_submits_lists_cancels_and_resumes(generated: ModuleType, url: str) -> None:
    """Held first, so the job stays queued and nothing here waits on the simulated lab."""
    models = importlib.import_module("pbclient.models")
    client = generated.Client(base_url=url, raise_on_unexpected_status=True)
    with client:
        state = _op(generated, "hold_cell").sync(client=client, body=models.HoldRequest(reason="peer test"))
        assert isinstance(state, models.State) and (state.held or state.hold_pending)
        created = _op(generated, "submit_job").sync(
            client=client, body=models.JobSubmission(material="flour", target_mg=15.0, label="openapi peer")
        )
        assert isinstance(created, models.JobCreated), created
        job = _op(generated, "get_job").sync(created.id, client=client)
        assert isinstance(job, models.Job) and job.id == created.id and job.status.value == "queued"
        page = _op(generated, "list_jobs").sync(client=client, limit=10)
        assert isinstance(page, models.JobPage) and created.id in [j.id for j in page.jobs]
        events = _op(generated, "get_job_events").sync(created.id, client=client)
        assert isinstance(events, models.JobEvents)
        cancelled = _op(generated, "cancel_job").sync(created.id, client=client)
        assert isinstance(cancelled, models.Job) and cancelled.status.value == "cancelled"
        refused = _op(generated, "submit_job").sync_detailed(
            client=client, body=models.JobSubmission(material="flour", target_mg=-5.0)
        )
        assert refused.status_code == 422 and isinstance(refused.parsed, models.Problem)
        assert "target_mg" in json.dumps(refused.parsed.to_dict())
        resumed = _op(generated, "resume_cell").sync(client=client)
        assert isinstance(resumed, models.State) and not resumed.held
        metrics = _op(generated, "get_metrics").sync(client=client)
        assert isinstance(metrics, models.Metrics)
        spec = _op(generated, "get_open_api").sync(client=client)
        assert isinstance(spec, models.OpenAPI) and spec.to_dict()["openapi"].startswith("3.")


def test_generation_names_the_image_responses_it_drops(tmp_path: Path) -> None:
    """The documented limit of this client: image responses are omitted, and it says so."""
    (tmp_path / "spec.json").write_text(json.dumps(openapi()))
    (tmp_path / "config.yml").write_text("post_hooks: []\n")
    done = subprocess.run(
        [sys.executable, "-m", "openapi_python_client", "generate", "--path", "spec.json", "--config", "config.yml",
         "--meta", "none", "--output-path", "out"],
        cwd=tmp_path, capture_output=True, text=True, timeout=300, check=False,
    )
    assert done.returncode == 0
    assert "image/svg+xml" in done.stdout + done.stderr


def test_the_pictures_come_through_the_generated_client_by_the_documented_raw_call(
    generated: ModuleType, url: str
) -> None:
    """docs/daemon.md: the generated operations drop PNG and SVG, but their raw answer keeps the bytes."""
    models = importlib.import_module("pbclient.models")
    client = generated.Client(base_url=url)
    with client:
        job_id = _op(generated, "submit_job").sync(
            client=client, body=models.JobSubmission(material="sugar", target_mg=10.0)
        ).id
        answer = _op(generated, "get_job_plot").sync_detailed(job_id, client=client)
        assert answer.status_code == 200 and answer.parsed is None
        assert answer.content.startswith(b"\x89PNG\r\n\x1a\n")
        svg = client.get_httpx_client().get("/statechart.svg")
        assert svg.status_code == 200 and svg.headers["content-type"].startswith("image/svg+xml") and "<svg" in svg.text
        _op(generated, "cancel_job").sync_detailed(job_id, client=client)  # if still queued; it may have run
