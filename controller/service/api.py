"""The daemon's HTTP API (aiohttp, in the controller's event loop): routes, validation, errors.

Every error is an RFC 9457 `application/problem+json` object (type, title, status, detail, and
the `field` at fault plus all `errors` as extensions) with a specific 4xx status; a bug answers
500 with no trace (the trace goes to the log). A configured token is required on every request
but the web view's static files, as `Authorization: Bearer <token>`. Cross-site requests (a
foreign Origin or Host) and non-JSON bodies are refused. The OpenAPI document at `/openapi.json`
declares every operation and response; its schemas are generated from the wire models
(`service/wire.py`) that validate the requests and type the answers, narrowed to this daemon's
lab, and unknown query parameters are refused by its parameter lists.
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import hashlib
import hmac
import ipaddress
import json
import re
import sqlite3
from collections.abc import Awaitable, Callable, Mapping
from importlib import resources
from typing import Any, TypeVar
from urllib.parse import urlencode, urlsplit

import structlog
from aiohttp import web
from pydantic import BaseModel, ValidationError

from powderbot.controller.events import Event as BusEvent
from powderbot.controller.results import JobRejected, JobRequest
from powderbot.controller.service import wire
from powderbot.controller.service.batch import BatchRequest, VialSpec
from powderbot.controller.service.daemon import Conflict, Daemon, JobNotFound
from powderbot.controller.service.job_plot import plot_png
from powderbot.controller.service.limits import BODY_TIMEOUT_S, connection_middleware
from powderbot.controller.service.loop_lag import LoopLagMonitor
from powderbot.controller.service.store import JobStore
from powderbot.controller.service.wire import (
    MAX_SEQ,
    STATUSES,
    BatchSubmission,
    HoldRequest,
    Job,
    JobEventsQuery,
    JobSubmission,
    JobSummary,
    LabLimits,
    ListJobsQuery,
    RefillRequest,
    ResumeRequest,
    bounds,
)
from powderbot.statecharts.diagram import render

log = structlog.get_logger("powderbot.api")

SSE_HEARTBEAT_S = 15.0
REPLAY_BATCH = 500  # stored events per query when a client resumes with Last-Event-ID
Handler = Callable[[web.Request], Awaitable[web.StreamResponse]]
M = TypeVar("M", bound=BaseModel)

DAEMON: web.AppKey[Daemon] = web.AppKey("daemon", Daemon)
LAG: web.AppKey[LoopLagMonitor] = web.AppKey("lag", LoopLagMonitor)
CLOSING: web.AppKey[asyncio.Event] = web.AppKey("closing", asyncio.Event)
BODY_LIMIT: web.AppKey[int] = web.AppKey("body_limit", int)
GUARD: web.AppKey[HostGuard] = web.AppKey("guard")


PROBLEM_BASE = "urn:powderbot:problem:"  # + a slug below: each problem's `type`
PROBLEM_SLUGS = {
    400: "malformed-request",
    401: "unauthorized",
    403: "forbidden",
    404: "not-found",
    405: "method-not-allowed",
    408: "request-timeout",
    409: "conflict",
    413: "body-too-large",
    415: "unsupported-media-type",
    422: "invalid-field",
    500: "internal-error",
}
PROBLEM_TITLES = {
    400: "Malformed request",
    401: "Missing or wrong bearer token",
    403: "Cross-site request refused",
    404: "Not found",
    405: "Method not allowed",
    408: "Request not sent in time",
    409: "Not possible in the current state",
    413: "Request body too large",
    415: "Request body must be JSON",
    422: "Invalid field",
    500: "Internal server error",
}
PROBLEM_JSON = "application/problem+json"


class ApiError(Exception):
    """An RFC 9457 problem: `status`, `detail`, the `field` at fault (an extension) and all `errors`."""

    def __init__(
        self,
        status: int,
        message: str,
        field: str | None = None,
        errors: list[wire.ProblemError] | None = None,
        *,
        slug: str | None = None,
        title: str | None = None,
        headers: dict[str, str] | None = None,
    ):
        super().__init__(message)
        self.status = status
        self.message = message
        self.field = field
        self.errors: list[wire.ProblemError] = errors or [{"field": field, "message": message}]
        self.slug = slug
        self.title = title
        self.headers = headers


def problem(
    status: int,
    detail: str,
    field: str | None = None,
    errors: list[wire.ProblemError] | None = None,
    *,
    slug: str | None = None,
    title: str | None = None,
    instance: str | None = None,
) -> wire.Problem:
    """The problem-details object (RFC 9457) with this API's extensions `field` and `errors`."""
    body: wire.Problem = {
        "type": PROBLEM_BASE + (slug or PROBLEM_SLUGS.get(status, "error")),
        "title": title or PROBLEM_TITLES.get(status, "Error"),
        "status": status,
        "detail": detail,
        "field": field,
        "errors": errors or [{"field": field, "message": detail}],
    }
    if instance is not None:
        body["instance"] = instance
    return body


