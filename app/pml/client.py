"""The PML client: EPC -> URL (prefix + EPC + suffix, the thesis' HTTP stand-in for ONS) -> PmlObject.

Behaviour a caller can rely on:

- **URL**: the template's `{epc}` is replaced by the normalised EPC (24 upper-case hex digits), so no
  unvalidated text ever reaches a URL. `http://`, `https://` and `file://` templates work.
- **Timeouts**: httpx's connect and read timeouts apply per socket operation, so a server that drips
  one byte at a time would never trip them; each attempt therefore also has a deadline
  (`deadline_s`, default connect + read timeout) covering the whole exchange.
- **Retries**: only where a second try can help and is safe for a GET: connection failures (refused,
  reset, dropped before the answer) and 5xx answers, `retries` times with exponential backoff.
  4xx answers, read timeouts and bad documents are not retried.
- **Size**: Content-Length above `max_bytes` is refused before reading; otherwise the body is counted
  while streaming and the connection dropped as soon as it passes the limit. `Accept-Encoding:
  identity` is sent and compressed answers are refused, so the limit is on what gets parsed.
- **One fetch per EPC**: concurrent `get()`s for one EPC share one in-flight request; cancelling one
  waiter does not cancel the others' fetch.
- **Cache**: LRU, at most `max_entries`; a copy younger than `ttl_s` is served without asking the
  store; an older one is revalidated with If-None-Match / If-Modified-Since (304 keeps it). When
  the store is down (unreachable, timeout, 5xx) the last good copy is served with `stale=True`, and
  for `stale_retry_s` after such a failure the store is not asked again, so a dead store costs one
  timeout, not one per lookup. A 404 or a now-broken document drops the copy: the store's current
  answer wins over an old one.
"""

from __future__ import annotations

import asyncio
import functools
import logging
import os
import stat
import time
from collections import Counter, OrderedDict
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Self
from urllib.parse import unquote, urlsplit
from urllib.request import url2pathname

import httpx

from app.epc import normalize_epc
from app.pml.errors import KINDS, PmlError
from app.pml.parser import PmlObject, parse_pml
from app.units import MM_PER_UNIT

__all__ = ["PmlClient", "PmlResult"]

log = logging.getLogger(__name__)

_PLACEHOLDER = "{epc}"
_PROBE_EPC = "0" * 24


@dataclass(frozen=True)
class PmlResult:
    """A PML lookup's answer. `stale` means the store could not be asked and this is the last good copy;
    `fetched_at` (Unix time) is when the store last served or confirmed it."""

    object: PmlObject
    stale: bool
    fetched_at: float
    source_url: str


@dataclass
class _Entry:
    obj: PmlObject
    url: str
    etag: str | None
    last_modified: str | None
    fetched_at: float  # wall clock, for PmlResult
    checked_at: float  # monotonic: when the store last served or confirmed this copy
    retry_after: float = 0.0  # monotonic: while the store is down, serve stale until then

    def result(self, *, stale: bool) -> PmlResult:
        return PmlResult(self.obj, stale=stale, fetched_at=self.fetched_at, source_url=self.url)


@dataclass(frozen=True)
class _Body:
    data: bytes
    etag: str | None
    last_modified: str | None


@dataclass(frozen=True)
class _NotModified:
    etag: str | None
    last_modified: str | None


class _Retryable(Exception):
    """Internal: this attempt failed in a way another attempt may fix."""

    def __init__(self, error: PmlError) -> None:
        super().__init__(error.message)
        self.error = error


def _store_down(err: PmlError) -> bool:
    """Failures that say nothing about the document, only that the store could not answer."""
    if err.kind in ("unreachable", "timeout"):
        return True
    return err.kind == "bad_status" and err.status is not None and err.status >= 500


