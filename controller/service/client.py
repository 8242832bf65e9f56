"""The daemon's public Python client: `Client` (synchronous, standard library) and `AsyncClient` (aiohttp).

Both have one typed method per API operation and return the daemon's JSON as the TypedDicts
below (the OpenAPI document's schemas). An error answer raises `DaemonError`, which carries the
HTTP `status`, the RFC 9457 problem's `field` (the request field, header or parameter at fault),
`title`, `detail` and the whole `problem`; a daemon that cannot be reached, or whose event stream
broke off, raises `DaemonUnavailable` (DaemonError's base class). `submit` sends an
`Idempotency-Key` and retries a submission whose answer was lost with the same key, so a retry
never doses twice. The CLI, the integrations, tests and benchmarks use these clients.

    client = Client("http://127.0.0.1:8765", token=None)
    job = client.submit("flour", 15.0)
    client.job(job["id"])["status"]
    batch = client.submit_batch("sugar", [15.0, 20.0, 15.0])  # one trip, three vials of the rack
"""

from __future__ import annotations

import asyncio
import http.client
import json
import time
import urllib.error
import urllib.parse
import urllib.request
import uuid
from collections.abc import AsyncIterator, Iterable, Iterator
from typing import TYPE_CHECKING, Any, Literal, NotRequired, TypedDict, cast

from powderbot.drivers.errors import PowderbotError

if TYPE_CHECKING:  # aiohttp loads with the first AsyncClient request, not with the CLI
    import aiohttp

DEFAULT_URL = "http://127.0.0.1:8765"
SUBMIT_RETRIES = 2  # resends of a submission whose answer was lost (same Idempotency-Key)
STREAM_TIMEOUT_S = 60.0  # > the daemon's 15 s heartbeat

JobStatus = Literal["queued", "running", "done", "failed", "aborted", "cancelled", "interrupted"]


class JobCreated(TypedDict):
    id: str
    status: JobStatus


class JobRequest(TypedDict):
    id: str
    material: str
    target_mg: float  # a batch's: the total of its vials
    tolerance_mg: float | None
    mode: str
    label: str
    seed: int | None
    vials: NotRequired[list[dict[str, Any]]]  # a batch only: {target_mg, tolerance_mg} per vial
    first_vial: NotRequired[int]  # a batch only: the rack position of its first vial
    remainder_of: NotRequired[str | None]  # a batch only: the batch whose vials left it doses


class JobSummary(TypedDict):
    id: str
    status: JobStatus
    request: JobRequest
    created_at: float
    started_at: float | None
    finished_at: float | None
    outcome: str | None
    note: str | None
    sim: dict[str, Any] | None
    final_mg: float | None
    error_mg: float | None


class Job(TypedDict):
    id: str
    status: JobStatus
    request: JobRequest
    created_at: float
    started_at: float | None
    finished_at: float | None
    outcome: str | None
    note: str | None
    sim: dict[str, Any] | None
    result: dict[str, Any] | None


class JobPage(TypedDict):
    jobs: list[JobSummary]
    next: str | None


class Event(TypedDict):
    seq: int
    at: float
    kind: str
    job_id: NotRequired[str | None]
    data: dict[str, Any]


class JobEvents(TypedDict):
    job_id: str
    events: list[Event]


class State(TypedDict):
    state: str
    held: bool
    held_reason: str
    hold_pending: bool
    current_job: str | None
    queued: int
    lab: str
    simulated: bool
    speedup: float
    containers_g: dict[str, float]


class AbortAccepted(TypedDict):
    aborting: str


class RefillResult(TypedDict):
    material: str
    before_g: float
    container_mass_g: float


class DaemonUnavailable(PowderbotError):
    """The daemon did not answer, or answered with an error the user has to act on."""


