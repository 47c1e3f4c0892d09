"""Bearer-token authentication: when `RFID_POSE_API_TOKEN` is set, every route but /healthz and the
dashboard page and the API docs' assets (`/`, `/static/*`, `/docs-static/*`: code, no data) needs it.

HTTP requests carry `Authorization: Bearer <token>`. Websockets may carry the same header; browsers
cannot set headers on a websocket, so the token may come as a subprotocol instead (the
`Sec-WebSocket-Protocol` header, never the URL, which servers and proxies log):
`base64url.bearer.<the token, base64url without padding>` (any token; the dashboard's form) or
`bearer.<token>` (tokens made of header-safe characters). The route answers with the subprotocol
`rfid-pose` when the client offered it, so the token is not even echoed back. Tokens are compared
in constant time. The check runs in the service middleware, before routing, so that
unauthenticated clients cannot even learn which paths exist.
"""

from __future__ import annotations

import base64
import binascii
import secrets
from collections.abc import Mapping
from typing import Any

APP_SUBPROTOCOL = "rfid-pose"
_B64_PREFIX = "base64url.bearer."
_RAW_PREFIX = "bearer."

OPEN_PATHS = frozenset({"/healthz", "/"})
# The dashboard's page and its scripts, and the API docs' scripts, hold no data; every call they
# make carries the token.
OPEN_PREFIXES = ("/static/", "/docs-static/")


def bearer_from_headers(headers: list[tuple[bytes, bytes]]) -> str | None:
    for name, value in headers:
        if name == b"authorization":
            scheme, _, credentials = value.decode("latin-1").partition(" ")
            if scheme.lower() == "bearer" and credentials.strip():
                return credentials.strip()
            return None
    return None


def offered_subprotocols(headers: list[tuple[bytes, bytes]]) -> list[str]:
    out: list[str] = []
    for name, value in headers:
        if name == b"sec-websocket-protocol":
            out += [p.strip() for p in value.decode("latin-1").split(",") if p.strip()]
    return out


def token_from_subprotocols(offered: list[str]) -> str | None:
    for proto in offered:
        if proto.startswith(_B64_PREFIX):
            encoded = proto[len(_B64_PREFIX) :]
            try:
                return base64.urlsafe_b64decode(encoded + "=" * (-len(encoded) % 4)).decode()
            except (binascii.Error, UnicodeDecodeError, ValueError):
                return None
        if proto.startswith(_RAW_PREFIX):
            return proto[len(_RAW_PREFIX) :]
    return None


def chosen_subprotocol(offered: list[str]) -> str | None:
    """The subprotocol to accept with: ours when offered; else the bearer one (a browser fails a
    handshake whose offered subprotocols get no answer); None when none was offered."""
    if APP_SUBPROTOCOL in offered:
        return APP_SUBPROTOCOL
    return next((p for p in offered if p.startswith((_B64_PREFIX, _RAW_PREFIX))), None)


def token_matches(given: str | None, expected: str) -> bool:
    if given is None:
        return False
    return secrets.compare_digest(given.encode(), expected.encode())


def scope_is_authorised(scope: Mapping[str, Any], expected: str | None) -> bool:
    """True when `scope` may proceed: no token configured, an open path, or the right token."""
    path = scope.get("path", "")
    if expected is None or path in OPEN_PATHS or path.startswith(OPEN_PREFIXES):
        return True
    given = bearer_from_headers(scope.get("headers", []))
    if given is None and scope["type"] == "websocket":
        given = token_from_subprotocols(offered_subprotocols(scope.get("headers", [])))
    return token_matches(given, expected)
