"""Helpers for the service tests: one small double (the reader poller, for rounds and outages a test
controls exactly) and builders that wire the real parts (PML client over the real store app,
synthetic camera over a World, the real presence tracker and pose core).

The real reader (simulator on a pty, driver, poller) is used by the orchestrator's integration tests
and the end-to-end test; the double is for tests that need a round or an outage at a precise moment.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import AsyncIterator, Iterable
from pathlib import Path
from typing import Any

import httpx

from app.net import tcp_listener
from app.pml.client import PmlClient
from app.pml.store_server import create_store_app
from app.presence import PresenceTracker
from app.service.app import Parts, create_app
from app.settings import Settings
from app.sim.world import World, WorldBox, catalogue_from_boxes_json
from drivers.readers.base import ReaderStatus, TagRead

REPO = Path(__file__).resolve().parent.parent
PML_STORE = REPO / "pml_store"
THESIS_EPC = "354A57182C246FFFFFFFFFFF"
CARTON_EPC = "3034257BF7194E4000003039"


class FakePoller:
    """Stands in for drivers.readers.poller.ReaderPoller: the test decides every round and outage."""

    def __init__(self) -> None:
        self._queue: asyncio.Queue[list[TagRead] | None] = asyncio.Queue(maxsize=256)
        self.outage_since: float | None = None
        self.connected = True
        self.rounds = 0
        self.last_error: str | None = None
        self.errors: dict[str, int] = {}
        self.stopped = False

    def start(self, spawn: Any = None) -> None:
        self.spawn = spawn  # the orchestrator's supervisor hook; the test drives the rounds itself

    async def stop(self) -> None:
        self.stopped = True
        with contextlib.suppress(asyncio.QueueFull):
            self._queue.put_nowait(None)

    def __aiter__(self) -> AsyncIterator[list[TagRead]]:
        return self._iterate()

    async def _iterate(self) -> AsyncIterator[list[TagRead]]:
        while True:
            reads = await self._queue.get()
            if reads is None:
                return
            yield reads

    def push(self, tags: Iterable[str | tuple[str, int]], *, times: int = 1) -> None:
        """`times` rounds in which each tag (EPC or (EPC, antenna)) is read once."""
        for _ in range(times):
            now = time.monotonic()
            reads = []
            for t in tags:
                epc, antenna = (t, 1) if isinstance(t, str) else t
                reads.append(TagRead(epc, antenna, -50.0, now))
            self.rounds += 1
            self._queue.put_nowait(reads)

    def fail(self, why: str = "unplugged: device reports readiness to read but returned no data") -> None:
        self.outage_since = time.monotonic() - 60.0  # long enough for any "down after" threshold
        self.connected = False
        self.last_error = why
        self.errors["unplugged"] = self.errors.get("unplugged", 0) + 1

    def recover(self) -> None:
        self.outage_since = None
        self.connected = True

    def status(self) -> ReaderStatus:
        return ReaderStatus(
            connected=self.connected,
            url="fake://reader",
            protocol="fake",
            last_read_at=None,
            rounds=self.rounds,
            reconnects=0,
            errors=dict(self.errors),
            last_error=self.last_error,
        )


def catalogue() -> dict[str, WorldBox]:
    return {b.epc: b for b in catalogue_from_boxes_json(PML_STORE / "boxes.json")}


def store_pml_client(directory: Path = PML_STORE, **options: Any) -> PmlClient:
    """The real PML client talking HTTP to the real store app, in memory (no socket)."""
    transport = httpx.ASGITransport(app=create_store_app(directory))
    return PmlClient("http://pml.test/{epc}.xml", transport=transport, **options)


def service_settings(**overrides: Any) -> Settings:
    base: dict[str, Any] = {
        "reader": {"url": "fake://reader", "reads_to_arrive": 1, "lost_timeout_s": 0.5},
        "pose": {"repose_interval_s": 0, "fresh_timeout_s": 10.0},
        "camera": {"source": "synthetic", "capture_timeout_s": 20.0},
    }
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(base.get(key), dict):
            base[key] = {**base[key], **value}
        else:
            base[key] = value
    return Settings(**base)


def build_test_app(
    settings: Settings | None = None, *, world: World | None = None, poller: Any | None = None, **parts: Any
) -> tuple[Any, FakePoller | Any, World]:
    settings = settings or service_settings()
    world = world if world is not None else World()
    poller = poller if poller is not None else FakePoller()
    given = Parts(
        poller=poller,
        presence=parts.pop(
            "presence",
            PresenceTracker(
                settings.reader.reads_to_arrive, settings.reader.window_s, settings.reader.lost_timeout_s
            ),
        ),
        pml=parts.pop("pml", store_pml_client()),
        world=world,
        **parts,
    )
    return create_app(settings, parts=given), poller, world


@contextlib.asynccontextmanager
async def running(app: Any) -> AsyncIterator[httpx.AsyncClient]:
    """The app's lifespan around an httpx client (ASGITransport does not run the lifespan itself)."""
    async with app.router.lifespan_context(app):
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://service.test") as client:
            yield client


