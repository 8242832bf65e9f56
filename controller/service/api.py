"""The daemon's HTTP API (aiohttp, in the controller's event loop): routes, validation, errors.

Every error is a JSON object `{"error": message, "field": name-or-null, "errors": [...]}` with a
specific 4xx status; a bug answers 500 with no trace (the trace goes to the log). A configured
token is required on every request as `Authorization: Bearer <token>`. The OpenAPI document at
`/openapi.json` is built here from the same pydantic models that validate the requests.
"""

from __future__ import annotations

import asyncio
import hmac
import json
from collections.abc import Awaitable, Callable
from typing import Any, Literal, TypeVar

import structlog
from aiohttp import web
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from powderbot.controller.modes import Mode
from powderbot.controller.results import JobRejected, JobRequest
from powderbot.controller.service.daemon import Conflict, Daemon, JobNotFound
from powderbot.controller.service.events import Event
from powderbot.controller.service.loop_lag import LoopLagMonitor
from powderbot.controller.service.store import STATUSES, JobStore
from powderbot.statecharts.diagram import render

log = structlog.get_logger("powderbot.api")

ModeName = Literal[tuple(m.value for m in Mode)]  # type: ignore[valid-type]
SSE_HEARTBEAT_S = 15.0
REPLAY_BATCH = 500  # stored events per query when a client resumes with Last-Event-ID
Handler = Callable[[web.Request], Awaitable[web.StreamResponse]]
M = TypeVar("M", bound=BaseModel)

DAEMON: web.AppKey[Daemon] = web.AppKey("daemon", Daemon)
LAG: web.AppKey[LoopLagMonitor] = web.AppKey("lag", LoopLagMonitor)
CLOSING: web.AppKey[asyncio.Event] = web.AppKey("closing", asyncio.Event)
BODY_LIMIT: web.AppKey[int] = web.AppKey("body_limit", int)


class JobSubmission(BaseModel):
    """Body of POST /jobs. The lab's own limits (target range, materials) are checked after this."""

    model_config = ConfigDict(extra="forbid", strict=True)

    material: str = Field(min_length=1, max_length=100, description="powder name or alias (flour, NaCl, …)")
    target_mg: float = Field(gt=0, le=1e6, allow_inf_nan=False, description="mass to dispense, mg")
    tolerance_mg: float | None = Field(default=None, gt=0, le=1e6, allow_inf_nan=False)
    mode: ModeName = Field(default="adaptive-dual", description="method of Tables 2–3")  # type: ignore[valid-type]
    label: str = Field(default="", max_length=200)
    seed: int | None = Field(default=None, ge=0, le=2**32 - 1, description="simulated lab seed")


class HoldRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)

    reason: str = Field(default="", max_length=500)


class RefillRequest(BaseModel):
    """Body of POST /refill: the operator refilled a simulated lab's source container."""

    model_config = ConfigDict(extra="forbid", strict=True)

    material: str = Field(min_length=1, max_length=100, description="powder name or alias")
    mass_g: float | None = Field(
        default=None, gt=0, le=1000, allow_inf_nan=False, description="grams now in it (default: the lab's fill)"
    )


class ApiError(Exception):
    def __init__(self, status: int, message: str, field: str | None = None, errors: list[dict] | None = None):
        super().__init__(message)
        self.status = status
        self.message = message
        self.field = field
        self.errors = errors or [{"field": field, "message": message}]


def error_response(
    status: int,
    message: str,
    field: str | None = None,
    errors: list[dict] | None = None,
    headers: dict[str, str] | None = None,
) -> web.Response:
    body = {"error": message, "field": field, "errors": errors or [{"field": field, "message": message}]}
    return web.json_response(body, status=status, headers=headers)


# --- middleware ------------------------------------------------------------------------------------
@web.middleware
async def errors_middleware(request: web.Request, handler: Handler) -> web.StreamResponse:
    """Every failure as a JSON body with a specific status; never a trace to the client."""
    try:
        return await handler(request)
    except ApiError as exc:
        return error_response(exc.status, exc.message, exc.field, exc.errors)
    except web.HTTPRequestEntityTooLarge as exc:
        limit = request.app[BODY_LIMIT]
        return error_response(exc.status, f"request body too large: the limit is {limit} bytes")
    except web.HTTPException as exc:
        if exc.status < 400:
            raise
        allow = {"Allow": exc.headers["Allow"]} if "Allow" in exc.headers else None
        return error_response(exc.status, f"{exc.reason}: {request.method} {request.path}", headers=allow)
    except Exception:
        log.exception("api_internal_error", method=request.method, path=request.path)
        return error_response(500, "internal server error (details are in the daemon's log)")


