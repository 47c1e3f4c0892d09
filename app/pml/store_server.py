"""A small PML store: a directory of `<EPC>.xml` files served over HTTP (the demo's and tests' ONS stand-in).

`GET /<EPC>.xml` (either case of hex in the URL; files are named in upper case) answers the file with
a strong ETag (a hash of the content) and Last-Modified (the file's mtime), and 304 when the
client's If-None-Match matches or, without If-None-Match, when If-Modified-Since is not older than
the file (RFC 9110 §13.2.2 order). Anything else is a JSON problem body (RFC 9457). Only names of the
form 24-hex-digits + `.xml` are ever turned into a path, and the resolved file must sit directly in
the directory (a symlink pointing elsewhere is refused), so no request can read outside it.
Files are read on every request, so edits show up at once; production compose uses nginx instead.
"""

from __future__ import annotations

import hashlib
import re
from collections import Counter
from dataclasses import dataclass
from datetime import UTC, datetime
from email.utils import formatdate, parsedate_to_datetime
from pathlib import Path

import anyio.to_thread
from starlette.applications import Starlette
from starlette.exceptions import HTTPException
from starlette.requests import Request
from starlette.responses import JSONResponse, Response
from starlette.routing import Route

from app.pml.parser import PmlObject, parse_pml

__all__ = ["create_store_app", "http_date", "load_directory"]

_NAME_RE = re.compile(r"([0-9A-Fa-f]{24})\.xml")
_PROBLEM_TYPE = "application/problem+json"


@dataclass(frozen=True)
class _Document:
    data: bytes
    mtime: float


def _problem(status: int, title: str, detail: str) -> JSONResponse:
    body = {"type": "about:blank", "title": title, "status": status, "detail": detail}
    return JSONResponse(body, status_code=status, media_type=_PROBLEM_TYPE)


def _etag_matches(header: str, etag: str) -> bool:
    """If-None-Match uses the weak comparison (RFC 9110 §13.1.2): W/ prefixes do not matter."""
    if header.strip() == "*":
        return True
    wanted = etag.removeprefix("W/")
    return any(tag.strip().removeprefix("W/") == wanted for tag in header.split(","))


def _not_modified_since(header: str, mtime: float) -> bool:
    try:
        since = parsedate_to_datetime(header)
    except (TypeError, ValueError):
        return False  # an unparseable date is ignored, as RFC 9110 says
    if since.tzinfo is None:
        since = since.replace(tzinfo=UTC)
    # HTTP dates have whole seconds; compare the file's mtime at that precision.
    return int(mtime) <= since.timestamp()


def create_store_app(directory: Path, *, max_file_bytes: int = 16_000_000) -> Starlette:
    """The store as an ASGI app serving `directory` (which must exist).

    `app.state.served` counts 200 answers and `app.state.not_modified` 304 answers, per EPC, so
    tests can see how often a client really fetched. Files above `max_file_bytes` are a 500: the
    store is for small documents and must not be made to read huge files into memory.
    """
    root = Path(directory).resolve()
    if not root.is_dir():
        raise FileNotFoundError(f"PML directory {directory} does not exist or is not a directory")

    def load(epc: str) -> _Document | None:
        path = root / f"{epc}.xml"
        try:
            real = path.resolve(strict=True)
        except (FileNotFoundError, NotADirectoryError):
            return None
        if real.parent != root or not real.is_file():
            return None  # a symlink out of the directory, or a directory named like a document
        st = real.stat()
        if st.st_size > max_file_bytes:
            raise HTTPException(500, f"PML file for {epc} is {st.st_size} bytes, above the store's limit")
        return _Document(real.read_bytes(), st.st_mtime)

    async def document(request: Request) -> Response:
        name = request.path_params["name"]
        match = _NAME_RE.fullmatch(name)
        if match is None:
            return _problem(404, "Not Found", "not a PML document name; expected /<24 hex digits>.xml")
        epc = match.group(1).upper()
        doc = await anyio.to_thread.run_sync(load, epc)
        if doc is None:
            return _problem(404, "Unknown EPC", f"no PML document for EPC {epc}")
        etag = '"' + hashlib.sha256(doc.data).hexdigest()[:32] + '"'
        headers = {
            "ETag": etag,
            "Last-Modified": formatdate(doc.mtime, usegmt=True),
            "Cache-Control": "no-cache",
        }
        inm = request.headers.get("if-none-match")
        ims = request.headers.get("if-modified-since")
        if (inm is not None and _etag_matches(inm, etag)) or (
            inm is None and ims is not None and _not_modified_since(ims, doc.mtime)
        ):
            request.app.state.not_modified[epc] += 1
            return Response(status_code=304, headers=headers)
        request.app.state.served[epc] += 1
        return Response(doc.data, media_type="application/xml", headers=headers)

    async def healthz(request: Request) -> Response:
        count = await anyio.to_thread.run_sync(lambda: sum(1 for _ in root.glob("*.xml")))
        return JSONResponse({"status": "ok", "directory": str(root), "documents": count})

    async def http_error(request: Request, exc: Exception) -> Response:
        assert isinstance(exc, HTTPException)
        title = {404: "Not Found", 405: "Method Not Allowed"}.get(exc.status_code, "Error")
        response = _problem(exc.status_code, title, str(exc.detail))
        if exc.headers:
            response.headers.update(exc.headers)
        return response

    async def server_error(request: Request, exc: Exception) -> Response:
        return _problem(500, "Internal Server Error", f"the PML store failed: {type(exc).__name__}")

    app = Starlette(
        routes=[
            Route("/healthz", healthz, methods=["GET", "HEAD"]),
            Route("/{name}", document, methods=["GET", "HEAD"]),
        ],
        exception_handlers={HTTPException: http_error, Exception: server_error},
    )
    app.state.directory = root
    app.state.served = Counter()
    app.state.not_modified = Counter()
    return app


def load_directory(directory: Path, *, default_unit: str = "mm") -> dict[str, PmlObject]:
    """Every `<EPC>.xml` in `directory`, parsed and checked against its file name; raises PmlError.

    For the demo (which boxes exist) and the tests (boxes.json agrees with the files).
    """
    out: dict[str, PmlObject] = {}
    for path in sorted(Path(directory).glob("*.xml")):
        match = _NAME_RE.fullmatch(path.name)
        if match is None:
            continue
        epc = match.group(1).upper()
        out[epc] = parse_pml(path.read_bytes(), expected_epc=epc, default_unit=default_unit)
    return out


def http_date(when: datetime | float) -> str:
    """An HTTP-date (RFC 9110 IMF-fixdate) for a datetime or Unix time."""
    ts = when.timestamp() if isinstance(when, datetime) else when
    return formatdate(ts, usegmt=True)
