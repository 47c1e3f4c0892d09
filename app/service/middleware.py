"""One pure-ASGI middleware for what every request needs: auth, a body-size bound, metrics, and a
problem-JSON 500 for anything unexpected.

One layer instead of four because each Starlette middleware layer costs measurable req/s on the
`GET /pose/{epc}` hot path. It wraps the app *inside* Starlette's error middleware, so an unexpected
exception is logged exactly once here (with an id the client can quote) and never reaches uvicorn's
own traceback logging or the client as HTML.
"""

from __future__ import annotations

import logging
import time
import uuid
from collections.abc import Callable
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.epc import is_epc
from app.service.auth import scope_is_authorised
from app.service.metrics import ServiceMetrics
from app.service.problems import PROBLEM_MEDIA_TYPE, ProblemError, problem_body

log = logging.getLogger(__name__)


class BodyTooLarge(ProblemError):
    def __init__(self, limit: int) -> None:
        super().__init__(413, "Request body too large", f"the limit is {limit} bytes", kind="too-large")


async def send_problem(
    send: Send, status: int, body: dict[str, Any], headers: dict[str, str] | None = None
) -> None:
    import json

    payload = json.dumps(body).encode()
    raw_headers = [
        (b"content-type", PROBLEM_MEDIA_TYPE.encode()),
        (b"content-length", str(len(payload)).encode()),
    ]
    raw_headers += [(k.lower().encode(), v.encode()) for k, v in (headers or {}).items()]
    await send({"type": "http.response.start", "status": status, "headers": raw_headers})
    await send({"type": "http.response.body", "body": payload})


_POSE_PREFIX = "/pose/"
_POSE_ROUTE = "/pose/{epc}"


class ServiceMiddleware:
    """`lookup(epc) -> bytes | None` serves the hot path: a plain `GET /pose/<24 hex digits>` (either
    case) that is in the store is answered here with the stored JSON, skipping routing and parameter
    validation (measurably the largest cost per request). Anything else — URNs, `?fresh=true`,
    unknown EPCs, errors — goes to the documented FastAPI route, which gives the same answer."""

    def __init__(
        self,
        app: ASGIApp,
        *,
        token: str | None,
        max_body_bytes: int,
        metrics: ServiceMetrics,
        lookup: Callable[[str], bytes | None] | None = None,
    ) -> None:
        self.app = app
        self.token = token
        self.max_body_bytes = max_body_bytes
        self.metrics = metrics
        self.lookup = lookup
        self._children: dict[tuple[str, str, int], tuple[Any, Any]] = {}

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        kind = scope["type"]
        if kind == "websocket":
            if not scope_is_authorised(scope, self.token):
                # Closing before accept makes the server answer the handshake with HTTP 403.
                await send(
                    {"type": "websocket.close", "code": 1008, "reason": "missing or wrong bearer token"}
                )
                return
            await self.app(scope, receive, send)
            return
        if kind != "http":
            await self.app(scope, receive, send)
            return
        if not scope_is_authorised(scope, self.token):
            body = problem_body(
                401, "Unauthorized", "send Authorization: Bearer <token>", kind="unauthorized"
            )
            await send_problem(send, 401, body, {"WWW-Authenticate": 'Bearer realm="rfid-pose"'})
            self._count(scope, 401, None)
            return

        started = time.perf_counter()
        if self.lookup is not None and scope["method"] == "GET" and not scope["query_string"]:
            path: str = scope["path"]
            # Hex in either case is the same EPC (SPEC §8); URNs and anything else take the route.
            epc = path[6:].upper()
            if path.startswith(_POSE_PREFIX) and is_epc(epc):
                cached = self.lookup(epc)
                if cached is not None:
                    await send(
                        {
                            "type": "http.response.start",
                            "status": 200,
                            "headers": [
                                (b"content-type", b"application/json"),
                                (b"content-length", str(len(cached)).encode()),
                            ],
                        }
                    )
                    await send({"type": "http.response.body", "body": cached})
                    self._observe(_POSE_ROUTE, "GET", 200, started)
                    return
        if scope["method"] in ("GET", "HEAD", "OPTIONS", "DELETE"):
            await self._call_plain(scope, receive, send, started)
            return
        status_holder = [500]
        response_started = False
        limit = self.max_body_bytes
        received = 0

        for name, value in scope.get("headers", []):
            if name == b"content-length":
                try:
                    too_big = int(value) > limit
                except ValueError:
                    too_big = False
                if too_big:
                    err = BodyTooLarge(limit)
                    await send_problem(send, 413, problem_body(413, err.title, err.detail, kind=err.kind))
                    self._count(scope, 413, started)
                    return
                break

        async def limited_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    raise BodyTooLarge(limit)  # a chunked upload without Content-Length
            return message

        async def tracking_send(message: Message) -> None:
            nonlocal response_started
            if message["type"] == "http.response.start":
                response_started = True
                status_holder[0] = message["status"]
            await send(message)

        try:
            await self.app(scope, limited_receive, tracking_send)
        except Exception as exc:
            status_holder[0] = await self._failed(scope, send, exc, response_started)
        self._count(scope, status_holder[0], started)

    async def _call_plain(self, scope: Scope, receive: Receive, send: Send, started: float) -> None:
        """Requests without a body to bound: only the status is tracked (one closure fewer)."""
        status = 500
        response_started = False

        async def tracking_send(message: Message) -> None:
            nonlocal status, response_started
            if message["type"] == "http.response.start":
                response_started = True
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, tracking_send)
        except Exception as exc:
            status = await self._failed(scope, send, exc, response_started)
        self._count(scope, status, started)

    async def _failed(self, scope: Scope, send: Send, exc: Exception, response_started: bool) -> int:
        if isinstance(exc, ProblemError) and not response_started:
            await send_problem(
                send, exc.status, problem_body(exc.status, exc.title, exc.detail, kind=exc.kind)
            )
            return exc.status
        error_id = uuid.uuid4().hex[:12]
        log.error(
            "unhandled error %s in %s %s", error_id, scope.get("method"), scope.get("path"), exc_info=exc
        )
        if not response_started:
            body = problem_body(
                500,
                "Internal server error",
                f"unexpected error; quote id {error_id} when reporting it",
                kind="internal",
                error_id=error_id,
            )
            await send_problem(send, 500, body)
        return 500

    def _count(self, scope: Scope, status: int, started: float | None) -> None:
        route = scope.get("route")
        template = getattr(route, "path", None) or "unmatched"
        self._observe(template, scope.get("method", "?"), status, started)

    def _observe(self, template: str, method: str, status: int, started: float | None) -> None:
        # prometheus_client's labels() validates and locks on every call; keep the children instead.
        key = (template, method, status)
        children = self._children.get(key)
        if children is None:
            children = (
                self.metrics.http_requests.labels(template, method, str(status)),
                self.metrics.http_seconds.labels(template),
            )
            if len(self._children) < 1000:  # bounded: templates x methods x statuses
                self._children[key] = children
        children[0].inc()
        if started is not None:
            children[1].observe(time.perf_counter() - started)