class DaemonError(DaemonUnavailable):
    """The daemon answered with an RFC 9457 problem: `status`, `field`, `title`, `detail`, `problem`."""

    def __init__(self, method: str, path: str, status: int, problem: dict[str, Any]) -> None:
        self.status = status
        self.problem = problem
        self.field: str | None = problem.get("field")
        self.title = str(problem.get("title") or "")
        self.detail = str(problem.get("detail") or problem.get("title") or f"HTTP {status}")
        self.type = str(problem.get("type") or "about:blank")
        super().__init__(f"{method} {path}: {status} {self.detail}")


def _problem(raw: bytes) -> dict[str, Any]:
    try:
        data = json.loads(raw or b"{}")
    except ValueError:
        return {}
    return data if isinstance(data, dict) else {}


def _query(path: str, params: dict[str, Any]) -> str:
    given = {k: v for k, v in params.items() if v is not None}
    return f"{path}?{urllib.parse.urlencode(given)}" if given else path


def _submission(
    material: str,
    target_mg: float,
    tolerance_mg: float | None,
    mode: str | None,
    label: str,
    seed: int | None,
) -> dict[str, Any]:
    body: dict[str, Any] = {"material": material, "target_mg": float(target_mg), "label": label}
    if tolerance_mg is not None:
        body["tolerance_mg"] = float(tolerance_mg)
    if mode is not None:
        body["mode"] = mode
    if seed is not None:
        body["seed"] = seed
    return body


def _batch_submission(
    material: str,
    vials: Iterable[float | tuple[float, float | None]],
    tolerance_mg: float | None,
    mode: str | None,
    label: str,
    seed: int | None,
) -> dict[str, Any]:
    """A batch's body: each vial a target, or (target, its own tolerance)."""
    listed = [v if isinstance(v, tuple) else (v, None) for v in vials]
    body = _submission(material, 0.0, tolerance_mg, mode, label, seed)
    del body["target_mg"]
    body["vials"] = [
        {"target_mg": float(t), **({"tolerance_mg": float(tol)} if tol is not None else {})} for t, tol in listed
    ]
    return body


def _events_path(job_id: str | None) -> str:
    return _query("/events", {"job": job_id})