def error_response(
    status: int,
    message: str,
    field: str | None = None,
    errors: list[wire.ProblemError] | None = None,
    headers: dict[str, str] | None = None,
    *,
    slug: str | None = None,
    title: str | None = None,
    instance: str | None = None,
) -> web.Response:
    """An `application/problem+json` response."""
    body = problem(status, message, field, errors, slug=slug, title=title, instance=instance)
    return web.json_response(body, status=status, headers=headers, content_type=PROBLEM_JSON)


# --- middleware ------------------------------------------------------------------------------------
@web.middleware
async def errors_middleware(request: web.Request, handler: Handler) -> web.StreamResponse:
    """Every failure as a problem-details body with a specific status; never a trace to the client."""
    try:
        return await handler(request)
    except ApiError as exc:
        response = error_response(
            exc.status,
            exc.message,
            exc.field,
            exc.errors,
            exc.headers,
            slug=exc.slug,
            title=exc.title,
            instance=request.path,
        )
        if exc.headers is not None and exc.headers.get("Connection") == "close":
            response.force_close()  # the body was not read (too large, or too slow): no lingering for it
        return response
    except web.HTTPRequestEntityTooLarge as exc:
        limit = request.app[BODY_LIMIT]
        return error_response(exc.status, f"request body too large: the limit is {limit} bytes", instance=request.path)
    except web.HTTPException as exc:
        if exc.status < 400:
            raise
        allow = {"Allow": exc.headers["Allow"]} if "Allow" in exc.headers else None
        return error_response(
            exc.status, f"{exc.reason}: {request.method} {request.path}", headers=allow, instance=request.path
        )
    except sqlite3.DatabaseError as exc:  # locked by another process, full, read-only, a corrupt page
        message = request.app[DAEMON].store_unusable(exc)
        return error_response(409, message, instance=request.path)
    except Exception:
        log.exception("api_internal_error", method=request.method, path=request.path)
        return error_response(500, "internal server error (details are in the daemon's log)", instance=request.path)


PUBLIC_PATHS = ("/", "/web/")  # the web view's static files: no data in them, so no token needed


def _is_public(request: web.Request) -> bool:
    return request.method in ("GET", "HEAD") and (request.path == "/" or request.path.startswith("/web/"))


def auth_middleware(token: str | None) -> Callable[..., Awaitable[web.StreamResponse]]:
    """A configured token is required on every request but the web view's static files."""
    expected = f"Bearer {token}".encode() if token else None

    @web.middleware
    async def check(request: web.Request, handler: Handler) -> web.StreamResponse:
        if expected is not None and not _is_public(request):
            given = request.headers.get("Authorization", "").encode("utf-8", "surrogateescape")
            if not hmac.compare_digest(given, expected):
                # RFC 9110 §11.6.1: a 401 names the scheme the client must use.
                raise ApiError(
                    401,
                    "missing or wrong bearer token (Authorization: Bearer <token>)",
                    "Authorization",
                    headers={"WWW-Authenticate": 'Bearer realm="powderbot"'},
                )
        return await handler(request)

    return check


class HostGuard:
    """Which `Host` values the daemon answers to: its own address once bound (stops DNS rebinding).

    On a loopback address any loopback name with the daemon's port is its own (localhost,
    127.0.0.1, [::1]); on a named address only that address. Bound to a wildcard (0.0.0.0, ::)
    it has no one address, and the required token guards it instead.
    """

    LOOPBACK_NAMES = frozenset({"localhost", "127.0.0.1", "[::1]"})

    def __init__(self) -> None:
        self.allowed: frozenset[str] | None = None  # None: any host (a wildcard bind, with a token)
        self.bound = False  # not yet bound (an app under test): loopback names on any port

    def bind(self, host: str, port: int) -> None:
        """Called once the site listens, with the address it bound."""
        self.bound = True
        if host in ("0.0.0.0", "::", ""):
            self.allowed = None
            return
        names = {host.lower()}
        if _loopback(host):
            names |= {"localhost", "127.0.0.1", "::1"}
        hosts = {f"[{n}]" if ":" in n else n for n in names}
        allowed = {f"{h}:{port}" for h in hosts}
        if port == 80:
            allowed |= hosts
        self.allowed = frozenset(allowed)

    def host_ok(self, host: str) -> bool:
        """Whether a request's Host header names this daemon."""
        if not self.bound:
            name = host.lower().rsplit(":", 1)[0] if not host.endswith("]") else host.lower()
            return name in self.LOOPBACK_NAMES
        return self.allowed is None or host.lower() in self.allowed


