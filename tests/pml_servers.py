"""Real HTTP servers on 127.0.0.1 for the PML tests: the store app under uvicorn, and a raw
misbehaving server. Both run in a background thread with their own event loop, so they keep
answering (or keep misbehaving) whatever the test's loop is doing, and both bind port 0.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
import threading
import time
from collections import Counter
from collections.abc import Awaitable, Callable
from pathlib import Path
from types import TracebackType
from typing import Any, Self

import uvicorn

from app.net import tcp_listener
from app.pml.parser import format_pml
from app.pml.store_server import create_store_app


class UvicornThread:
    """An ASGI app served by uvicorn in a daemon thread; `url` is `http://127.0.0.1:PORT`."""

    def __init__(self, app: Any) -> None:
        self.app = app
        self._sock = tcp_listener("127.0.0.1", 0)
        self.port: int = self._sock.getsockname()[1]
        self.url = f"http://127.0.0.1:{self.port}"
        config = uvicorn.Config(
            app,
            lifespan="off",
            log_level="warning",
            access_log=False,
            log_config=None,
            timeout_graceful_shutdown=1,
        )
        self._server = uvicorn.Server(config)
        self._thread = threading.Thread(
            target=self._server.run,
            kwargs={"sockets": [self._sock]},
            name=f"uvicorn-{self.port}",
            daemon=True,
        )

    def start(self) -> Self:
        self._thread.start()
        deadline = time.monotonic() + 10
        while not self._server.started:
            if not self._thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError("uvicorn test server did not start")
            time.sleep(0.01)
        return self

    def stop(self) -> None:
        """Shut down and close the listening socket: afterwards connections are refused."""
        self._server.should_exit = True
        self._thread.join(10)
        self._sock.close()

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


class StoreServer(UvicornThread):
    """The real store app (`create_store_app`) over `directory`, with helpers to write documents."""

    def __init__(self, directory: Path) -> None:
        self.directory = directory
        super().__init__(create_store_app(directory))

    @property
    def template(self) -> str:
        return self.url + "/{epc}.xml"

    def write(
        self, epc: str, data: bytes | None = None, *, dims: tuple[float, float, float] = (30, 20, 10)
    ) -> Path:
        path = self.directory / f"{epc}.xml"
        path.write_bytes(data if data is not None else format_pml(epc, *dims))
        return path

    def served(self, epc: str) -> int:
        return int(self.app.state.served[epc])

    def not_modified(self, epc: str) -> int:
        return int(self.app.state.not_modified[epc])


Handler = Callable[["RawRequest", asyncio.StreamWriter], Awaitable[None]]


class RawRequest:
    def __init__(self, method: str, path: str, headers: dict[str, str]) -> None:
        self.method = method
        self.path = path
        self.headers = headers

    @property
    def epc(self) -> str:
        return self.path.rsplit("/", 1)[-1].removesuffix(".xml")


def _response(status: int, body: bytes = b"", headers: dict[str, str] | None = None) -> bytes:
    reason = {
        200: "OK",
        302: "Found",
        304: "Not Modified",
        400: "Bad Request",
        403: "Forbidden",
        404: "Not Found",
        500: "Internal Server Error",
        503: "Service Unavailable",
    }.get(status, "Status")
    lines = [f"HTTP/1.1 {status} {reason}", f"Content-Length: {len(body)}", "Content-Type: application/xml"]
    lines += [f"{k}: {v}" for k, v in (headers or {}).items()]
    return ("\r\n".join(lines) + "\r\n\r\n").encode() + body


class RawServer:
    """An HTTP/1.1 server written on raw asyncio streams that misbehaves on purpose, chosen by path:

    /ok/<EPC>.xml            200 with a valid PML document (30 x 20 x 10 mm)
    /flaky/<n>/<EPC>.xml     500 for the first n requests of that path, then like /ok
    /status/<code>/<EPC>.xml always that status
    /stall/<EPC>.xml         reads the request, never answers
    /stall-body/<EPC>.xml    sends headers (Content-Length 500) and 10 bytes, then nothing
    /endless/<EPC>.xml       200, chunked, 1 kB chunks for as long as the client reads
    /huge/<EPC>.xml          200, Content-Length 10 MB, then streams it
    /drip/<EPC>.xml          200, Content-Length 50 kB, one byte every 50 ms
    /close/<EPC>.xml         closes the connection without answering
    /garbage/<EPC>.xml       answers bytes that are not HTTP
    /gzip/<EPC>.xml          200 with Content-Encoding: gzip
    /redirect/<EPC>.xml      302 to /ok/...
    /body/<name>/<EPC>.xml   200 with `bodies[name]` as the body
    /switch/<name>/<EPC>.xml the status in `switch[name]` (200 answers like /ok)
    /slow/<ms>/<EPC>.xml     like /ok after <ms> milliseconds

    `requests[path]` counts requests per path and `seen` keeps (path, headers) for inspection.
    Every connection is closed after one exchange, so counts are exact.
    """

    def __init__(self) -> None:
        self.requests: Counter[str] = Counter()
        self.seen: list[tuple[str, dict[str, str]]] = []
        self.bodies: dict[str, bytes] = {}
        self.switch: dict[str, int] = {}
        self._lock = threading.Lock()
        self._loop = asyncio.new_event_loop()
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, name="raw-http", daemon=True)
        self._server: asyncio.Server | None = None
        self._tasks: set[asyncio.Task[Any]] = set()
        self._stopping = asyncio.Event()  # binds to the server's loop on first use (Python >= 3.10)
        self.port = 0

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def template(self, mode: str) -> str:
        return f"{self.url}/{mode}/{{epc}}.xml"

    def count(self, mode: str, epc: str) -> int:
        with self._lock:
            return self.requests[f"/{mode}/{epc}.xml"]

    def total(self) -> int:
        with self._lock:
            return sum(self.requests.values())

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)

        async def start() -> None:
            self._server = await asyncio.start_server(self._handle, "127.0.0.1", 0)
            self.port = self._server.sockets[0].getsockname()[1]
            self._ready.set()

        self._loop.run_until_complete(start())
        self._loop.run_forever()
        self._loop.close()

    def start(self) -> Self:
        self._thread.start()
        if not self._ready.wait(10):
            raise RuntimeError("raw test server did not start")
        return self

    async def _stopped(self, seconds: float) -> bool:
        """Sleep up to `seconds`; True if the server is stopping (handlers then return, which, unlike
        cancelling them, does not trip Python 3.11's asyncio streams callback bug)."""
        try:
            await asyncio.wait_for(self._stopping.wait(), seconds)
        except TimeoutError:
            return False
        return True

    def stop(self) -> None:
        async def shutdown() -> None:
            assert self._server is not None
            self._server.close()
            self._stopping.set()
            await asyncio.wait_for(asyncio.gather(*self._tasks, return_exceptions=True), 5)
            self._loop.stop()

        asyncio.run_coroutine_threadsafe(shutdown(), self._loop)
        self._thread.join(10)

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        assert task is not None
        self._tasks.add(task)
        try:
            head = await reader.readuntil(b"\r\n\r\n")
            request_line, *header_lines = head.decode("latin-1").split("\r\n")
            method, path, _ = request_line.split(" ", 2)
            headers = {}
            for line in header_lines:
                if ":" in line:
                    key, value = line.split(":", 1)
                    headers[key.strip().lower()] = value.strip()
            with self._lock:
                self.requests[path] += 1
                self.seen.append((path, headers))
            await self._dispatch(RawRequest(method, path, headers), writer)
        except (ConnectionError, asyncio.IncompleteReadError):
            pass  # the client hung up: that is what the stall / endless / huge tests make it do
        finally:
            writer.close()
            with contextlib.suppress(ConnectionError, asyncio.CancelledError):
                await writer.wait_closed()
            self._tasks.discard(task)

    async def _dispatch(self, req: RawRequest, writer: asyncio.StreamWriter) -> None:
        parts = req.path.strip("/").split("/")
        mode = parts[0]
        ok_body = format_pml(req.epc, 30, 20, 10) if len(req.epc) == 24 else b""
        close = {"Connection": "close"}
        if mode == "ok":
            writer.write(_response(200, ok_body, close))
        elif mode == "flaky":
            with self._lock:
                n = self.requests[req.path]
            if n <= int(parts[1]):
                writer.write(_response(500, b"<error/>", close))
            else:
                writer.write(_response(200, ok_body, close))
        elif mode == "status":
            writer.write(_response(int(parts[1]), b'{"detail": "status"}', close))
        elif mode == "stall":
            await self._stopped(3600)
        elif mode == "stall-body":
            writer.write(b"HTTP/1.1 200 OK\r\nContent-Length: 500\r\n\r\n<PML><EPC>")
            await writer.drain()
            await self._stopped(3600)
        elif mode == "endless":
            writer.write(
                b"HTTP/1.1 200 OK\r\nTransfer-Encoding: chunked\r\nContent-Type: application/xml\r\n\r\n"
            )
            chunk = b"<PML>" + b"x" * 1019
            for _ in range(100_000):  # 100 MB at most, in case a client never stops reading
                writer.write(b"%x\r\n%s\r\n" % (len(chunk), chunk))
                await writer.drain()
                if self._stopping.is_set():
                    return
        elif mode == "huge":
            writer.write(b"HTTP/1.1 200 OK\r\nContent-Length: 10000000\r\n\r\n")
            for _ in range(10_000):
                writer.write(b"x" * 1000)
                await writer.drain()
                if self._stopping.is_set():
                    return
        elif mode == "drip":
            writer.write(b"HTTP/1.1 200 OK\r\nContent-Length: 50000\r\n\r\n")
            for _ in range(50_000):
                writer.write(b" ")
                await writer.drain()
                if await self._stopped(0.05):
                    return
        elif mode == "close":
            return
        elif mode == "garbage":
            writer.write(b"\x00\x01 this is not HTTP\r\n\r\n")
        elif mode == "gzip":
            import gzip

            writer.write(_response(200, gzip.compress(ok_body), {"Content-Encoding": "gzip", **close}))
        elif mode == "redirect":
            writer.write(_response(302, b"", {"Location": f"/ok/{req.epc}.xml", **close}))
        elif mode == "body":
            writer.write(_response(200, self.bodies[parts[1]], close))
        elif mode == "switch":
            status = self.switch[parts[1]]
            writer.write(_response(status, ok_body if status == 200 else b"", close))
        elif mode == "slow":
            if await self._stopped(int(parts[1]) / 1000):
                return
            writer.write(_response(200, ok_body, close))
        else:
            writer.write(_response(404, b"", close))
        await writer.drain()


def free_port() -> int:
    """A port that was free a moment ago and has nothing listening (for connection-refused tests)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
    return port
