"""Bearer-token authentication: when `RFID_POSE_API_TOKEN` is set, every route but /healthz and the
dashboard page (`/`, `/static/*`: code, no data) needs it.

HTTP requests carry `Authorization: Bearer <token>`. Websockets may carry the same header; browsers
cannot set headers on a websocket, so `?token=<token>` is accepted there too (and only there).
Tokens are compared in constant time. The check runs in the service middleware, before routing, so
that unauthenticated clients cannot even learn which paths exist.
"""

from __future__ import annotations

import secrets
from collections.abc import Mapping
from typing import Any
from urllib.parse import parse_qs

OPEN_PATHS = frozenset({"/healthz", "/"})
# The dashboard's page and its scripts hold no data; every call they make carries the token.
OPEN_PREFIXES = ("/static/",)


def bearer_from_headers(headers: list[tuple[bytes, bytes]]) -> str | None:
    for name, value in headers:
        if name == b"authorization":
            scheme, _, credentials = value.decode("latin-1").partition(" ")
            if scheme.lower() == "bearer" and credentials.strip():
                return credentials.strip()
            return None
    return None


def token_from_query(query_string: bytes) -> str | None:
    values = parse_qs(query_string.decode("latin-1")).get("token")
    return values[0] if values else None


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
        given = token_from_query(scope.get("query_string", b""))
    return token_matches(given, expected)