def _loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


JSON_TYPES = ("application/json",)


def _is_json_type(content_type: str) -> bool:
    media = content_type.split(";", 1)[0].strip().lower()
    return media in JSON_TYPES or (media.startswith("application/") and media.endswith("+json"))


@web.middleware
async def guard_middleware(request: web.Request, handler: Handler) -> web.StreamResponse:
    """Refuse cross-site requests and non-JSON bodies before anything else reads the request.

    * `Host` must be the daemon's own address (a DNS-rebinding page sends its own name);
    * an `Origin` (or `Sec-Fetch-Site: cross-site`) from another site is refused: browsers send
      both on cross-site requests, and a form or `fetch` with `text/plain` needs no preflight;
    * a body must be `application/json`: a `text/plain` POST never reaches a handler (an empty
      body's Content-Type does not matter: some clients label nothing `application/octet-stream`).
    """
    limit = request.app[BODY_LIMIT]
    if request.content_length is not None and request.content_length > limit:  # before a byte of it is read
        raise ApiError(413, f"request body too large: the limit is {limit} bytes", headers={"Connection": "close"})
    guard = request.app[GUARD]
    host = request.headers.get("Host", "")
    if not guard.host_ok(host):
        raise ApiError(403, f"Host {host!r} is not this daemon's address", "Host", slug="foreign-host",
                       title="Foreign Host refused")
    origin = request.headers.get("Origin")
    if origin is not None:
        parsed = urlsplit(origin)
        if parsed.scheme not in ("http", "https") or parsed.netloc.lower() != host.lower():
            raise ApiError(403, f"Origin {origin!r} is not this daemon's own (cross-site requests are refused)",
                           "Origin", slug="foreign-origin", title="Cross-site request refused")
    if request.headers.get("Sec-Fetch-Site") == "cross-site":
        raise ApiError(403, "cross-site requests are refused", "Sec-Fetch-Site", slug="foreign-origin",
                       title="Cross-site request refused")
    if request.method in ("POST", "PUT", "PATCH"):
        content_type = request.headers.get("Content-Type")
        has_body = (request.content_length or 0) > 0 or "chunked" in request.headers.get("Transfer-Encoding", "")
        if has_body and (content_type is None or not _is_json_type(content_type)):
            raise ApiError(415, f"request bodies must be application/json, got {content_type or 'no Content-Type'}",
                           "Content-Type")
    return await handler(request)


def query_middleware(allowed: dict[tuple[str, str], frozenset[str]]) -> Callable[..., Awaitable[web.StreamResponse]]:
    """An unknown query parameter is a 422 naming it, never silently ignored (`?offset=`)."""

    @web.middleware
    async def check(request: web.Request, handler: Handler) -> web.StreamResponse:
        route = request.match_info.route.resource
        if route is not None:
            method = "GET" if request.method == "HEAD" else request.method
            known = allowed.get((method, route.canonical), frozenset())
            for name in request.query:
                if name not in known:
                    accepted = ", ".join(sorted(known)) or "none"
                    raise ApiError(422, f"unknown query parameter {name!r} (accepted: {accepted})", name)
        return await handler(request)

    return check


# --- request parsing -------------------------------------------------------------------------------
MAX_JSON_DEPTH = 32  # no request of the API nests deeper than a few levels


def _depth(value: Any) -> int:
    """How deeply `value` nests lists and objects (iteratively: a deep body cannot blow the stack)."""
    deepest, todo = 0, [(value, 1)]
    while todo:
        item, level = todo.pop()
        if isinstance(item, dict | list):
            deepest = max(deepest, level)
            if level <= MAX_JSON_DEPTH:
                todo.extend((v, level + 1) for v in (item.values() if isinstance(item, dict) else item))
    return deepest


def _reject_constant(name: str) -> None:
    raise ValueError(f"{name} is not valid JSON")


async def json_body(request: web.Request, *, required: bool = True) -> dict[str, Any]:
    try:
        async with asyncio.timeout(BODY_TIMEOUT_S):  # wall time: a body sent byte by byte holds nothing
            raw = await request.read()
    except TimeoutError:
        late = f"request body not sent within {BODY_TIMEOUT_S:g} s"
        raise ApiError(408, late, headers={"Connection": "close"}) from None
    if not raw.strip():
        if required:
            raise ApiError(400, "request body must be a JSON object")
        return {}
    try:
        body = json.loads(raw, parse_constant=_reject_constant)
    except RecursionError:
        raise ApiError(400, f"malformed JSON: nested deeper than {MAX_JSON_DEPTH} levels") from None
    except (ValueError, UnicodeDecodeError) as exc:
        raise ApiError(400, f"malformed JSON: {exc}") from None
    if _depth(body) > MAX_JSON_DEPTH:
        raise ApiError(400, f"malformed JSON: nested deeper than {MAX_JSON_DEPTH} levels")
    if not isinstance(body, dict):
        raise ApiError(400, f"request body must be a JSON object, got {type(body).__name__}")
    return body