class PmlClient:
    """Looks up PML documents by EPC over HTTP or from files; see the module docstring for the rules.

    `transport` is handed to `httpx.AsyncClient` (for tests or a custom proxy setup); environment
    proxy variables are ignored unless `trust_env=True`, because the store is usually on loopback.
    """

    def __init__(
        self,
        url_template: str,
        *,
        connect_timeout_s: float = 2.0,
        read_timeout_s: float = 5.0,
        retries: int = 2,
        backoff_s: float = 0.2,
        max_bytes: int = 64_000,
        ttl_s: float = 60.0,
        default_unit: str = "mm",
        transport: httpx.AsyncBaseTransport | None = None,
        deadline_s: float | None = None,
        stale_retry_s: float | None = None,
        max_entries: int = 1024,
        max_connections: int = 8,
        trust_env: bool = False,
    ) -> None:
        if _PLACEHOLDER not in url_template:
            raise ValueError(f"PML URL template must contain {_PLACEHOLDER}, got {url_template!r}")
        if default_unit not in MM_PER_UNIT:
            raise ValueError(f"unknown default unit {default_unit!r} (use one of {', '.join(MM_PER_UNIT)})")
        for name, value in (("connect_timeout_s", connect_timeout_s), ("read_timeout_s", read_timeout_s)):
            if not value > 0:
                raise ValueError(f"{name} must be positive, got {value}")
        if min(retries, backoff_s, ttl_s) < 0 or min(max_bytes, max_entries, max_connections) <= 0:
            raise ValueError(
                "retries, backoff_s, ttl_s must be >= 0; max_bytes, max_entries, max_connections > 0"
            )
        probe = urlsplit(url_template.replace(_PLACEHOLDER, _PROBE_EPC))
        self._scheme = probe.scheme.lower()
        if self._scheme in ("http", "https"):
            if not probe.hostname:
                raise ValueError(f"PML URL template has no host: {url_template!r}")
            self._origin = f"{self._scheme}://{probe.netloc}"
        elif self._scheme == "file":
            if probe.netloc not in ("", "localhost"):
                raise ValueError(f"file:// PML URL template must be local, got host {probe.netloc!r}")
            self._origin = "file://"
        else:
            raise ValueError(f"PML URL template must be http://, https:// or file://, got {url_template!r}")

        self.url_template = url_template
        self._retries = retries
        self._backoff_s = backoff_s
        self._max_bytes = max_bytes
        self._ttl_s = ttl_s
        self._default_unit = default_unit
        self._deadline_s = deadline_s if deadline_s is not None else connect_timeout_s + read_timeout_s
        self._stale_retry_s = stale_retry_s if stale_retry_s is not None else min(ttl_s, 5.0)
        self._connect_timeout_s = connect_timeout_s
        self._read_timeout_s = read_timeout_s
        self._max_entries = max_entries
        self._http = httpx.AsyncClient(
            transport=transport,
            timeout=httpx.Timeout(
                connect=connect_timeout_s, read=read_timeout_s, write=read_timeout_s, pool=connect_timeout_s
            ),
            limits=httpx.Limits(max_connections=max_connections, max_keepalive_connections=max_connections),
            follow_redirects=False,  # the ONS stand-in names the file directly; a redirect is a store error
            trust_env=trust_env,
            headers={"Accept": "application/xml, text/xml;q=0.9, */*;q=0.1", "Accept-Encoding": "identity"},
        )
        self._slots = asyncio.Semaphore(max_connections)
        self._cache: OrderedDict[str, _Entry] = OrderedDict()
        self._inflight: dict[str, asyncio.Task[PmlResult]] = {}
        self._counts: Counter[str] = Counter()
        self._errors: Counter[str] = Counter()
        self._closed = False
        self.last_check_error: str | None = None

    # ----------------------------------------------------------------------------------------- API

    def url_for(self, epc: str) -> str:
        """The URL for `epc` (normalised first: raises InvalidEpc for anything that is not an EPC)."""
        return self.url_template.replace(_PLACEHOLDER, normalize_epc(epc))

    async def get(self, epc: str) -> PmlResult:
        """The PML object for `epc`, from the cache or the store.

        Raises PmlError; InvalidEpc (a ValueError) for a non-EPC, before anything is sent.
        """
        if self._closed:
            raise RuntimeError("PmlClient is closed")
        epc = normalize_epc(epc)
        now = time.monotonic()
        entry = self._cache.get(epc)
        if entry is not None:
            if now - entry.checked_at < self._ttl_s:
                self._cache.move_to_end(epc)
                self._counts["hits"] += 1
                return entry.result(stale=False)
            if now < entry.retry_after:
                self._counts["stale_served"] += 1
                return entry.result(stale=True)
        task = self._inflight.get(epc)
        if task is None:
            self._counts["misses" if entry is None else "expired"] += 1
            task = asyncio.get_running_loop().create_task(self._refresh(epc), name=f"pml-fetch-{epc}")
            self._inflight[epc] = task
            task.add_done_callback(functools.partial(self._fetch_done, epc))
        else:
            self._counts["coalesced"] += 1
        # shield: one waiter giving up must not cancel the fetch the others are waiting for.
        result = await asyncio.shield(task)
        if result.stale:
            self._counts["stale_served"] += 1
        return result

    def peek(self, epc: str) -> PmlResult | None:
        """The cached copy for `epc` without asking the store (stale if past its TTL), or None."""
        entry = self._cache.get(normalize_epc(epc))
        if entry is None:
            return None
        return entry.result(stale=time.monotonic() - entry.checked_at >= self._ttl_s)

    def invalidate(self, epc: str | None = None) -> None:
        """Forget the cached copy of `epc`, or of everything."""
        if epc is None:
            self._cache.clear()
        else:
            self._cache.pop(normalize_epc(epc), None)

    async def check(self) -> bool:
        """Whether the store answers at all (any HTTP status counts), for /readyz; one short request.

        For file:// templates: whether the template's directory exists. The reason for a False is
        kept in `last_check_error`.
        """
        if self._scheme == "file":
            directory = self._file_path(self.url_template.replace(_PLACEHOLDER, _PROBE_EPC)).parent
            ok = await asyncio.to_thread(directory.is_dir)
            self.last_check_error = None if ok else f"PML directory {directory} does not exist"
            return ok
        try:
            await self._http.head(
                self._origin + "/",
                timeout=httpx.Timeout(self._connect_timeout_s, read=min(self._read_timeout_s, 2.0)),
            )
        except httpx.HTTPError as exc:
            self.last_check_error = f"PML store {self._origin} does not answer: {type(exc).__name__}: {exc}"
            log.debug("%s", self.last_check_error)
            return False
        self.last_check_error = None
        return True

    def stats(self) -> dict[str, int]:
        """Counters since start: hits (fresh cache), misses (not cached), expired (cached, asked the
        store again), revalidations (store said 304 / file unchanged), refreshes (expired copy
        replaced), stale_served, coalesced (waited on another caller's fetch), requests (HTTP
        attempts), retries, evictions, entries (cached now), errors and errors_<kind> per kind."""
        out = {
            key: self._counts[key]
            for key in (
                "hits", "misses", "expired", "revalidations", "refreshes", "stale_served",
                "coalesced", "requests", "retries", "evictions",
            )
        }  # fmt: skip
        out["entries"] = len(self._cache)
        out["errors"] = sum(self._errors.values())
        for kind in KINDS:
            out[f"errors_{kind}"] = self._errors[kind]
        return out

    async def aclose(self) -> None:
        """Cancel in-flight fetches and close the connection pool; idempotent."""
        if self._closed:
            return
        self._closed = True
        tasks = list(self._inflight.values())
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        await self._http.aclose()

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        await self.aclose()

    # ------------------------------------------------------------------------------------ fetching

    def _fetch_done(self, epc: str, task: asyncio.Task[PmlResult]) -> None:
        if self._inflight.get(epc) is task:
            del self._inflight[epc]
        if not task.cancelled():
            # Mark the exception as retrieved: if every waiter was cancelled nobody else will, and
            # asyncio would log "Task exception was never retrieved" for an error already counted.
            task.exception()

    async def _refresh(self, epc: str) -> PmlResult:
        url = self.url_template.replace(_PLACEHOLDER, epc)
        entry = self._cache.get(epc)
        conditional = entry if entry is not None and entry.url == url else None
        try:
            if self._scheme == "file":
                outcome = await self._fetch_file(url, conditional)
            else:
                outcome = await self._fetch_http(url, epc, conditional)
            if isinstance(outcome, _NotModified):
                assert conditional is not None  # only a conditional request can come back unchanged
                conditional.checked_at = time.monotonic()
                conditional.fetched_at = time.time()
                conditional.retry_after = 0.0
                conditional.etag = outcome.etag or conditional.etag
                conditional.last_modified = outcome.last_modified or conditional.last_modified
                self._counts["revalidations"] += 1
                self._cache.move_to_end(epc)
                return conditional.result(stale=False)
            obj = parse_pml(
                outcome.data, expected_epc=epc, default_unit=self._default_unit, max_bytes=self._max_bytes
            )
        except PmlError as err:
            err.epc = err.epc or epc
            err.url = err.url or url
            self._errors[err.kind] += 1
            if entry is not None and _store_down(err):
                entry.retry_after = time.monotonic() + self._stale_retry_s
                log.warning("PML store down for %s, serving the copy from %s: %s", epc, _ago(entry), err)
                return entry.result(stale=True)
            self._cache.pop(epc, None)
            raise
        if entry is not None:
            self._counts["refreshes"] += 1
        new = _Entry(obj, url, outcome.etag, outcome.last_modified, time.time(), time.monotonic())
        self._cache[epc] = new
        self._cache.move_to_end(epc)
        while len(self._cache) > self._max_entries:
            self._cache.popitem(last=False)
            self._counts["evictions"] += 1
        return new.result(stale=False)

    async def _fetch_http(self, url: str, epc: str, entry: _Entry | None) -> _Body | _NotModified:
        headers: dict[str, str] = {}
        if entry is not None and entry.etag:
            headers["If-None-Match"] = entry.etag
        if entry is not None and entry.last_modified:
            headers["If-Modified-Since"] = entry.last_modified
        last: PmlError | None = None
        cause: BaseException | None = None
        for attempt in range(self._retries + 1):
            if attempt:
                self._counts["retries"] += 1
                await asyncio.sleep(self._backoff_s * 2 ** (attempt - 1))
            try:
                async with self._slots:
                    async with asyncio.timeout(self._deadline_s):
                        return await self._attempt(url, epc, headers, conditional=entry is not None)
            except _Retryable as exc:
                last, cause = exc.error, exc.__cause__
                log.info(
                    "PML fetch %s failed (attempt %d of %d): %s", url, attempt + 1, self._retries + 1, last
                )
            except TimeoutError as exc:
                raise PmlError(
                    "timeout", f"PML store did not deliver {url} within {self._deadline_s:g} s", status=None
                ) from exc
        assert last is not None
        if self._retries:
            last = PmlError(
                last.kind, f"{last.message} (after {self._retries + 1} attempts)", status=last.status
            )
        raise last from cause

    async def _attempt(
        self, url: str, epc: str, headers: dict[str, str], *, conditional: bool
    ) -> _Body | _NotModified:
        self._counts["requests"] += 1
        limit = self._max_bytes
        try:
            async with self._http.stream("GET", url, headers=headers) as resp:
                status = resp.status_code
                etag = resp.headers.get("etag")
                last_modified = resp.headers.get("last-modified")
                if status == 304 and conditional:
                    return _NotModified(etag, last_modified)
                if status in (404, 410):
                    detail = f"the PML store has no document for EPC {epc} (HTTP {status})"
                    raise PmlError("unknown_epc", detail, status=status)
                if status != 200:
                    detail = f"PML store answered HTTP {status} {resp.reason_phrase}".rstrip()
                    err = PmlError("bad_status", detail, status=status)
                    raise _Retryable(err) if status >= 500 else err
                encoding = resp.headers.get("content-encoding", "identity").strip().lower()
                if encoding not in ("", "identity"):
                    detail = f"PML store sent Content-Encoding {encoding!r} although asked for identity"
                    raise PmlError("bad_status", detail, status=status)
                declared = resp.headers.get("content-length", "")
                if declared.isdigit() and int(declared) > limit:
                    detail = f"PML is {declared} bytes (Content-Length), more than the limit of {limit}"
                    raise PmlError("too_large", detail, status=status)
                body = bytearray()
                # Encodings other than identity were refused above, so this is the raw body.
                async for chunk in resp.aiter_bytes():
                    body += chunk
                    if len(body) > limit:
                        detail = f"PML is more than the limit of {limit} bytes (stopped reading)"
                        raise PmlError("too_large", detail, status=status)
                return _Body(bytes(body), etag, last_modified)
        except (httpx.ConnectError, httpx.ConnectTimeout) as exc:
            detail = f"cannot connect to the PML store {self._origin}: {_reason(exc)}"
            raise _Retryable(PmlError("unreachable", detail)) from exc
        except (httpx.RemoteProtocolError, httpx.ReadError, httpx.WriteError) as exc:
            # The connection broke before a complete answer; a GET is safe to repeat.
            detail = f"PML store {self._origin} dropped the connection: {_reason(exc)}"
            raise _Retryable(PmlError("unreachable", detail)) from exc
        except httpx.TimeoutException as exc:
            detail = f"PML store sent nothing for {self._read_timeout_s:g} s while answering {url}"
            raise PmlError("timeout", detail) from exc
        except httpx.HTTPError as exc:
            raise PmlError("unreachable", f"PML request {url} failed: {_reason(exc)}") from exc

    @staticmethod
    def _file_path(url: str) -> Path:
        return Path(url2pathname(unquote(urlsplit(url).path)))

    async def _fetch_file(self, url: str, entry: _Entry | None) -> _Body | _NotModified:
        path = self._file_path(url)
        self._counts["requests"] += 1
        try:
            async with asyncio.timeout(self._deadline_s):
                return await asyncio.to_thread(self._read_file, path, entry.etag if entry else None)
        except TimeoutError as exc:
            raise PmlError("timeout", f"reading {path} took more than {self._deadline_s:g} s") from exc

    def _read_file(self, path: Path, etag: str | None) -> _Body | _NotModified:
        """Runs in a worker thread. The 'ETag' of a file is its inode, size and mtime."""
        try:
            st = os.stat(path)
            if not stat.S_ISREG(st.st_mode):
                # Opening a FIFO or device could block the worker forever.
                raise PmlError("unreachable", f"{path} is not a regular file")
            tag = f"file:{st.st_ino}:{st.st_size}:{st.st_mtime_ns}"
            if etag == tag:
                return _NotModified(tag, None)
            if st.st_size > self._max_bytes:
                detail = f"PML file {path} is {st.st_size} bytes, more than the limit of {self._max_bytes}"
                raise PmlError("too_large", detail)
            with open(path, "rb") as fh:
                data = fh.read(self._max_bytes + 1)
        except (FileNotFoundError, NotADirectoryError) as exc:
            raise PmlError("unknown_epc", f"no PML file {path}") from exc
        except OSError as exc:
            raise PmlError("unreachable", f"cannot read PML file {path}: {exc.strerror or exc}") from exc
        if len(data) > self._max_bytes:  # it grew between stat and read
            raise PmlError("too_large", f"PML file {path} is more than the limit of {self._max_bytes} bytes")
        return _Body(data, tag, None)


def _reason(exc: BaseException) -> str:
    text = str(exc)
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _ago(entry: _Entry) -> str:
    return f"{time.time() - entry.fetched_at:.0f} s ago"
