"""The daemon's HTTP client (standard library only): JSON calls and the server-sent event stream.

Errors become `DaemonUnavailable` carrying the daemon's own message. The CLI, tests and
benchmarks use this one client.
"""

from __future__ import annotations

import http.client
import json
import urllib.error
import urllib.request
from collections.abc import Iterator
from typing import Any

from powderbot.drivers.errors import PowderbotError

DEFAULT_URL = "http://127.0.0.1:8765"


class DaemonUnavailable(PowderbotError):
    """The daemon did not answer, or answered with an error the user has to act on."""



class Client:
    """A small JSON-over-HTTP client; errors become DaemonUnavailable with the daemon's own message."""

    def __init__(self, url: str, token: str | None, timeout_s: float = 10.0) -> None:
        self.url = url.rstrip("/")
        self.token = token
        self.timeout_s = timeout_s

    def _request(self, method: str, path: str, body: dict[str, Any] | None) -> urllib.request.Request:
        headers = {"Accept": "application/json"}
        data = None
        if body is not None:
            data = json.dumps(body).encode()
            headers["Content-Type"] = "application/json"
        if self.token:
            headers["Authorization"] = f"Bearer {self.token}"
        return urllib.request.Request(self.url + path, data=data, method=method, headers=headers)

    def call(self, method: str, path: str, body: dict[str, Any] | None = None) -> tuple[int, dict[str, Any]]:
        """(status, JSON body) for 2xx and 409; other errors raise with the daemon's message."""
        try:
            with urllib.request.urlopen(self._request(method, path, body), timeout=self.timeout_s) as resp:
                return resp.status, json.loads(resp.read() or b"{}")
        except urllib.error.HTTPError as exc:
            payload = error_payload(exc)
            if exc.code == 409:
                return exc.code, payload
            raise DaemonUnavailable(f"{method} {path}: {exc.code} {payload.get('error', exc.reason)}") from None
        except (urllib.error.URLError, OSError) as exc:
            reason = getattr(exc, "reason", exc)
            raise DaemonUnavailable(f"cannot reach the daemon at {self.url}: {reason}") from None

    def stream(self, path: str, last_event_id: int | None = None) -> Iterator[tuple[str, dict[str, Any]]]:
        """Server-sent events as (kind, data) pairs, until the daemon closes the stream.

        `last_event_id` resumes after that event (the daemon replays what was missed). The daemon
        ends an orderly stream with a `closing` event; one that ends without it broke off (a
        killed daemon's stream just stops) and raises DaemonUnavailable.
        """
        request = self._request("GET", path, None)
        if last_event_id is not None:
            request.add_header("Last-Event-ID", str(last_event_id))
        try:
            resp = urllib.request.urlopen(request, timeout=60.0)  # > the heartbeat
        except urllib.error.HTTPError as exc:
            raise DaemonUnavailable(f"GET {path}: {exc.code} {error_payload(exc).get('error', exc.reason)}") from None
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


def sse_events(resp: Any) -> Iterator[tuple[str, dict[str, Any]]]:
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


def error_payload(exc: urllib.error.HTTPError) -> dict[str, Any]:
    try:
        return json.loads(exc.read() or b"{}")
    except ValueError:
        return {}