def validated(model: type[M], body: dict[str, Any]) -> M:
    try:
        return model.model_validate(body)
    except ValidationError as exc:
        errors: list[wire.ProblemError] = [
            {"field": ".".join(str(p) for p in e["loc"]) or None, "message": e["msg"]} for e in exc.errors()
        ]
        first = errors[0]
        raise ApiError(422, f"{first['field']}: {first['message']}", first["field"], errors) from None


def int_query(request: web.Request, model: type[BaseModel], name: str) -> int:
    """The integer query parameter `name`, within the bounds `model` (the schema's source) states."""
    lo, hi = bounds(model, name)
    text = request.query.get(name)
    if text is None:
        return int(model.model_fields[name].default)
    try:
        value = int(text)
    except ValueError:
        raise ApiError(422, f"{name} must be an integer, got {text!r}", name) from None
    if not lo <= value <= hi:
        raise ApiError(422, f"{name} must be in [{lo}, {hi}], got {value}", name)
    return value


def _summary(job: Job) -> JobSummary:
    result = job["result"]
    return {
        "id": job["id"],
        "request": job["request"],
        "status": job["status"],
        "created_at": job["created_at"],
        "started_at": job["started_at"],
        "finished_at": job["finished_at"],
        "outcome": job["outcome"],
        "note": job["note"],
        "sim": job["sim"],
        "final_mg": None if result is None else result.get("final_mg"),
        "error_mg": None if result is None else result.get("error_mg"),
    }


# --- handlers --------------------------------------------------------------------------------------
IDEMPOTENCY_KEY = re.compile(r"^[\x21-\x7e]{1,200}$")  # visible ASCII, as the IETF draft's examples


def _digest(spec: JobSubmission | BatchSubmission) -> str:
    """What makes two submissions "the same body": the validated request, defaults filled in."""
    return hashlib.sha256(json.dumps(spec.model_dump(), sort_keys=True).encode()).hexdigest()


async def submit_job(request: web.Request) -> web.Response:
    """Queue a job. With an `Idempotency-Key` a retried submission answers the first one's job."""
    key = request.headers.get("Idempotency-Key")
    if key is not None and not IDEMPOTENCY_KEY.match(key):
        raise ApiError(422, "Idempotency-Key must be 1–200 visible ASCII characters", "Idempotency-Key")
    body = await json_body(request)
    # A body with `vials` is a batch; one with both `vials` and `target_mg` is refused by name.
    spec: JobSubmission | BatchSubmission = (
        validated(BatchSubmission, body) if "vials" in body else validated(JobSubmission, body)
    )
    daemon = request.app[DAEMON]
    digest = _digest(spec)
    # No await from here to set_idempotency: two concurrent retries cannot both create a job.
    if key is not None and (seen := daemon.store.by_idempotency_key(key)) is not None:
        job, first_digest = seen
        if first_digest != digest:
            raise ApiError(
                422,
                f"Idempotency-Key {key!r} was used for a different request (job {job['id']})",
                "Idempotency-Key",
                slug="idempotency-key-reused",
                title="Idempotency-Key reused with a different body",
            )
        headers = {"Location": f"/jobs/{job['id']}", "Idempotent-Replayed": "true"}
        replayed: wire.JobCreated = {"id": job["id"], "status": job["status"]}
        return web.json_response(replayed, status=200, headers=headers)
    try:
        submitted = _batch_request(spec) if isinstance(spec, BatchSubmission) else JobRequest(**spec.model_dump())
        job = daemon.submit(submitted)
    except JobRejected as exc:
        raise ApiError(422, str(exc), exc.field) from None
    except Conflict as exc:  # the store cannot be written: nothing is accepted until it can
        raise ApiError(409, str(exc)) from None
    if key is not None:
        daemon.store.set_idempotency(job["id"], key, digest)
    created: wire.JobCreated = {"id": job["id"], "status": job["status"]}
    return web.json_response(created, status=201, headers={"Location": f"/jobs/{job['id']}"})


def _batch_request(spec: BatchSubmission) -> BatchRequest:
    vials = [VialSpec(v.target_mg, v.tolerance_mg) for v in spec.vials]
    return BatchRequest.of(
        spec.material, vials, tolerance_mg=spec.tolerance_mg, mode=spec.mode, label=spec.label, seed=spec.seed
    )


