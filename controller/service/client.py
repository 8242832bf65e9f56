"""The daemon's public Python client: `AsyncClient` (aiohttp) and `Client`, its blocking wrapper.

One typed method per API operation, returning the daemon's JSON as the wire shapes of
`powderbot.controller.service.wire` (the OpenAPI document's schemas), checked on arrival. An error
answer raises `DaemonError`, which carries the HTTP `status`, the RFC 9457 problem's `field` (the
request field, header or parameter at fault), `title`, `detail` and the whole `problem`; a daemon
that cannot be reached, whose event stream broke off, or whose answer is not the shape it should
be raises `DaemonUnavailable` (DaemonError's base class). `submit` sends an `Idempotency-Key` and
retries a submission whose answer was lost with the same key, so a retry never doses twice. The
CLI, the integrations, tests and benchmarks use these clients.

    client = Client("http://127.0.0.1:8765", token=None)
    job = client.submit("flour", 15.0)
    client.job(job["id"])["status"]
    batch = client.submit_batch("sugar", [15.0, 20.0, 15.0])  # one trip, three vials of the rack
"""

from __future__ import annotations

import asyncio
import json
import threading
import urllib.parse
import uuid
from collections.abc import AsyncIterator, Callable, Coroutine, Iterable, Iterator
from typing import TYPE_CHECKING, Any, Concatenate, Literal, ParamSpec, TypeVar

from powderbot.controller.service.wire import (
    AbortAccepted,
    Closing,
    Event,
    Job,
    JobCreated,
    JobEvents,
    JobPage,
    JobRequest,
    JobStatus,
    JobSummary,
    RefillResult,
    State,
    WireError,
    check,
)
from powderbot.drivers.errors import PowderbotError

if TYPE_CHECKING:  # aiohttp loads with the first request, not with the CLI
    import aiohttp

__all__ = [
    "DEFAULT_URL", "AbortAccepted", "AsyncClient", "Client", "DaemonError", "DaemonUnavailable", "Event", "Job",
    "JobCreated", "JobEvents", "JobPage", "JobRequest", "JobStatus", "JobSummary", "RefillResult", "State",
    "sse_events",
]  # fmt: skip

DEFAULT_URL = "http://127.0.0.1:8765"
SUBMIT_RETRIES = 2  # resends of a submission whose answer was lost (same Idempotency-Key)
STREAM_TIMEOUT_S = 60.0  # > the daemon's 15 s heartbeat
T = TypeVar("T")
P = ParamSpec("P")
StreamItem = tuple[str, Event | State | Closing]  # the first is `state`, the last `closing`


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


def _job_path(job_id: str) -> str:
    return f"/jobs/{urllib.parse.quote(job_id, safe='')}"


def _checked(kind: type[T], data: object, method: str, path: str) -> T:
    try:
        return check(kind, data)
    except WireError as exc:
        raise DaemonUnavailable(f"{method} {path}: the daemon's answer is {exc}") from None


def _reason(exc: BaseException) -> str:
    """Why a connection failed, in a few words (the OS's reason when there is one)."""
    cause = getattr(exc, "os_error", None) or exc
    return str(getattr(cause, "strerror", None) or cause) or type(exc).__name__