def auth_middleware(token: str | None) -> Callable[..., Awaitable[web.StreamResponse]]:
    expected = f"Bearer {token}".encode() if token else None

    @web.middleware
    async def check(request: web.Request, handler: Handler) -> web.StreamResponse:
        if expected is not None:
            given = request.headers.get("Authorization", "").encode()
            if not hmac.compare_digest(given, expected):
                raise ApiError(401, "missing or wrong bearer token (Authorization: Bearer <token>)", "Authorization")
        return await handler(request)

    return check


# --- request parsing -------------------------------------------------------------------------------
def _reject_constant(name: str) -> None:
    raise ValueError(f"{name} is not valid JSON")


async def json_body(request: web.Request, *, required: bool = True) -> dict[str, Any]:
    raw = await request.read()
    if not raw.strip():
        if required:
            raise ApiError(400, "request body must be a JSON object")
        return {}
    try:
        body = json.loads(raw, parse_constant=_reject_constant)
    except (ValueError, UnicodeDecodeError) as exc:
        raise ApiError(400, f"malformed JSON: {exc}") from None
    if not isinstance(body, dict):
        raise ApiError(400, f"request body must be a JSON object, got {type(body).__name__}")
    return body


def validated(model: type[M], body: dict[str, Any]) -> M:
    try:
        return model.model_validate(body)
    except ValidationError as exc:
        errors = [{"field": ".".join(str(p) for p in e["loc"]) or None, "message": e["msg"]} for e in exc.errors()]
        first = errors[0]
        raise ApiError(422, f"{first['field']}: {first['message']}", first["field"], errors) from None


def int_query(request: web.Request, name: str, default: int, lo: int, hi: int) -> int:
    text = request.query.get(name)
    if text is None:
        return default
    try:
        value = int(text)
    except ValueError:
        raise ApiError(422, f"{name} must be an integer, got {text!r}", name) from None
    if not lo <= value <= hi:
        raise ApiError(422, f"{name} must be in [{lo}, {hi}], got {value}", name)
    return value


def _summary(job: dict[str, Any]) -> dict[str, Any]:
    result = job.get("result") or {}
    view = {k: v for k, v in job.items() if k != "result"}
    view["final_mg"] = result.get("final_mg")
    view["error_mg"] = result.get("error_mg")
    return view


# --- handlers --------------------------------------------------------------------------------------
async def submit_job(request: web.Request) -> web.Response:
    spec = validated(JobSubmission, await json_body(request))
    daemon = request.app[DAEMON]
    try:
        job = daemon.submit(JobRequest(**spec.model_dump()))
    except JobRejected as exc:
        raise ApiError(422, str(exc), exc.field) from None
    return web.json_response(
        {"id": job["id"], "status": job["status"]}, status=201, headers={"Location": f"/jobs/{job['id']}"}
    )


async def list_jobs(request: web.Request) -> web.Response:
    status = request.query.get("status")
    if status is not None and status not in STATUSES:
        raise ApiError(422, f"status must be one of {', '.join(STATUSES)}, got {status!r}", "status")
    limit = int_query(request, "limit", 200, 1, 1000)
    store = request.app[DAEMON].store
    jobs = store.with_status(status)[-limit:] if status else store.recent(limit)
    return web.json_response({"jobs": [_summary(j) for j in jobs]})


def _job_or_404(request: web.Request) -> dict[str, Any]:
    try:
        return request.app[DAEMON].job(request.match_info["id"])
    except JobNotFound as exc:
        raise ApiError(404, str(exc), "id") from None


async def get_job(request: web.Request) -> web.Response:
    return web.json_response(_job_or_404(request))


async def job_events(request: web.Request) -> web.Response:
    job = _job_or_404(request)
    after = int_query(request, "after", 0, 0, 2**62)
    limit = int_query(request, "limit", 10000, 1, 100000)
    events = request.app[DAEMON].store.events(job["id"], after_seq=after, limit=limit)
    return web.json_response({"job_id": job["id"], "events": events})


async def cancel_job(request: web.Request) -> web.Response:
    job = _job_or_404(request)
    try:
        return web.json_response(request.app[DAEMON].cancel(job["id"]))
    except Conflict as exc:
        raise ApiError(409, str(exc), "id") from None


async def abort(request: web.Request) -> web.Response:
    try:
        job_id = await request.app[DAEMON].abort()
    except (Conflict, TimeoutError) as exc:
        raise ApiError(409, str(exc) or "the job did not start in time to be aborted") from None
    return web.json_response({"aborting": job_id}, status=202)


