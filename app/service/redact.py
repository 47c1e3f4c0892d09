"""Secrets never reach a log line: a logging filter for uvicorn's access and error loggers.

The service never takes a token in a URL, but a client may still send `?token=...` (an old
dashboard, a hand-written script): uvicorn would write that URL into its access log and its
websocket lines (`"WebSocket /ws/poses?token=..." 403`). The filter rewrites such records with the
value replaced, and drops any `Authorization`/`Sec-WebSocket-Protocol` bearer value that shows up.
"""

from __future__ import annotations

import logging
import re

_PATTERNS = (
    re.compile(r"(?i)((?:access_)?token=)[^&\s\"']+"),
    re.compile(r"(?i)(bearer[ .])[^\s,\"']+"),
)
UVICORN_LOGGERS = ("uvicorn.access", "uvicorn.error")


def redact(text: str) -> str:
    for pattern in _PATTERNS:
        text = pattern.sub(r"\1***", text)
    return text


class RedactSecrets(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        cleaned = redact(message)
        if cleaned != message:
            record.msg, record.args = cleaned, None
        return True


def install(loggers: tuple[str, ...] = UVICORN_LOGGERS) -> None:
    """Add the filter to each logger once (idempotent: serve and demo may both call it)."""
    for name in loggers:
        logger = logging.getLogger(name)
        if not any(isinstance(f, RedactSecrets) for f in logger.filters):
            logger.addFilter(RedactSecrets())
