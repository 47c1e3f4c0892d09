"""The one exception type of the PML layer, with a `kind` the API and the dashboard can switch on.

A caller never needs to catch httpx, expat or defusedxml exceptions: the client and the parser turn
every failure into a PmlError whose message is one line, safe to show to a user (no tracebacks, no
file contents, no control characters), and whose `kind` is one of `KINDS`.
"""

from __future__ import annotations

from typing import Final, Literal, get_args

PmlErrorKind = Literal[
    "unknown_epc",  # the store has no PML for this EPC (HTTP 404/410, missing file)
    "unreachable",  # could not connect, connection reset, file not readable
    "timeout",  # connected but the answer did not come in time
    "malformed",  # not well-formed XML, or not a PML document
    "unsafe",  # DTD entities, external references (XXE, billion laughs)
    "epc_mismatch",  # the document describes another EPC
    "bad_dimensions",  # LENGTH/WIDTH/HEIGHT missing, not numbers, zero or negative, unknown unit
    "too_large",  # more bytes than the configured limit
    "bad_status",  # an HTTP status that is neither success nor "not found" (5xx after retries, 403, ...)
]

KINDS: Final[tuple[str, ...]] = get_args(PmlErrorKind)

# Short human titles (problem-details `title`) and the HTTP status a gateway would answer with.
TITLES: Final[dict[str, str]] = {
    "unknown_epc": "No PML for this EPC",
    "unreachable": "PML store unreachable",
    "timeout": "PML store timed out",
    "malformed": "Malformed PML",
    "unsafe": "Unsafe PML refused",
    "epc_mismatch": "PML describes another EPC",
    "bad_dimensions": "Bad dimensions in PML",
    "too_large": "PML too large",
    "bad_status": "PML store error",
}
HTTP_STATUS: Final[dict[str, int]] = {
    "unknown_epc": 404,
    "unreachable": 503,
    "timeout": 504,
    "malformed": 502,
    "unsafe": 502,
    "epc_mismatch": 502,
    "bad_dimensions": 502,
    "too_large": 502,
    "bad_status": 502,
}

_MAX_MESSAGE = 300


def one_line(text: object, limit: int = _MAX_MESSAGE) -> str:
    """`text` squeezed onto one printable line of at most `limit` characters."""
    s = " ".join(str(text).split())
    s = "".join(c if c.isprintable() else "?" for c in s)
    return s if len(s) <= limit else s[: limit - 1] + "…"


class PmlError(Exception):
    """A PML lookup or parse failed; `kind` says how (see `KINDS`), the message says what, in one line.

    `epc` and `url` are filled in where known so that logs and problem bodies can name them;
    `status` is the HTTP status the store answered with, when it answered at all.
    """

    kind: PmlErrorKind

    def __init__(
        self,
        kind: PmlErrorKind,
        message: str,
        *,
        epc: str | None = None,
        url: str | None = None,
        status: int | None = None,
    ) -> None:
        if kind not in KINDS:
            raise ValueError(f"unknown PmlError kind {kind!r}")
        self.kind = kind
        self.message = one_line(message)
        self.epc = epc
        self.url = url
        self.status = status
        super().__init__(self.message)

    @property
    def title(self) -> str:
        return TITLES[self.kind]

    @property
    def http_status(self) -> int:
        """The status a service answering on the store's behalf should use (404, 502, 503, 504)."""
        return HTTP_STATUS[self.kind]

    def __repr__(self) -> str:
        return f"PmlError({self.kind!r}, {self.message!r})"