def encode_cursor(seq: int, order: str, status: str | None) -> str:
    """An opaque cursor: where the next page starts, and the query it belongs to."""
    raw = json.dumps({"v": 1, "after": seq, "order": order, "status": status}, separators=(",", ":"))
    return base64.urlsafe_b64encode(raw.encode()).decode().rstrip("=")


def decode_cursor(text: str, order: str, status: str | None) -> int:
    """The seq a cursor continues after; 422 if it is not one of ours or belongs to another query."""
    try:
        data = json.loads(base64.urlsafe_b64decode(text + "=" * (-len(text) % 4)))
        seq = data["after"]
        ok = data.get("v") == 1 and isinstance(seq, int) and not isinstance(seq, bool) and 0 <= seq <= MAX_SEQ
    except (ValueError, TypeError, KeyError, binascii.Error):
        ok = False
    if not ok:
        raise ApiError(422, "cursor is not one this daemon issued (use the `next` of a previous page)", "cursor")
    if data.get("order") != order or data.get("status") != status:
        raise ApiError(422, "cursor belongs to a query with another status or order", "cursor")
    return int(seq)


async def list_jobs(request: web.Request) -> web.Response:
    """A page of jobs in submission order (`order=desc`: newest first) and the cursor of the next."""
    status = request.query.get("status")
    if status is not None and status not in STATUSES:
        raise ApiError(422, f"status must be one of {', '.join(STATUSES)}, got {status!r}", "status")
    order = request.query.get("order", "asc")
    if order not in ("asc", "desc"):
        raise ApiError(422, f"order must be asc or desc, got {order!r}", "order")
    limit = int_query(request, ListJobsQuery, "limit")
    cursor = request.query.get("cursor")
    after = decode_cursor(cursor, order, status) if cursor is not None else None
    rows = request.app[DAEMON].store.page(status=status, after_seq=after, limit=limit + 1, descending=order == "desc")
    more = len(rows) > limit
    rows = rows[:limit]
    next_cursor = encode_cursor(rows[-1][0], order, status) if more else None
    headers = {}
    if next_cursor is not None:
        query = {"cursor": next_cursor, "limit": str(limit), "order": order, **({"status": status} if status else {})}
        headers["Link"] = f'</jobs?{urlencode(query)}>; rel="next"'
    body: wire.JobPage = {"jobs": [_summary(job) for _, job in rows], "next": next_cursor}
    return web.json_response(body, headers=headers)


def _job_or_404(request: web.Request) -> Job:
    try:
        return request.app[DAEMON].job(request.match_info["id"])
    except JobNotFound as exc:
        raise ApiError(404, str(exc), "id") from None


async def get_job(request: web.Request) -> web.Response:
    return web.json_response(_job_or_404(request))


async def job_events(request: web.Request) -> web.Response:
    job = _job_or_404(request)
    after = int_query(request, JobEventsQuery, "after")
    limit = int_query(request, JobEventsQuery, "limit")
    events = request.app[DAEMON].store.events(job["id"], after_seq=after, limit=limit)
    body: wire.JobEvents = {"job_id": job["id"], "events": events}
    return web.json_response(body)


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
    body: wire.AbortAccepted = {"aborting": job_id}
    return web.json_response(body, status=202)


async def hold(request: web.Request) -> web.Response:
    spec = validated(HoldRequest, await json_body(request, required=False))
    try:
        return web.json_response(await request.app[DAEMON].hold(spec.reason))
    except Conflict as exc:
        raise ApiError(409, str(exc)) from None


async def resume(request: web.Request) -> web.Response:
    validated(ResumeRequest, await json_body(request, required=False))  # unknown keys are refused
    try:
        return web.json_response(await request.app[DAEMON].resume())
    except Conflict as exc:
        raise ApiError(409, str(exc)) from None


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


async def job_plot(request: web.Request) -> web.Response:
    """The job's mass against dispensing time as a PNG (matplotlib Agg, rendered off the loop)."""
    job = _job_or_404(request)
    events = request.app[DAEMON].store.events(job["id"])
    png = await asyncio.to_thread(plot_png, job, events)
    return web.Response(body=png, content_type="image/png", headers={"Cache-Control": "no-store"})


WEB_FILES = {
    "index.html": "text/html",
    "app.js": "text/javascript",
    "style.css": "text/css",
    "favicon.svg": "image/svg+xml",
}
WEB_HEADERS = {
    # The page loads only its own files and talks only to this daemon; no one may frame its buttons.
    "Content-Security-Policy": "default-src 'self'; img-src 'self' blob: data:; frame-ancestors 'none'; "
    "base-uri 'none'; form-action 'none'",
    "X-Frame-Options": "DENY",
    "X-Content-Type-Options": "nosniff",
    "Cache-Control": "no-cache",
}


def _web_file(name: str) -> bytes:
    return resources.files("powderbot.controller.service").joinpath("web", name).read_bytes()


