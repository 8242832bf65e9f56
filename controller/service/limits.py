"""Bounds on what a client can hold of the daemon: connections, and the time to send a request.

aiohttp times out idle keep-alive connections but not a request sent slowly, and accepts any
number of connections. `GuardedRunner` is an `AppRunner` whose connections are bounded: at most
`max_connections` at once (one more is closed at once), and a request head (request line and
headers) must arrive within `head_timeout_s` of the connection opening or of the previous
response. The body's bound (`BODY_TIMEOUT_S`) is applied where the API reads a body. All in wall
time: these protect the server, whose loop keeps real time (ADR 0014).
"""

from __future__ import annotations

import asyncio
from typing import Any

import structlog
from aiohttp import web
from aiohttp.web_protocol import RequestHandler

log = structlog.get_logger("powderbot.api")

MAX_CONNECTIONS = 256  # clients at once (the web view, watchers, integrations); far below the fd limit
HEAD_TIMEOUT_S = 10.0  # a request line and headers, from connect (or the previous response)
BODY_TIMEOUT_S = 30.0  # a request body, once its head has arrived
KEEPALIVE_S = 30.0  # an idle keep-alive connection


class _GuardedHandler(RequestHandler):
    """A connection that is closed when over the limit, or when its request head is late."""

    max_connections = MAX_CONNECTIONS
    head_timeout_s = HEAD_TIMEOUT_S

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        super().connection_made(transport)
        self._head_timer: asyncio.TimerHandle | None = None
        self._in_request = False
        assert self._manager is not None
        if len(self._manager.connections) > self.max_connections:
            log.warning("connection_refused", reason="too many connections", limit=self.max_connections)
            self.force_close()
            transport.close()
            return
        self._arm()

    def connection_lost(self, exc: BaseException | None) -> None:
        timer = getattr(self, "_head_timer", None)
        if timer is not None:
            timer.cancel()
        super().connection_lost(exc)

    def _arm(self) -> None:
        self._head_timer = asyncio.get_running_loop().call_later(self.head_timeout_s, self._head_late)

    def _head_late(self) -> None:
        if not self._in_request and self.transport is not None:
            log.info("connection_closed", reason="request head not sent in time", limit_s=self.head_timeout_s)
            self.force_close()
            self.transport.close()

    def head_received(self) -> None:
        """A request's head has arrived (the API's first middleware says so)."""
        self._in_request = True
        if self._head_timer is not None:
            self._head_timer.cancel()
            self._head_timer = None

    def request_done(self) -> None:
        """Its response is sent: the next request's head must come in time too."""
        self._in_request = False
        if self.transport is not None and not self.transport.is_closing():
            self._arm()


class _GuardedServer:
    """The runner's `web.Server`, making `_GuardedHandler` connections; the rest is the server's."""

    def __init__(self, server: web.Server, max_connections: int, head_timeout_s: float) -> None:
        self._server = server
        self._max_connections = max_connections
        self._head_timeout_s = head_timeout_s

    def __getattr__(self, name: str) -> Any:
        return getattr(self._server, name)

    def __call__(self) -> RequestHandler:
        handler = _GuardedHandler(self._server, loop=self._server._loop, **self._server._kwargs)
        handler.max_connections = self._max_connections
        handler.head_timeout_s = self._head_timeout_s
        return handler


class GuardedRunner(web.AppRunner):
    """`web.AppRunner` with bounded connections (see the module's docstring)."""

    def __init__(
        self,
        app: web.Application,
        *,
        max_connections: int = MAX_CONNECTIONS,
        head_timeout_s: float = HEAD_TIMEOUT_S,
        **kwargs: Any,
    ) -> None:
        kwargs.setdefault("keepalive_timeout", KEEPALIVE_S)
        super().__init__(app, **kwargs)
        self._max_connections = max_connections
        self._head_timeout_s = head_timeout_s

    async def _make_server(self) -> web.Server:
        server = await super()._make_server()
        return _GuardedServer(server, self._max_connections, self._head_timeout_s)  # type: ignore[return-value]


@web.middleware
async def connection_middleware(request: web.Request, handler: Any) -> web.StreamResponse:
    """Tell a guarded connection that its request head came, and when its response is done."""
    protocol = request.protocol
    guarded = protocol if isinstance(protocol, _GuardedHandler) else None
    if guarded is not None:
        guarded.head_received()
    try:
        response: web.StreamResponse = await handler(request)
        return response
    finally:
        if guarded is not None:
            guarded.request_done()