async def hold(request: web.Request) -> web.Response:
    spec = validated(HoldRequest, await json_body(request, required=False))
    try:
        return web.json_response(await request.app[DAEMON].hold(spec.reason))
    except Conflict as exc:
        raise ApiError(409, str(exc)) from None


async def resume(request: web.Request) -> web.Response:
    await json_body(request, required=False)
    return web.json_response(await request.app[DAEMON].resume())


async def refill(request: web.Request) -> web.Response:
    spec = validated(RefillRequest, await json_body(request))
    try:
        return web.json_response(request.app[DAEMON].refill(spec.material, spec.mass_g))
    except JobRejected as exc:
        raise ApiError(422, str(exc), exc.field) from None
    except Conflict as exc:
        raise ApiError(409, str(exc)) from None


async def get_state(request: web.Request) -> web.Response:
    return web.json_response(request.app[DAEMON].snapshot())


_svg_cache: dict[str, bytes] = {}


async def statechart_svg(request: web.Request) -> web.Response:
    """The chart with the current state highlighted; rendered off the loop (graphviz runs `dot`)."""
    state = request.app[DAEMON].cell.state
    if state not in _svg_cache:
        _svg_cache[state] = await asyncio.to_thread(render, "svg", active=state)
    return web.Response(body=_svg_cache[state], content_type="image/svg+xml")


async def metrics(request: web.Request) -> web.Response:
    return web.json_response({"loop_lag_ms": request.app[LAG].stats_ms()})


async def reset_metrics(request: web.Request) -> web.Response:
    request.app[LAG].reset()
    return web.json_response({"loop_lag_ms": request.app[LAG].stats_ms()})


def _sse(kind: str, data: dict[str, Any], seq: int | None = None) -> bytes:
    head = f"id: {seq}\n" if seq is not None else ""
    return f"{head}event: {kind}\ndata: {json.dumps(data, default=str)}\n\n".encode()


def last_event_id(request: web.Request) -> int | None:
    """The `Last-Event-ID` header a reconnecting EventSource sends (or `?after=`), validated."""
    text = request.headers.get("Last-Event-ID", request.query.get("after"))
    if text is None or text == "":
        return None
    try:
        value = int(text)
    except ValueError:
        raise ApiError(422, f"Last-Event-ID must be an event seq (an integer), got {text!r}", "Last-Event-ID") from None
    if value < 0:
        raise ApiError(422, f"Last-Event-ID must be ≥ 0, got {value}", "Last-Event-ID")
    return value


async def event_stream(request: web.Request) -> web.StreamResponse:
    """Server-sent events: one `state` snapshot, then every EventBus event (optionally one job's).

    A client that reconnects with `Last-Event-ID` (or `?after=`) first gets the stored events it
    missed, oldest first, then the snapshot and the live stream, with no event sent twice.
    """
    only_job = request.query.get("job")
    after = last_event_id(request)
    daemon = request.app[DAEMON]
    closing = request.app[CLOSING]
    response = web.StreamResponse(headers={"Content-Type": "text/event-stream", "Cache-Control": "no-cache"})
    queue: asyncio.Queue[Event] = daemon.events.subscribe()  # before the replay: nothing falls between
    sent_up_to = 0

    def wanted(event: Event) -> bool:
        return event.seq > sent_up_to and (only_job is None or event.job_id == only_job)

    try:
        await response.prepare(request)
        if after is not None:
            sent_up_to = await _replay_stored(response, daemon.store, after, only_job)
        await response.write(_sse("state", daemon.snapshot()))
        while not closing.is_set():
            getter = asyncio.ensure_future(queue.get())
            stopper = asyncio.ensure_future(closing.wait())
            done, _ = await asyncio.wait({getter, stopper}, timeout=SSE_HEARTBEAT_S, return_when="FIRST_COMPLETED")
            stopper.cancel()
            if getter not in done:
                getter.cancel()
                await response.write(b": keepalive\n\n")
                continue
            event = getter.result()
            if wanted(event):
                await response.write(_sse(event.kind, event.to_dict(), event.seq))
        while not queue.empty():  # what the shutdown itself emitted (the aborted job's status)
            event = queue.get_nowait()
            if wanted(event):
                await response.write(_sse(event.kind, event.to_dict(), event.seq))
        # Said only on an orderly close: a stream that ends without it broke off, and a client
        # should reconnect with Last-Event-ID.
        await response.write(_sse("closing", {"reason": "daemon shutting down"}))
    except (ConnectionResetError, ConnectionError):
        pass  # the client went away
    finally:
        daemon.events.unsubscribe(queue)
    return response