async def wait_for(predicate: Any, *, timeout_s: float = 30.0, interval_s: float = 0.02) -> Any:
    """Poll `predicate()` (sync or async) until it returns something truthy; the value, or TimeoutError.
    The timeout is a safety net against hangs, not a speed assertion: keep it generous."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if asyncio.iscoroutine(value):
            value = await value
        if value:
            return value
        if time.monotonic() > deadline:
            raise TimeoutError("condition not met in time")
        await asyncio.sleep(interval_s)


async def pose_when(client: httpx.AsyncClient, epc: str, status: str = "ok", *, reading: Any = None) -> Any:
    """The pose of `epc` (its JSON) once its status is `status`. `reading`: (poller, tags) that the
    poller reads every try, as a reader reads a box in its field every round (read once, a tag
    departs after the settings' 0.5 s lost timeout, sooner than a loaded machine may pose it)."""

    async def ready() -> Any:
        if reading is not None:
            reading[0].push(reading[1])
        r = await client.get(f"/pose/{epc}")
        return r.json() if r.status_code == 200 and r.json()["status"] == status else None

    return await wait_for(ready)


class ServerThread:
    """An ASGI app (lifespan on) served by uvicorn on 127.0.0.1 in a daemon thread with its own loop,
    so that real sockets, TCP back-pressure and close handshakes are exercised. `url` is http://..."""

    def __init__(self, app: Any, **config: Any) -> None:
        import threading

        import uvicorn

        self._sock = tcp_listener("127.0.0.1", 0)
        self.port: int = self._sock.getsockname()[1]
        self.url = f"http://127.0.0.1:{self.port}"
        cfg = uvicorn.Config(app, log_level="warning", access_log=False, log_config=None, **config)
        self.server = uvicorn.Server(cfg)
        self.loop: asyncio.AbstractEventLoop | None = None
        self._thread = threading.Thread(target=self._run, daemon=True, name="uvicorn test server")

    def _run(self) -> None:
        self.loop = asyncio.new_event_loop()
        self.loop.run_until_complete(self.server.serve(sockets=[self._sock]))

    def call(self, fn: Any, *args: Any) -> Any:
        """Run `fn(*args)` on the server's loop and return its result (thread-safe hand-over)."""
        import concurrent.futures

        assert self.loop is not None
        fut: concurrent.futures.Future[Any] = concurrent.futures.Future()

        def run() -> None:
            try:
                fut.set_result(fn(*args))
            except Exception as exc:
                fut.set_exception(exc)

        self.loop.call_soon_threadsafe(run)
        return fut.result(timeout=30)

    def __enter__(self) -> ServerThread:
        self._thread.start()
        deadline = time.monotonic() + 30
        while not self.server.started:
            if time.monotonic() > deadline or not self._thread.is_alive():
                raise RuntimeError("uvicorn did not start")
            time.sleep(0.01)
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.should_exit = True
        self._thread.join(30)


def stalled_websocket(host: str, port: int, path: str, headers: dict[str, str] | None = None) -> Any:
    """A raw websocket client that completes the handshake and then never reads: the kernel's
    small receive buffer fills and the server's writes block, as with a frozen browser tab."""
    import base64
    import os
    import socket

    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # before connect, so the window stays small
    sock.connect((host, port))
    key = base64.b64encode(os.urandom(16)).decode()
    lines = [
        f"GET {path} HTTP/1.1",
        f"Host: {host}:{port}",
        "Upgrade: websocket",
        "Connection: Upgrade",
        f"Sec-WebSocket-Key: {key}",
        "Sec-WebSocket-Version: 13",
    ]
    lines += [f"{k}: {v}" for k, v in (headers or {}).items()]
    sock.sendall(("\r\n".join(lines) + "\r\n\r\n").encode())
    reply = b""
    while b"\r\n\r\n" not in reply:
        chunk = sock.recv(1)
        if not chunk:
            raise ConnectionError("server closed during the handshake")
        reply += chunk
    if not reply.startswith(b"HTTP/1.1 101"):
        raise ConnectionError(reply.decode(errors="replace").splitlines()[0])
    return sock