async def web_index(request: web.Request) -> web.Response:
    """The live web view (controller/service/web/index.html)."""
    return web.Response(body=_web_file("index.html"), content_type="text/html", charset="utf-8", headers=WEB_HEADERS)


async def web_asset(request: web.Request) -> web.Response:
    """The web view's script and style sheet."""
    name = request.match_info["name"]
    if name not in WEB_FILES:
        raise ApiError(404, f"no web file {name!r}", "name")
    return web.Response(body=_web_file(name), content_type=WEB_FILES[name], charset="utf-8", headers=WEB_HEADERS)


def _metrics(lag: LoopLagMonitor) -> wire.Metrics:
    return {"loop_lag_ms": lag.stats_ms()}


async def metrics(request: web.Request) -> web.Response:
    return web.json_response(_metrics(request.app[LAG]))


async def reset_metrics(request: web.Request) -> web.Response:
    request.app[LAG].reset()
    return web.json_response(_metrics(request.app[LAG]))


def _sse(kind: str, data: Mapping[str, Any], seq: int | None = None) -> bytes:
    head = f"id: {seq}\n" if seq is not None else ""
    return f"{head}event: {kind}\ndata: {json.dumps(data, default=str)}\n\n".encode()


def last_event_id(request: web.Request) -> int | None:
    """The `Last-Event-ID` header a reconnecting EventSource sends (or `?after=`), validated.

    Both are checked when both are given (the header wins): a bad `after` is never ignored."""
    given = [
        v
        for v in (_event_seq("after", request.query.get("after")),
                  _event_seq("Last-Event-ID", request.headers.get("Last-Event-ID")))
        if v is not None
    ]
    return given[-1] if given else None


def _event_seq(name: str, text: str | None) -> int | None:
    if text is None or text == "":
        return None
    try:
        value = int(text)
    except ValueError:
        raise ApiError(422, f"{name} must be an event seq (an integer), got {text!r}", name) from None
    if not 0 <= value <= MAX_SEQ:
        raise ApiError(422, f"{name} must be an event seq in [0, {MAX_SEQ}], got {value}", name)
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
    queue: asyncio.Queue[BusEvent] = daemon.events.subscribe()  # before the replay: nothing falls between
    sent_up_to = 0

    def wanted(event: BusEvent) -> bool:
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
def build_app(
    daemon: Daemon, *, token: str | None, max_body_bytes: int, lag: LoopLagMonitor
) -> web.Application:
    """The aiohttp application; the server calls `app[GUARD].bind(host, port)` once it listens."""
    spec = openapi(secured=token is not None, limits=lab_limits(daemon))
    app = web.Application(
        middlewares=[
            connection_middleware,
            errors_middleware,
            guard_middleware,
            auth_middleware(token),
            query_middleware(query_names(spec)),
        ],
        client_max_size=max_body_bytes,
    )
    app[DAEMON] = daemon
    app[LAG] = lag
    app[CLOSING] = asyncio.Event()
    app[BODY_LIMIT] = max_body_bytes
    app[GUARD] = HostGuard()
    app.router.add_get("/openapi.json", lambda request: _json(spec))
    app.router.add_post("/jobs", submit_job)
    app.router.add_get("/jobs", list_jobs)
    app.router.add_get("/jobs/{id}", get_job)
    app.router.add_get("/jobs/{id}/events", job_events)
    app.router.add_get("/jobs/{id}/plot.png", job_plot)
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
    app.router.add_get("/", web_index)
    app.router.add_get("/web/{name}", web_asset)
    return app


def query_names(spec: dict[str, Any]) -> dict[tuple[str, str], frozenset[str]]:
    """(method, path) → the query parameters the OpenAPI document declares for it."""
    return {
        (method.upper(), path): frozenset(p["name"] for p in op.get("parameters", []) if p["in"] == "query")
        for path, item in spec["paths"].items()
        for method, op in item.items()
    }


async def _json(data: dict[str, Any]) -> web.Response:
    return web.json_response(data)


# --- OpenAPI ---------------------------------------------------------------------------------------
# The schemas are generated from the wire models (`wire.component_schemas`); what is declared here
# is what only the routes know: the operations, their parameters, answers, headers and links.
REF_TEMPLATE = "#/components/schemas/{model}"


def _ref(name: str) -> dict[str, str]:
    return {"$ref": REF_TEMPLATE.format(model=name)}


ERROR_REASONS = {
    400: "malformed JSON",
    401: "missing or wrong bearer token",
    403: "a foreign Origin or Host (cross-site requests are refused)",
    404: "no such job or file",
    409: "not possible in the current state",
    413: "request body too large",
    415: "the request body is not application/json",
    422: "a field, header or query parameter is invalid (the problem's `field` names it)",
}
JOB_OPERATIONS = ("getJob", "getJobEvents", "getJobPlot", "cancelJob")


