"""The HTTP API as clients expect it, against a real daemon subprocess on the simulated lab:
Idempotency-Key, RFC 9457 problems, cursor pages, the OpenAPI document matching what the server
returns, cross-site refusals (Origin, Host, text/plain), and the public sync and async clients."""

from __future__ import annotations

import asyncio
import http.client
import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, cast
from urllib.parse import urlsplit

import jsonschema_rs
import pytest

from powderbot.controller.service import wire
from powderbot.controller.service.client import AsyncClient, Client, DaemonError
from powderbot.controller.service.integrations.daemon_jobs import JobRefused, submit
from tests.lab_processes import client_command, daemon

PROBLEM_KEYS = {"type", "title", "status", "detail", "field", "errors"}


@pytest.fixture(scope="module")
def url(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    with daemon(tmp_path_factory.mktemp("api"), speedup=200.0) as u:
        yield u


@pytest.fixture(scope="module")
def spec(url: str) -> dict[str, Any]:
    return Client(url).openapi()


def raw(
    url: str, method: str, path: str, body: bytes | None = None, **headers: str
) -> tuple[int, dict[str, str], bytes]:
    """One request with exactly these headers (no client library adds any)."""
    parts = urlsplit(url)
    assert parts.hostname is not None, url
    conn = http.client.HTTPConnection(parts.hostname, parts.port, timeout=30)
    try:
        conn.putrequest(method, path, skip_host=True, skip_accept_encoding=True)
        conn.putheader("Host", headers.pop("Host", parts.netloc))
        for name, value in headers.items():
            conn.putheader(name.replace("_", "-"), value)
        if body is not None:
            conn.putheader("Content-Length", str(len(body)))
        conn.endheaders(body)
        resp = conn.getresponse()
        return resp.status, {k.lower(): v for k, v in resp.getheaders()}, resp.read()
    finally:
        conn.close()


def validate(spec: dict[str, Any], name: str, value: Any) -> None:
    schema = {"$ref": f"#/components/schemas/{name}", "components": spec["components"]}
    jsonschema_rs.Draft202012Validator(schema).validate(value)


HANG_S = 900.0  # only a hung job ends a wait here: no verdict depends on how long a job took


def wait_done(client: Client, job_id: str) -> dict[str, Any]:
    deadline = time.monotonic() + HANG_S
    while time.monotonic() < deadline:
        job = client.job(job_id)
        if job["status"] not in ("queued", "running"):
            return dict(job)
        time.sleep(0.2)
    raise AssertionError(f"job {job_id} did not finish")


# --- Idempotency-Key -----------------------------------------------------------------------------
def test_same_idempotency_key_and_body_gives_the_same_job_once(url: str) -> None:
    body = json.dumps({"material": "sugar", "target_mg": 12.0, "label": "idem"}).encode()
    before = len(list(Client(url).iter_jobs()))
    first = raw(url, "POST", "/jobs", body, Content_Type="application/json", Idempotency_Key="k-1")
    again = raw(url, "POST", "/jobs", body, Content_Type="application/json", Idempotency_Key="k-1")
    assert first[0] == 201 and again[0] == 200
    assert json.loads(first[2])["id"] == json.loads(again[2])["id"]
    assert again[1]["location"] == f"/jobs/{json.loads(first[2])['id']}" and again[1]["idempotent-replayed"] == "true"
    assert len(list(Client(url).iter_jobs())) == before + 1  # one job, not two

    other = json.dumps({"material": "sugar", "target_mg": 13.0, "label": "idem"}).encode()
    status, headers, reused = raw(url, "POST", "/jobs", other, Content_Type="application/json", Idempotency_Key="k-1")
    problem = json.loads(reused)
    assert status == 422 and headers["content-type"].startswith("application/problem+json")
    assert problem["field"] == "Idempotency-Key" and problem["type"].endswith("idempotency-key-reused")
    assert len(list(Client(url).iter_jobs())) == before + 1
    # Without a key, two identical submissions are two jobs.
    plain = [raw(url, "POST", "/jobs", body, Content_Type="application/json")[0] for _ in range(2)]
    assert plain == [201, 201] and len(list(Client(url).iter_jobs())) == before + 3


def test_the_client_sends_an_idempotency_key_so_a_resent_submit_is_not_a_second_job(url: str) -> None:
    client = Client(url)
    one = client.submit("NaCl", 10.0, idempotency_key="client-retry-1")
    two = client.submit("NaCl", 10.0, idempotency_key="client-retry-1")
    assert one["id"] == two["id"]
    with pytest.raises(DaemonError) as excinfo:
        client.submit("NaCl", 11.0, idempotency_key="client-retry-1")
    assert excinfo.value.status == 422 and excinfo.value.field == "Idempotency-Key"


# --- problems ------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("method", "path", "body", "status", "field"),
    [
        ("POST", "/jobs", b"{not json", 400, None),
        ("POST", "/jobs", b'{"material": "unobtainium", "target_mg": 10}', 422, "material"),
        ("POST", "/jobs", b'{"material": "flour", "target_mg": 500}', 422, "target_mg"),
        ("GET", "/jobs/nope", None, 404, "id"),
        ("GET", "/jobs?offset=10", None, 422, "offset"),
        ("GET", "/state?verbose=1", None, 422, "verbose"),
        ("GET", "/jobs?cursor=bogus", None, 422, "cursor"),
        ("POST", "/jobs/nope/cancel", None, 404, "id"),
        ("GET", "/nope", None, 404, None),
    ],
)
def test_every_error_is_a_problem_document_naming_the_field(
    url: str, spec: dict[str, Any], method: str, path: str, body: bytes | None, status: int, field: str | None
) -> None:
    headers = {"Content_Type": "application/json"} if body is not None else {}
    got, response_headers, payload = raw(url, method, path, body, **headers)
    assert got == status
    assert response_headers["content-type"].startswith("application/problem+json")
    problem = json.loads(payload)
    assert PROBLEM_KEYS <= set(problem) and problem["status"] == status and problem["field"] == field
    assert problem["type"].startswith("urn:powderbot:problem:") and problem["detail"]
    validate(spec, "Problem", problem)