async def _replay_stored(response: web.StreamResponse, store: JobStore, after: int, job_id: str | None) -> int:
    """Write the stored events after `after` in batches; returns the last seq written."""
    last = after
    while True:
        batch = store.events_after(last, job_id, limit=REPLAY_BATCH)
        for row in batch:
            await response.write(_sse(row["kind"], row, row["seq"]))
        if len(batch) < REPLAY_BATCH:
            return batch[-1]["seq"] if batch else last
        last = batch[-1]["seq"]


# --- the application -------------------------------------------------------------------------------
def build_app(daemon: Daemon, *, token: str | None, max_body_bytes: int, lag: LoopLagMonitor) -> web.Application:
    app = web.Application(middlewares=[errors_middleware, auth_middleware(token)], client_max_size=max_body_bytes)
    app[DAEMON] = daemon
    app[LAG] = lag
    app[CLOSING] = asyncio.Event()
    app[BODY_LIMIT] = max_body_bytes
    spec = openapi()
    app.router.add_get("/openapi.json", lambda request: _json(spec))
    app.router.add_post("/jobs", submit_job)
    app.router.add_get("/jobs", list_jobs)
    app.router.add_get("/jobs/{id}", get_job)
    app.router.add_get("/jobs/{id}/events", job_events)
    app.router.add_post("/jobs/{id}/cancel", cancel_job)
    app.router.add_post("/abort", abort)
    app.router.add_post("/hold", hold)
    app.router.add_post("/resume", resume)
    app.router.add_post("/refill", refill)
    app.router.add_get("/state", get_state)
    app.router.add_get("/statechart.svg", statechart_svg)
    app.router.add_get("/events", event_stream)
    app.router.add_get("/metrics", metrics)
    app.router.add_post("/metrics/reset", reset_metrics)
    return app


async def _json(data: dict[str, Any]) -> web.Response:
    return web.json_response(data)


# --- OpenAPI ---------------------------------------------------------------------------------------
def _ref(name: str) -> dict[str, str]:
    return {"$ref": f"#/components/schemas/{name}"}


def _responses(ok: int, ok_schema: dict[str, Any] | None, description: str, *errors: int) -> dict[str, Any]:
    reasons = {
        400: "malformed JSON",
        401: "missing or wrong bearer token",
        404: "no such job or route",
        409: "not possible in the current state",
        413: "request body too large",
        422: "a field is invalid (the error names it)",
        500: "internal error",
    }
    media = "image/svg+xml" if ok_schema is None else "application/json"
    schema = {"type": "string"} if ok_schema is None else ok_schema
    out: dict[str, Any] = {str(ok): {"description": description, "content": {media: {"schema": schema}}}}
    for code in (401, *errors):
        out[str(code)] = {
            "description": reasons[code],
            "content": {"application/json": {"schema": _ref("Error")}},
        }
    return out


def _body(name: str, required: bool) -> dict[str, Any]:
    return {"required": required, "content": {"application/json": {"schema": _ref(name)}}}