class Client:
    """The synchronous client (standard library only): one typed method per API operation."""

    def __init__(self, url: str = DEFAULT_URL, token: str | None = None, timeout_s: float = 10.0) -> None:
        self.url = url.rstrip("/")
        self.token = token
        self.timeout_s = timeout_s

    # --- transport ---------------------------------------------------------------------------
    def _request(
        self, method: str, path: str, body: dict[str, Any] | None, headers: dict[str, str] | None = None
    ) -> urllib.request.Request:
        sent = {"Accept": "application/json, application/problem+json", **(headers or {})}
        data = None
        if body is not None:
            data = json.dumps(body).encode()
            sent["Content-Type"] = "application/json"
        if self.token:
            sent["Authorization"] = f"Bearer {self.token}"
        return urllib.request.Request(self.url + path, data=data, method=method, headers=sent)

    def raw(
        self, method: str, path: str, body: dict[str, Any] | None = None, headers: dict[str, str] | None = None
    ) -> tuple[int, bytes]:
        """(status, body bytes) of a 2xx answer; an error answer raises DaemonError."""
        try:
            with urllib.request.urlopen(self._request(method, path, body, headers), timeout=self.timeout_s) as resp:
                return resp.status, resp.read()
        except urllib.error.HTTPError as exc:
            raise DaemonError(method, path, exc.code, _problem(exc.read())) from None
        except (urllib.error.URLError, OSError, http.client.HTTPException) as exc:
            reason = getattr(exc, "reason", exc)
            raise DaemonUnavailable(f"cannot reach the daemon at {self.url}: {reason}") from None

    def request(
        self, method: str, path: str, body: dict[str, Any] | None = None, headers: dict[str, str] | None = None
    ) -> tuple[int, dict[str, Any]]:
        """(status, JSON body) of a 2xx answer; an error answer raises DaemonError."""
        status, raw = self.raw(method, path, body, headers)
        return status, json.loads(raw or b"{}")

    def call(self, method: str, path: str, body: dict[str, Any] | None = None) -> tuple[int, dict[str, Any]]:
        """(status, JSON body) for 2xx and for 409 (the problem); other errors raise DaemonError."""
        try:
            return self.request(method, path, body)
        except DaemonError as exc:
            if exc.status == 409:
                return exc.status, exc.problem
            raise

    # --- operations --------------------------------------------------------------------------
    def state(self) -> State:
        """GET /state."""
        return cast(State, self.request("GET", "/state")[1])

    def submit(
        self,
        material: str,
        target_mg: float,
        *,
        tolerance_mg: float | None = None,
        mode: str | None = None,
        label: str = "",
        seed: int | None = None,
        idempotency_key: str | None = None,
    ) -> JobCreated:
        """POST /jobs with an Idempotency-Key; a lost answer is retried with the same key."""
        return self._post_job(_submission(material, target_mg, tolerance_mg, mode, label, seed), idempotency_key)

    def submit_batch(
        self,
        material: str,
        vials: Iterable[float | tuple[float, float | None]],
        *,
        tolerance_mg: float | None = None,
        mode: str | None = None,
        label: str = "",
        seed: int | None = None,
        idempotency_key: str | None = None,
    ) -> JobCreated:
        """POST /jobs with `vials` (a target each, or (target, tolerance)): one job, one trip."""
        body = _batch_submission(material, vials, tolerance_mg, mode, label, seed)
        return self._post_job(body, idempotency_key)

    def _post_job(self, body: dict[str, Any], idempotency_key: str | None) -> JobCreated:
        headers = {"Idempotency-Key": idempotency_key or uuid.uuid4().hex}
        for attempt in range(SUBMIT_RETRIES + 1):
            try:
                return cast(JobCreated, self.request("POST", "/jobs", body, headers)[1])
            except DaemonError:
                raise
            except DaemonUnavailable:
                if attempt == SUBMIT_RETRIES:
                    raise
                time.sleep(0.5 * (attempt + 1))
        raise AssertionError("unreachable")

    def jobs(
        self,
        *,
        status: str | None = None,
        limit: int | None = None,
        cursor: str | None = None,
        order: Literal["asc", "desc"] | None = None,
    ) -> JobPage:
        """GET /jobs: one page; pass its `next` as `cursor` for the following one."""
        path = _query("/jobs", {"status": status, "limit": limit, "cursor": cursor, "order": order})
        return cast(JobPage, self.request("GET", path)[1])

    def iter_jobs(
        self, *, status: str | None = None, order: Literal["asc", "desc"] = "asc", page_size: int = 200
    ) -> Iterator[JobSummary]:
        """Every job, following the cursors page by page."""
        cursor: str | None = None
        while True:
            page = self.jobs(status=status, limit=page_size, cursor=cursor, order=order)
            yield from page["jobs"]
            if page["next"] is None:
                return
            cursor = page["next"]

    def job(self, job_id: str) -> Job:
        """GET /jobs/{id}."""
        return cast(Job, self.request("GET", f"/jobs/{urllib.parse.quote(job_id, safe='')}")[1])

    def job_events(self, job_id: str, *, after: int | None = None, limit: int | None = None) -> JobEvents:
        """GET /jobs/{id}/events."""
        path = _query(f"/jobs/{urllib.parse.quote(job_id, safe='')}/events", {"after": after, "limit": limit})
        return cast(JobEvents, self.request("GET", path)[1])

    def job_plot(self, job_id: str) -> bytes:
        """GET /jobs/{id}/plot.png: the PNG of the job's mass against dispensing time."""
        return self.raw("GET", f"/jobs/{urllib.parse.quote(job_id, safe='')}/plot.png")[1]

    def cancel(self, job_id: str) -> Job:
        """POST /jobs/{id}/cancel (a queued job); 409 if it is not queued."""
        return cast(Job, self.request("POST", f"/jobs/{urllib.parse.quote(job_id, safe='')}/cancel")[1])

    def abort(self) -> AbortAccepted:
        """POST /abort: the running job ends aborted, the arm retreats; 409 if none runs."""
        return cast(AbortAccepted, self.request("POST", "/abort")[1])

    def hold(self, reason: str = "") -> State:
        """POST /hold."""
        return cast(State, self.request("POST", "/hold", {"reason": reason})[1])

    def resume(self) -> State:
        """POST /resume."""
        return cast(State, self.request("POST", "/resume")[1])

    def refill(self, material: str, mass_g: float | None = None) -> RefillResult:
        """POST /refill (a simulated lab's container)."""
        body: dict[str, Any] = {"material": material}
        if mass_g is not None:
            body["mass_g"] = mass_g
        return cast(RefillResult, self.request("POST", "/refill", body)[1])

    def statechart_svg(self) -> str:
        """GET /statechart.svg with the current state highlighted."""
        return self.raw("GET", "/statechart.svg")[1].decode()

    def openapi(self) -> dict[str, Any]:
        """GET /openapi.json."""
        return self.request("GET", "/openapi.json")[1]

    def events(self, job_id: str | None = None, last_event_id: int | None = None) -> Iterator[tuple[str, Event]]:
        """GET /events (one job's with `job_id`) as (kind, event) pairs; see `stream`."""
        return cast(Iterator[tuple[str, Event]], self.stream(_events_path(job_id), last_event_id))

    def stream(self, path: str, last_event_id: int | None = None) -> Iterator[tuple[str, dict[str, Any]]]:
        """Server-sent events as (kind, data) pairs, until the daemon closes the stream.

        `last_event_id` resumes after that event (the daemon replays what was missed). The daemon
        ends an orderly stream with a `closing` event; one that ends without it broke off (a
        killed daemon's stream just stops) and raises DaemonUnavailable.
        """
        request = self._request("GET", path, None, {"Accept": "text/event-stream"})
        if last_event_id is not None:
            request.add_header("Last-Event-ID", str(last_event_id))
        try:
            resp = urllib.request.urlopen(request, timeout=STREAM_TIMEOUT_S)
        except urllib.error.HTTPError as exc:
            raise DaemonError("GET", path, exc.code, _problem(exc.read())) from None
        except (urllib.error.URLError, OSError) as exc:
            raise DaemonUnavailable(f"cannot reach the daemon at {self.url}: {getattr(exc, 'reason', exc)}") from None
        with resp:
            kind = ""
            try:
                for kind, data in sse_events(resp):
                    yield kind, data
            except (http.client.HTTPException, OSError) as exc:
                raise DaemonUnavailable(f"the event stream from {self.url} broke off: {exc!r}") from None
            if kind != "closing":
                raise DaemonUnavailable(f"the event stream from {self.url} ended without the daemon closing it")