def test_client_errors_carry_status_and_field_and_integrations_use_the_field(url: str) -> None:
    client = Client(url)
    with pytest.raises(DaemonError) as excinfo:
        client.job("nope")
    assert excinfo.value.status == 404 and excinfo.value.field == "id"
    with pytest.raises(JobRefused) as refused:
        submit(client, "flour", 20.0, tolerance_mg=30.0)  # the lab's check: tolerance above the target
    assert refused.value.field == "tolerance_mg"
    with pytest.raises(JobRefused) as refused:
        submit(client, "unobtainium", 20.0)
    assert refused.value.field == "material"


# --- cursor pagination ---------------------------------------------------------------------------
def test_cursor_pages_cover_every_job_once_in_order(url: str) -> None:
    client = Client(url)
    for i in range(5):
        client.submit("NaCl", 10.0, label=f"page-{i}")
    everything = [j["id"] for j in client.jobs(limit=1000)["jobs"]]
    assert len(everything) >= 5
    seen: list[str] = []
    page = client.jobs(limit=2)
    pages = 1
    while True:
        assert len(page["jobs"]) <= 2
        seen += [j["id"] for j in page["jobs"]]
        if page["next"] is None:
            break
        page = client.jobs(limit=2, cursor=page["next"])
        pages += 1
    assert seen == everything and pages == -(-len(everything) // 2)
    newest = [j["id"] for j in client.iter_jobs(order="desc", page_size=3)]
    assert newest == everything[::-1]
    first = client.jobs(limit=2)
    assert first["next"] is not None
    with pytest.raises(DaemonError) as excinfo:  # a cursor belongs to its own query
        client.jobs(limit=2, cursor=first["next"], order="desc")
    assert excinfo.value.status == 422 and excinfo.value.field == "cursor"
    status, headers, _ = raw(url, "GET", "/jobs?limit=2")
    assert status == 200 and 'rel="next"' in headers["link"] and "cursor=" in headers["link"]


# --- the OpenAPI document against what the server returns -----------------------------------------
def test_every_operation_has_an_operation_id_and_typed_responses(spec: dict[str, Any]) -> None:
    ids = []
    for path, item in spec["paths"].items():
        for method, op in item.items():
            ids.append(op["operationId"])
            for code, response in op["responses"].items():
                for media, content in response["content"].items():
                    schema = content["schema"]
                    assert schema != {"type": "object"}, f"{method} {path} {code} is an untyped object"
                    if media == "application/json":
                        assert "$ref" in schema, f"{method} {path} {code}"
                    if int(code) >= 400:
                        assert media == "application/problem+json"
    assert len(ids) == len(set(ids)) >= 17


def test_each_web_file_is_served_in_the_media_type_the_document_lists(url: str, spec: dict[str, Any]) -> None:
    op = spec["paths"]["/web/{name}"]["get"]
    names = op["parameters"][0]["schema"]["enum"]
    documented = set(op["responses"]["200"]["content"])
    served = set()
    for name in names:
        status, headers, body = raw(url, "GET", f"/web/{name}")
        media = headers["content-type"].split(";")[0]
        assert status == 200 and body and media in documented, (name, headers["content-type"])
        served.add(media)
    assert served == documented == {"text/html", "text/javascript", "text/css", "image/svg+xml"}
    # A daemon without a token asks for none, and documents no 401.
    assert "security" not in spec and "securitySchemes" not in spec["components"]
    assert not any("401" in o["responses"] for item in spec["paths"].values() for o in item.values())


def test_responses_match_their_schemas_and_state_has_no_undeclared_field(url: str, spec: dict[str, Any]) -> None:
    client = Client(url)
    state = client.state()
    validate(spec, "State", state)
    assert set(state) == set(spec["components"]["schemas"]["State"]["properties"])
    created = client.submit("sugar", 11.0, seed=3)
    validate(spec, "JobCreated", created)
    job = wait_done(client, created["id"])
    validate(spec, "Job", job)
    assert set(job) == set(spec["components"]["schemas"]["Job"]["properties"])
    page = client.jobs(limit=5, order="desc")
    validate(spec, "JobPage", page)
    assert set(page["jobs"][0]) == set(spec["components"]["schemas"]["JobSummary"]["properties"])
    validate(spec, "JobEvents", client.job_events(created["id"]))
    validate(spec, "State", client.hold("schema check"))
    validate(spec, "State", client.resume())
    validate(spec, "RefillResult", client.refill("sugar"))
    validate(spec, "Metrics", client.request("GET", "/metrics")[1])
    queued = client.hold("to cancel")
    assert queued["held"]
    extra = client.submit("sugar", 11.0)
    validate(spec, "Job", client.cancel(extra["id"]))
    client.resume()


# --- cross-site requests -------------------------------------------------------------------------
def test_cross_site_requests_and_non_json_bodies_never_create_a_job(url: str) -> None:
    before = len(list(Client(url).iter_jobs()))
    body = json.dumps({"material": "flour", "target_mg": 10}).encode()
    own = urlsplit(url).netloc
    refused = [
        raw(url, "POST", "/jobs", body, Content_Type="text/plain"),  # a form or a no-preflight fetch
        raw(url, "POST", "/jobs", body, Content_Type="text/plain", Origin="http://evil.example"),
        raw(url, "POST", "/jobs", body, Content_Type="application/json", Origin="http://evil.example"),
        raw(url, "POST", "/jobs", body, Content_Type="application/json", Origin="null"),
        raw(url, "POST", "/jobs", body, Content_Type="application/json", Host=f"evil.example:{urlsplit(url).port}"),
        raw(url, "POST", "/jobs", body, Content_Type="application/json", Sec_Fetch_Site="cross-site"),
        raw(url, "POST", "/jobs", body),  # a body without a Content-Type
    ]
    statuses = [status for status, _, _ in refused]
    assert statuses == [415, 403, 403, 403, 403, 403, 415]
    fields = [json.loads(payload)["field"] for _, _, payload in refused]
    assert fields == ["Content-Type", "Origin", "Origin", "Origin", "Host", "Sec-Fetch-Site", "Content-Type"]
    assert raw(url, "POST", "/abort", None, Origin="http://evil.example")[0] == 403
    assert raw(url, "GET", "/state", None, Host="rebound.example")[0] == 403  # DNS rebinding
    assert len(list(Client(url).iter_jobs())) == before
    # The daemon's own origin, and loopback names for it, are served.
    port = urlsplit(url).port
    assert raw(url, "GET", "/state", None, Origin=f"http://{own}")[0] == 200
    assert raw(url, "GET", "/state", None, Host=f"localhost:{port}")[0] == 200
    assert raw(url, "GET", "/state", None, Host="localhost:1")[0] == 403  # another port is another origin
    ok = raw(url, "POST", "/jobs", body, Content_Type="application/json; charset=utf-8", Origin=f"http://{own}")
    assert ok[0] == 201


# --- the async client, the CLI on the client ----------------------------------------------------
async def test_async_client_submits_follows_and_pages(url: str) -> None:
    async with AsyncClient(url) as client:
        created = await client.submit("semolina", 12.0, seed=5)
        kinds: list[str] = []
        async for kind, event in client.events(created["id"]):
            kinds.append(kind)
            if kind == "job_status" and cast(wire.Event, event)["data"]["status"] in ("done", "failed", "aborted"):
                break
        job = await client.job(created["id"])
        assert job["status"] == "done" and job["result"] is not None
        assert "transition" in kinds and "dispense_step" in kinds
        ids = [j["id"] async for j in client.iter_jobs(order="desc", page_size=2)]
        assert ids[0] == created["id"]
        with pytest.raises(DaemonError) as excinfo:
            await client.submit("semolina", 5000.0)
        assert excinfo.value.status == 422 and excinfo.value.field == "target_mg"
        plot = await client.job_plot(created["id"])
        assert plot.startswith(b"\x89PNG")
    await asyncio.sleep(0)


def test_cli_plot_writes_the_jobs_png_and_jobs_lists_through_cursors(url: str, tmp_path: Path) -> None:
    client = Client(url)
    job_id = client.submit("NaCl", 15.0, seed=2)["id"]
    wait_done(client, job_id)
    out = tmp_path / "job.png"
    done = client_command(url, "plot", job_id, "--out", str(out))
    assert done.returncode == 0, done.stderr
    assert out.read_bytes().startswith(b"\x89PNG") and out.stat().st_size > 5000
    missing = client_command(url, "plot", "nope", "--out", str(tmp_path / "x.png"))
    assert missing.returncode == 2 and "no job 'nope'" in missing.stderr
    listed = client_command(url, "jobs", "--limit", "3", "--json")
    jobs = json.loads(listed.stdout)["jobs"]
    assert len(jobs) == 3 and jobs[-1]["id"] == client.jobs(order="desc", limit=1)["jobs"][0]["id"]
    refused = client_command(url, "abort")
    assert refused.returncode == 1 and "refused" in refused.stderr