def openapi() -> dict[str, Any]:
    """The OpenAPI 3.1 document of this API (request schemas generated from the pydantic models)."""
    job_id = {"name": "id", "in": "path", "required": True, "schema": {"type": "string"}}
    obj = {"type": "object"}
    schemas = {
        "JobSubmission": JobSubmission.model_json_schema(),
        "HoldRequest": HoldRequest.model_json_schema(),
        "RefillRequest": RefillRequest.model_json_schema(),
        "Error": {
            "type": "object",
            "required": ["error", "field", "errors"],
            "properties": {
                "error": {"type": "string"},
                "field": {"type": ["string", "null"]},
                "errors": {"type": "array", "items": obj},
            },
        },
        "Job": {
            "type": "object",
            "required": ["id", "status", "request"],
            "properties": {
                "id": {"type": "string"},
                "status": {"enum": list(STATUSES)},
                "request": obj,
                "outcome": {"type": ["string", "null"]},
                "note": {"type": ["string", "null"]},
                "result": {"type": ["object", "null"]},
                "sim": {
                    "type": ["object", "null"],
                    "description": "the simulated world the job ran in, to replay it: seed and starting container",
                    "properties": {"seed": {"type": "integer"}, "container_mass_g": {"type": "number"}},
                },
            },
        },
        "State": {
            "type": "object",
            "required": ["state", "held", "held_reason", "current_job", "queued"],
            "properties": {
                "state": {"type": "string"},
                "held": {"type": "boolean"},
                "held_reason": {"type": "string"},
                "hold_pending": {"type": "boolean"},
                "current_job": {"type": ["string", "null"]},
                "queued": {"type": "integer"},
                "containers_g": {
                    "type": "object",
                    "additionalProperties": {"type": "number"},
                    "description": "grams in each simulated source container a job has used",
                },
            },
        },
    }
    paging = [
        {"name": "status", "in": "query", "required": False, "schema": {"enum": list(STATUSES)}},
        {
            "name": "limit",
            "in": "query",
            "required": False,
            "schema": {"type": "integer", "minimum": 1, "maximum": 1000},
        },
    ]
    event_paging = [
        {"name": "after", "in": "query", "required": False, "schema": {"type": "integer", "minimum": 0}},
        {
            "name": "limit",
            "in": "query",
            "required": False,
            "schema": {"type": "integer", "minimum": 1, "maximum": 100000},
        },
    ]
    paths = {
        "/jobs": {
            "post": {
                "summary": "queue a weighing job",
                "requestBody": _body("JobSubmission", True),
                "responses": _responses(201, obj, "queued: {id, status}", 400, 413, 422),
            },
            "get": {
                "summary": "jobs in submission order",
                "parameters": paging,
                "responses": _responses(200, obj, "{jobs: [...]}", 422),
            },
        },
        "/jobs/{id}": {
            "get": {
                "summary": "one job with its result",
                "parameters": [job_id],
                "responses": _responses(200, _ref("Job"), "the job", 404),
            }
        },
        "/jobs/{id}/events": {
            "get": {
                "summary": "a job's stored events",
                "parameters": [job_id, *event_paging],
                "responses": _responses(200, obj, "{job_id, events}", 404, 422),
            }
        },
        "/jobs/{id}/cancel": {
            "post": {
                "summary": "cancel a queued job",
                "parameters": [job_id],
                "responses": _responses(200, _ref("Job"), "cancelled", 404, 409),
            }
        },
        "/abort": {
            "post": {
                "summary": "abort the running job (safe retreat)",
                "responses": _responses(202, obj, "{aborting: id}", 409),
            }
        },
        "/hold": {
            "post": {
                "summary": "hold the cell (after the running job, if any)",
                "requestBody": _body("HoldRequest", False),
                "responses": _responses(200, _ref("State"), "state", 400, 409, 413, 422),
            }
        },
        "/resume": {
            "post": {
                "summary": "leave held and carry on with the queue",
                "responses": _responses(200, _ref("State"), "state", 400, 413),
            }
        },
        "/refill": {
            "post": {
                "summary": "the operator refilled a simulated source container (the depletion alert asks for it)",
                "requestBody": _body("RefillRequest", True),
                "responses": _responses(
                    200,
                    {
                        "type": "object",
                        "required": ["material", "before_g", "container_mass_g"],
                        "properties": {
                            "material": {"type": "string"},
                            "before_g": {"type": "number"},
                            "container_mass_g": {"type": "number"},
                        },
                    },
                    "{material, before_g, container_mass_g}",
                    400,
                    409,
                    413,
                    422,
                ),
            }
        },
        "/state": {
            "get": {
                "summary": "controller state, held reason, current job",
                "responses": _responses(200, _ref("State"), "state"),
            }
        },
        "/statechart.svg": {
            "get": {
                "summary": "the statechart with the current state highlighted",
                "responses": _responses(200, None, "SVG"),
            }
        },
        "/events": {
            "get": {
                "summary": "server-sent events: transitions, fill samples, scale readings, jobs",
                "parameters": [
                    {"name": "job", "in": "query", "required": False, "schema": {"type": "string"}},
                    {"name": "after", "in": "query", "required": False, "schema": {"type": "integer", "minimum": 0}},
                    {"name": "Last-Event-ID", "in": "header", "required": False, "schema": {"type": "integer"}},
                ],
                "responses": {
                    "200": {
                        "description": "text/event-stream",
                        "content": {"text/event-stream": {"schema": {"type": "string"}}},
                    },
                    "401": {"description": "missing or wrong bearer token"},
                },
            }
        },
        "/metrics": {"get": {"summary": "event loop lag", "responses": _responses(200, obj, "metrics")}},
        "/metrics/reset": {"post": {"summary": "restart the lag window", "responses": _responses(200, obj, "metrics")}},
        "/openapi.json": {"get": {"summary": "this document", "responses": _responses(200, obj, "OpenAPI")}},
    }
    return {
        "openapi": "3.1.0",
        "info": {"title": "powderbot daemon", "version": "1", "description": __doc__.strip().splitlines()[0]},
        "components": {
            "schemas": schemas,
            "securitySchemes": {"bearer": {"type": "http", "scheme": "bearer"}},
        },
        "security": [{"bearer": []}],
        "paths": paths,
    }