def lab_limits(daemon: Daemon) -> LabLimits:
    """What this daemon accepts beyond the shapes: its library's powders (names and aliases), its
    `[dispense]` target range, its rack's vials."""
    keys: dict[str, None] = {}
    for material in daemon.library.materials:
        keys.update(dict.fromkeys((material.name, *material.aliases)))
    d = daemon.lab.dispense
    return LabLimits(tuple(keys), d.target_min_mg, d.target_max_mg, len(daemon.lab.locations.vials))


def _responses(
    ok: int, schema: dict[str, Any], description: str, *errors: int, media: str = "application/json"
) -> dict[str, Any]:
    out: dict[str, Any] = {str(ok): {"description": description, "content": {media: {"schema": schema}}}}
    for code in sorted({401, 403, 422, *errors}):
        out[str(code)] = {"description": ERROR_REASONS[code], "content": {PROBLEM_JSON: {"schema": _ref("Problem")}}}
    return out


def _body(name: str, required: bool) -> dict[str, Any]:
    return {"required": required, "content": {"application/json": {"schema": _ref(name)}}}


def _links(*operations: str) -> dict[str, Any]:
    """OpenAPI links from an answer carrying a job's `id` to the operations on that job (stateful tests)."""
    return {op: {"operationId": op, "parameters": {"id": "$response.body#/id"}} for op in operations}


def _parameters(model: type[BaseModel], where: str = "query") -> list[dict[str, Any]]:
    """A query model's fields as OpenAPI parameters (a field that may be absent is not nullable)."""
    out = []
    for name, schema in model.model_json_schema()["properties"].items():
        schema = dict(schema)
        description = schema.pop("description", "")
        schema.pop("title", None)
        if schema.get("default", 0) is None:  # absent, not null
            del schema["default"]
        branches = [b for b in schema.pop("anyOf", []) if b != {"type": "null"}]
        if branches:
            schema.update(branches[0])
        out.append({"name": name, "in": where, "required": False, "schema": schema, "description": description})
    return out


def _operation(
    operation_id: str, summary: str, responses: dict[str, Any], **extra: Any
) -> dict[str, Any]:
    return {"operationId": operation_id, "summary": summary, **extra, "responses": responses}