class AsyncClient:
    """The asyncio client (aiohttp): one typed method per API operation; use `async with`."""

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

    # --- transport ---------------------------------------------------------------------------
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
            raise DaemonUnavailable(f"cannot reach the daemon at {self.url}: {_reason(exc)}") from None

    async def request(
        self, method: str, path: str, body: dict[str, Any] | None = None, headers: dict[str, str] | None = None
    ) -> tuple[int, dict[str, Any]]:
        """(status, JSON body) of a 2xx answer; an error answer raises DaemonError."""
        status, raw = await self.raw(method, path, body, headers)
        try:
            data = json.loads(raw or b"{}")
        except ValueError as exc:
            raise DaemonUnavailable(f"{method} {path}: the answer from {self.url} is not JSON ({exc})") from None
        if not isinstance(data, dict):
            raise DaemonUnavailable(f"{method} {path}: the answer from {self.url} is not a JSON object")
        return status, data

    async def call(self, method: str, path: str, body: dict[str, Any] | None = None) -> tuple[int, dict[str, Any]]:
        """(status, JSON body) for 2xx and for 409 (the problem); other errors raise DaemonError."""
        try:
            return await self.request(method, path, body)
        except DaemonError as exc:
            if exc.status == 409:
                return exc.status, exc.problem
            raise

    async def _get(self, kind: type[T], method: str, path: str, body: dict[str, Any] | None = None) -> T:
        """The JSON answer, checked to be a `kind` (DaemonUnavailable naming the field if it is not)."""
        data = (await self.request(method, path, body))[1]
        return _checked(kind, data, method, path)

    # --- operations --------------------------------------------------------------------------
    async def state(self) -> State:
        """GET /state."""
        return await self._get(State, "GET", "/state")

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
        """POST /jobs with `vials` (a target each, or (target, tolerance)): one job, one trip."""
        body = _batch_submission(material, vials, tolerance_mg, mode, label, seed)
        return await self._post_job(body, idempotency_key)

    async def _post_job(self, body: dict[str, Any], idempotency_key: str | None) -> JobCreated:
        headers = {"Idempotency-Key": idempotency_key or uuid.uuid4().hex}
        for attempt in range(SUBMIT_RETRIES + 1):
            try:
                return _checked(JobCreated, (await self.request("POST", "/jobs", body, headers))[1], "POST", "/jobs")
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
        return await self._get(JobPage, "GET", path)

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
        return await self._get(Job, "GET", _job_path(job_id))

    async def job_events(self, job_id: str, *, after: int | None = None, limit: int | None = None) -> JobEvents:
        """GET /jobs/{id}/events."""
        path = _query(f"{_job_path(job_id)}/events", {"after": after, "limit": limit})
        return await self._get(JobEvents, "GET", path)

    async def job_plot(self, job_id: str) -> bytes:
        """GET /jobs/{id}/plot.png: the PNG of the job's mass against dispensing time."""
        return (await self.raw("GET", f"{_job_path(job_id)}/plot.png"))[1]

    async def cancel(self, job_id: str) -> Job:
        """POST /jobs/{id}/cancel (a queued job); 409 if it is not queued."""
        return await self._get(Job, "POST", f"{_job_path(job_id)}/cancel")

    async def abort(self) -> AbortAccepted:
        """POST /abort: the running job ends aborted, the arm retreats; 409 if none runs."""
        return await self._get(AbortAccepted, "POST", "/abort")

    async def hold(self, reason: str = "") -> State:
        """POST /hold."""
        return await self._get(State, "POST", "/hold", {"reason": reason})

    async def resume(self) -> State:
        """POST /resume."""
        return await self._get(State, "POST", "/resume")

    async def refill(self, material: str, mass_g: float | None = None) -> RefillResult:
        """POST /refill (a simulated lab's container)."""
        body: dict[str, Any] = {"material": material}
        if mass_g is not None:
            body["mass_g"] = mass_g
        return await self._get(RefillResult, "POST", "/refill", body)

    async def statechart_svg(self) -> str:
        """GET /statechart.svg with the current state highlighted."""
        return (await self.raw("GET", "/statechart.svg"))[1].decode()

    async def openapi(self) -> dict[str, Any]:
        """GET /openapi.json."""
        return (await self.request("GET", "/openapi.json"))[1]

    async def events(self, job_id: str | None = None, last_event_id: int | None = None) -> AsyncIterator[StreamItem]:
        """GET /events (one job's with `job_id`) as (kind, event) pairs, each checked: first the
        cell's `state`, then the events, last `closing`; see `stream`."""
        path = _query("/events", {"job": job_id})
        async for kind, data in self.stream(path, last_event_id):
            shape: type[Event | State | Closing] = State if kind == "state" else Closing if kind == "closing" else Event
            yield kind, _checked(shape, data, "GET", path)

    async def stream(self, path: str, last_event_id: int | None = None) -> AsyncIterator[tuple[str, dict[str, Any]]]:
        """Server-sent events as (kind, data) pairs, until the daemon closes the stream.

        `last_event_id` resumes after that event (the daemon replays what was missed). The daemon
        ends an orderly stream with a `closing` event; one that ends without it broke off (a
        killed daemon's stream just stops) and raises DaemonUnavailable.
        """
        import aiohttp

        headers = self._headers({"Accept": "text/event-stream"})
        if last_event_id is not None:
            headers["Last-Event-ID"] = str(last_event_id)
        timeout = aiohttp.ClientTimeout(total=None, sock_read=STREAM_TIMEOUT_S)
        kind = ""
        try:
            async with self._http().get(self.url + path, headers=headers, timeout=timeout) as resp:
                if resp.status >= 400:
                    raise DaemonError("GET", path, resp.status, _problem(await resp.read()))
                lines = (raw async for raw in resp.content)
                async for kind, data in _sse_async(lines):
                    yield kind, data
        except (aiohttp.ClientError, OSError, TimeoutError) as exc:
            if not kind:
                raise DaemonUnavailable(f"cannot reach the daemon at {self.url}: {_reason(exc)}") from None
            raise DaemonUnavailable(f"the event stream from {self.url} broke off: {exc!r}") from None
        if kind != "closing":
            raise DaemonUnavailable(f"the event stream from {self.url} ended without the daemon closing it")