class AsyncClient:
    """The asyncio client (aiohttp), with the same typed methods as `Client`; use `async with`."""

    def __init__(self, url: str = DEFAULT_URL, token: str | None = None, timeout_s: float = 10.0) -> None:
        self.url = url.rstrip("/")
        self.token = token
        self.timeout_s = timeout_s
        self._session: aiohttp.ClientSession | None = None

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        """Close the HTTP session (if one was opened)."""
        if self._session is not None:
            await self._session.close()
            self._session = None

    def _headers(self, extra: dict[str, str] | None = None) -> dict[str, str]:
        headers = {"Accept": "application/json, application/problem+json", **(extra or {})}
        if self.token:
            headers["Authorization"] = f"Bearer {self.token}"
        return headers

    def _http(self) -> aiohttp.ClientSession:
        import aiohttp

        if self._session is None:
            self._session = aiohttp.ClientSession(timeout=aiohttp.ClientTimeout(total=self.timeout_s))
        return self._session

    async def raw(
        self, method: str, path: str, body: dict[str, Any] | None = None, headers: dict[str, str] | None = None
    ) -> tuple[int, bytes]:
        """(status, body bytes) of a 2xx answer; an error answer raises DaemonError."""
        import aiohttp

        try:
            async with self._http().request(method, self.url + path, json=body, headers=self._headers(headers)) as r:
                raw = await r.read()
                if r.status >= 400:
                    raise DaemonError(method, path, r.status, _problem(raw))
                return r.status, raw
        except (aiohttp.ClientError, OSError, TimeoutError) as exc:
            raise DaemonUnavailable(f"cannot reach the daemon at {self.url}: {exc!r}") from None

    async def request(
        self, method: str, path: str, body: dict[str, Any] | None = None, headers: dict[str, str] | None = None
    ) -> tuple[int, dict[str, Any]]:
        """(status, JSON body) of a 2xx answer; an error answer raises DaemonError."""
        status, raw = await self.raw(method, path, body, headers)
        return status, json.loads(raw or b"{}")

    async def state(self) -> State:
        """GET /state."""
        return cast(State, (await self.request("GET", "/state"))[1])

    async def submit(
        self,
        material: str,
        target_mg: float,
        *,
        tolerance_mg: float | None = None,
        mode: str | None = None,
        label: str = "",
        seed: int | None = None,
        idempotency_key: str | None = None,
    ) -> JobCreated:
        """POST /jobs with an Idempotency-Key; a lost answer is retried with the same key."""
        return await self._post_job(_submission(material, target_mg, tolerance_mg, mode, label, seed), idempotency_key)

    async def submit_batch(
        self,
        material: str,
        vials: Iterable[float | tuple[float, float | None]],
        *,
        tolerance_mg: float | None = None,
        mode: str | None = None,
        label: str = "",
        seed: int | None = None,
        idempotency_key: str | None = None,
    ) -> JobCreated:
        """POST /jobs with `vials`: one job, one trip (see Client.submit_batch)."""
        body = _batch_submission(material, vials, tolerance_mg, mode, label, seed)
        return await self._post_job(body, idempotency_key)

    async def _post_job(self, body: dict[str, Any], idempotency_key: str | None) -> JobCreated:
        headers = {"Idempotency-Key": idempotency_key or uuid.uuid4().hex}
        for attempt in range(SUBMIT_RETRIES + 1):
            try:
                return cast(JobCreated, (await self.request("POST", "/jobs", body, headers))[1])
            except DaemonError:
                raise
            except DaemonUnavailable:
                if attempt == SUBMIT_RETRIES:
                    raise
                await asyncio.sleep(0.5 * (attempt + 1))
        raise AssertionError("unreachable")

    async def jobs(
        self,
        *,
        status: str | None = None,
        limit: int | None = None,
        cursor: str | None = None,
        order: Literal["asc", "desc"] | None = None,
    ) -> JobPage:
        """GET /jobs: one page; pass its `next` as `cursor` for the following one."""
        path = _query("/jobs", {"status": status, "limit": limit, "cursor": cursor, "order": order})
        return cast(JobPage, (await self.request("GET", path))[1])

    async def iter_jobs(
        self, *, status: str | None = None, order: Literal["asc", "desc"] = "asc", page_size: int = 200
    ) -> AsyncIterator[JobSummary]:
        """Every job, following the cursors page by page."""
        cursor: str | None = None
        while True:
            page = await self.jobs(status=status, limit=page_size, cursor=cursor, order=order)
            for job in page["jobs"]:
                yield job
            if page["next"] is None:
                return
            cursor = page["next"]

    async def job(self, job_id: str) -> Job:
        """GET /jobs/{id}."""
        return cast(Job, (await self.request("GET", f"/jobs/{urllib.parse.quote(job_id, safe='')}"))[1])

    async def job_events(self, job_id: str, *, after: int | None = None, limit: int | None = None) -> JobEvents:
        """GET /jobs/{id}/events."""
        path = _query(f"/jobs/{urllib.parse.quote(job_id, safe='')}/events", {"after": after, "limit": limit})
        return cast(JobEvents, (await self.request("GET", path))[1])

    async def job_plot(self, job_id: str) -> bytes:
        """GET /jobs/{id}/plot.png."""
        return (await self.raw("GET", f"/jobs/{urllib.parse.quote(job_id, safe='')}/plot.png"))[1]

    async def cancel(self, job_id: str) -> Job:
        """POST /jobs/{id}/cancel."""
        return cast(Job, (await self.request("POST", f"/jobs/{urllib.parse.quote(job_id, safe='')}/cancel"))[1])

    async def abort(self) -> AbortAccepted:
        """POST /abort."""
        return cast(AbortAccepted, (await self.request("POST", "/abort"))[1])

    async def hold(self, reason: str = "") -> State:
        """POST /hold."""
        return cast(State, (await self.request("POST", "/hold", {"reason": reason}))[1])

    async def resume(self) -> State:
        """POST /resume."""
        return cast(State, (await self.request("POST", "/resume"))[1])

    async def refill(self, material: str, mass_g: float | None = None) -> RefillResult:
        """POST /refill."""
        body: dict[str, Any] = {"material": material}
        if mass_g is not None:
            body["mass_g"] = mass_g
        return cast(RefillResult, (await self.request("POST", "/refill", body))[1])

    async def events(
        self, job_id: str | None = None, last_event_id: int | None = None
    ) -> AsyncIterator[tuple[str, Event]]:
        """GET /events as (kind, event) pairs until the daemon closes the stream (see Client.stream)."""
        import aiohttp

        headers = self._headers({"Accept": "text/event-stream"})
        if last_event_id is not None:
            headers["Last-Event-ID"] = str(last_event_id)
        path = _events_path(job_id)
        timeout = aiohttp.ClientTimeout(total=None, sock_read=STREAM_TIMEOUT_S)
        kind = ""
        try:
            async with self._http().get(self.url + path, headers=headers, timeout=timeout) as resp:
                if resp.status >= 400:
                    raise DaemonError("GET", path, resp.status, _problem(await resp.read()))
                lines = (raw async for raw in resp.content)
                async for kind, data in _sse_async(lines):
                    yield kind, cast(Event, data)
        except (aiohttp.ClientError, OSError, TimeoutError) as exc:
            raise DaemonUnavailable(f"the event stream from {self.url} broke off: {exc!r}") from None
        if kind != "closing":
            raise DaemonUnavailable(f"the event stream from {self.url} ended without the daemon closing it")


def sse_events(resp: Iterable[bytes]) -> Iterator[tuple[str, dict[str, Any]]]:
    """Parse `event:`/`data:` blocks of a text/event-stream response."""
    kind = "message"
    data: list[str] = []
    for raw in resp:
        line = raw.decode().rstrip("\r\n")
        if not line:
            if data:
                yield kind, json.loads("\n".join(data))
            kind, data = "message", []
        elif line.startswith("event:"):
            kind = line[6:].strip()
        elif line.startswith("data:"):
            data.append(line[5:].strip())


async def _sse_async(lines: AsyncIterator[bytes]) -> AsyncIterator[tuple[str, dict[str, Any]]]:
    kind = "message"
    data: list[str] = []
    async for raw in lines:
        line = raw.decode().rstrip("\r\n")
        if not line:
            if data:
                yield kind, json.loads("\n".join(data))
            kind, data = "message", []
        elif line.startswith("event:"):
            kind = line[6:].strip()
        elif line.startswith("data:"):
            data.append(line[5:].strip())


def error_payload(exc: urllib.error.HTTPError) -> dict[str, Any]:
    """The problem body of an HTTPError (empty if it is not JSON)."""
    return _problem(exc.read())