def openapi(*, secured: bool = True, limits: LabLimits | None = None) -> dict[str, Any]:
    """The OpenAPI 3.1 document of this API, its schemas generated from `wire`'s models.

    `secured`: the daemon has a token. Only then does the document require a bearer token and
    list 401 answers; a daemon without one answers every request without credentials.
    `limits`: the daemon's lab, which narrows the requests to the ones it accepts (None: the
    shapes alone, as for a document read without a daemon).
    """
    job_id = {"name": "id", "in": "path", "required": True, "schema": {"type": "string", "minLength": 1}}
    idempotency = {
        "name": "Idempotency-Key",
        "in": "header",
        "required": False,
        "schema": {"type": "string", "pattern": IDEMPOTENCY_KEY.pattern},
        "description": "a retried submission with the same key and body answers 200 with the first job",
    }
    created_headers = {"Location": {"schema": {"type": "string"}}}
    submitted = _responses(201, _ref("JobCreated"), "queued", 400, 413, 415)
    submitted["201"] |= {"headers": created_headers, "links": _links(*JOB_OPERATIONS)}
    submitted["200"] = {
        "description": "the job an earlier request with this Idempotency-Key and body created",
        "headers": {**created_headers, "Idempotent-Replayed": {"schema": {"const": "true"}}},
        "content": {"application/json": {"schema": _ref("JobCreated")}},
        "links": _links(*JOB_OPERATIONS),
    }
    listed = _responses(200, _ref("JobPage"), "a page of jobs")
    listed["200"]["headers"] = {"Link": {"schema": {"type": "string"}, "description": 'rel="next"'}}
    cancelled = _responses(200, _ref("Job"), "cancelled", 404, 409, 415)
    cancelled["200"]["links"] = _links("getJob", "getJobEvents", "getJobPlot")
    web_asset = _responses(200, {"type": "string"}, "", 404)
    web_asset["200"] = {
        "description": "the file, in its own media type (the script, the style sheet, the icon)",
        "content": {media: {"schema": {"type": "string"}} for media in sorted(set(WEB_FILES.values()))},
    }
    last_event = {"name": "Last-Event-ID", "in": "header", "required": False,
                  "schema": {"type": "integer", "minimum": 0, "maximum": MAX_SEQ}}  # fmt: skip
    state = _ref("State")
    paths: dict[str, dict[str, dict[str, Any]]] = {
        "/jobs": {
            "post": _operation(
                "submitJob",
                "queue a weighing job, or a batch (`vials`: one powder into several vials in one trip)",
                submitted,
                parameters=[idempotency],
                requestBody={
                    "required": True,
                    "content": {
                        "application/json": {"schema": {"oneOf": [_ref("JobSubmission"), _ref("BatchSubmission")]}}
                    },
                },
            ),
            "get": _operation(
                "listJobs", "jobs in submission order, a page at a time", listed, parameters=_parameters(ListJobsQuery)
            ),
        },
        "/jobs/{id}": {
            "get": _operation(
                "getJob", "one job with its result", _responses(200, _ref("Job"), "the job", 404), parameters=[job_id]
            )
        },
        "/jobs/{id}/events": {
            "get": _operation(
                "getJobEvents",
                "a job's stored events",
                _responses(200, _ref("JobEvents"), "the job's events", 404),
                parameters=[job_id, *_parameters(JobEventsQuery)],
            )
        },
        "/jobs/{id}/plot.png": {
            "get": _operation(
                "getJobPlot",
                "the job's mass against dispensing time",
                _responses(200, {"type": "string", "format": "binary"}, "PNG", 404, media="image/png"),
                parameters=[job_id],
            )
        },
        "/jobs/{id}/cancel": {
            "post": _operation("cancelJob", "cancel a queued job", cancelled, parameters=[job_id])
        },
        "/abort": {
            "post": _operation(
                "abortJob",
                "abort the running job (safe retreat)",
                _responses(202, _ref("AbortAccepted"), "aborting", 409, 415),
            )
        },
        "/hold": {
            "post": _operation(
                "holdCell",
                "hold the cell (after the running job, if any)",
                _responses(200, state, "state", 400, 409, 413, 415),
                requestBody=_body("HoldRequest", False),
            )
        },
        "/resume": {
            "post": _operation(
                "resumeCell",
                "leave held and carry on with the queue",
                _responses(200, state, "state", 400, 413, 415),
            )
        },
        "/refill": {
            "post": _operation(
                "refillContainer",
                "the operator refilled a simulated source container (the depletion alert asks for it)",
                _responses(200, _ref("RefillResult"), "refilled", 400, 409, 413, 415),
                requestBody=_body("RefillRequest", True),
            )
        },
        "/state": {
            "get": _operation("getState", "controller state, held reason, current job", _responses(200, state, "state"))
        },
        "/statechart.svg": {
            "get": _operation(
                "getStatechart",
                "the statechart with the current state highlighted",
                _responses(200, {"type": "string"}, "SVG", media="image/svg+xml"),
            )
        },
        "/events": {
            "get": _operation(
                "streamEvents",
                "server-sent events: transitions, fill samples, scale readings, jobs",
                _responses(200, _ref("ServerSentEvent"), "the event stream, one event each", media="text/event-stream"),
                parameters=[*_parameters(wire.EventStreamQuery), last_event],
            )
        },
        "/metrics": {"get": _operation("getMetrics", "event loop lag", _responses(200, _ref("Metrics"), "metrics"))},
        "/metrics/reset": {
            "post": _operation(
                "resetMetrics", "restart the lag window", _responses(200, _ref("Metrics"), "metrics", 415)
            )
        },
        "/openapi.json": {
            "get": _operation("getOpenAPI", "this document", _responses(200, _ref("OpenAPI"), "OpenAPI"))
        },
        "/": {
            "get": _operation(
                "getWebView",
                "the live web view (no token needed for the page; it asks for one)",
                _responses(200, {"type": "string"}, "HTML", media="text/html"),
                security=[],
            )
        },
        "/web/{name}": {
            "get": _operation(
                "getWebAsset",
                "the web view's script, style sheet and icon",
                web_asset,
                security=[],
                parameters=[{"name": "name", "in": "path", "required": True, "schema": {"enum": list(WEB_FILES)}}],
            )
        },
    }
    for item in paths.values():
        for op in item.values():
            public = op.get("security") == []
            if not secured or public:  # nothing here can answer 401
                op["responses"].pop("401", None)
                if not secured:
                    op.pop("security", None)
            elif "401" in op["responses"]:
                op["responses"]["401"]["headers"] = {
                    "WWW-Authenticate": {"required": True, "schema": {"type": "string", "pattern": "^Bearer"}}
                }
    document: dict[str, Any] = {
        "openapi": "3.1.0",
        "info": {"title": "powderbot daemon", "version": "2", "description": __doc__.strip().splitlines()[0]},
        "components": {"schemas": wire.component_schemas(limits, REF_TEMPLATE)},
        "paths": paths,
    }
    if secured:
        document["components"]["securitySchemes"] = {"bearer": {"type": "http", "scheme": "bearer"}}
        document["security"] = [{"bearer": []}]
    return document