# --- the blocking client ----------------------------------------------------------------------------
class _Portal:
    """An event loop on its own thread, for a caller that blocks (it may be inside a loop itself)."""

    def __init__(self) -> None:
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="powderbot-client", daemon=True)
        self._thread.start()

    def run(self, coro: Coroutine[Any, Any, T]) -> T:
        future = asyncio.run_coroutine_threadsafe(coro, self._loop)
        try:
            return future.result()
        except BaseException:
            future.cancel()  # a KeyboardInterrupt while waiting stops the request too
            raise

    def close(self) -> None:
        async def cancel_the_rest() -> None:
            rest = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
            for task in rest:
                task.cancel()
            await asyncio.gather(*rest, return_exceptions=True)

        asyncio.run_coroutine_threadsafe(cancel_the_rest(), self._loop).result()
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join()
        self._loop.close()


def _blocking(
    method: Callable[Concatenate[AsyncClient, P], Coroutine[Any, Any, T]],
) -> Callable[Concatenate[Client, P], T]:
    """`AsyncClient.method` as a blocking method of `Client`, with its signature and docstring."""

    def call(self: Client, /, *args: P.args, **kwargs: P.kwargs) -> T:
        async def once() -> T:
            async with self._async() as client:
                return await method(client, *args, **kwargs)

        portal = _Portal()
        try:
            return portal.run(once())
        finally:
            portal.close()

    call.__name__, call.__qualname__, call.__doc__ = method.__name__, f"Client.{method.__name__}", method.__doc__
    return call


def _blocking_iter(
    method: Callable[Concatenate[AsyncClient, P], AsyncIterator[T]],
) -> Callable[Concatenate[Client, P], Iterator[T]]:
    """`AsyncClient.method` (an async iterator) as a blocking iterator method of `Client`."""

    def call(self: Client, /, *args: P.args, **kwargs: P.kwargs) -> Iterator[T]:
        portal = _Portal()
        client = self._async()
        items = method(client, *args, **kwargs)
        try:
            while True:
                try:
                    item = portal.run(_next(items))
                except StopAsyncIteration:
                    return
                yield item
        finally:
            try:
                portal.run(_close(items, client))
            finally:
                portal.close()

    call.__name__, call.__qualname__, call.__doc__ = method.__name__, f"Client.{method.__name__}", method.__doc__
    return call


async def _next(items: AsyncIterator[T]) -> T:
    return await anext(items)


async def _close(items: AsyncIterator[Any], client: AsyncClient) -> None:
    try:
        aclose = getattr(items, "aclose", None)
        if aclose is not None:
            await aclose()
    finally:
        await client.aclose()


class Client:
    """The blocking client: each method runs `AsyncClient`'s on a private event loop (own thread),
    with a fresh connection per call, so it works from any thread, inside an event loop or not."""

    def __init__(self, url: str = DEFAULT_URL, token: str | None = None, timeout_s: float = 10.0) -> None:
        self.url = url.rstrip("/")
        self.token = token
        self.timeout_s = timeout_s

    def _async(self) -> AsyncClient:
        return AsyncClient(self.url, self.token, self.timeout_s)

    raw = _blocking(AsyncClient.raw)
    request = _blocking(AsyncClient.request)
    call = _blocking(AsyncClient.call)
    state = _blocking(AsyncClient.state)
    submit = _blocking(AsyncClient.submit)
    submit_batch = _blocking(AsyncClient.submit_batch)
    jobs = _blocking(AsyncClient.jobs)
    iter_jobs = _blocking_iter(AsyncClient.iter_jobs)
    job = _blocking(AsyncClient.job)
    job_events = _blocking(AsyncClient.job_events)
    job_plot = _blocking(AsyncClient.job_plot)
    cancel = _blocking(AsyncClient.cancel)
    abort = _blocking(AsyncClient.abort)
    hold = _blocking(AsyncClient.hold)
    resume = _blocking(AsyncClient.resume)
    refill = _blocking(AsyncClient.refill)
    statechart_svg = _blocking(AsyncClient.statechart_svg)
    openapi = _blocking(AsyncClient.openapi)
    events = _blocking_iter(AsyncClient.events)
    stream = _blocking_iter(AsyncClient.stream)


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
