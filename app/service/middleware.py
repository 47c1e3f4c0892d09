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
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send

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


class ServiceMiddleware:
    def __init__(
        self, app: ASGIApp, *, token: str | None, max_body_bytes: int, metrics: ServiceMetrics
    ) -> None:
        self.app = app
        self.token = token
        self.max_body_bytes = max_body_bytes
        self.metrics = metrics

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
            if isinstance(exc, ProblemError) and not response_started:
                await send_problem(
                    send, exc.status, problem_body(exc.status, exc.title, exc.detail, kind=exc.kind)
                )
                status_holder[0] = exc.status
            else:
                error_id = uuid.uuid4().hex[:12]
                log.error(
                    "unhandled error %s in %s %s",
                    error_id,
                    scope.get("method"),
                    scope.get("path"),
                    exc_info=exc,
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
                status_holder[0] = 500
        self._count(scope, status_holder[0], started)

    def _count(self, scope: Scope, status: int, started: float | None) -> None:
        route = scope.get("route")
        template = getattr(route, "path", None) or "unmatched"
        self.metrics.http_requests.labels(template, scope.get("method", "?"), str(status)).inc()
        if started is not None:
            self.metrics.http_seconds.labels(template).observe(time.perf_counter() - started)
