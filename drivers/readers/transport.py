"""A serial link for one reader: pyserial-asyncio's transport feeding a sans-I/O parser.

`open_link(url, …)` opens anything `serial.serial_for_url` knows: a device path, a pseudo-terminal,
``socket://host:port``, ``rfc2217://host:port``. The blocking part of opening (a TCP connect, the
RFC 2217 negotiation) runs in a worker thread so the event loop is not held up; the open port is
then handed to `serial_asyncio.connection_for_serial`, exactly what
`serial_asyncio.open_serial_connection` does after its own (blocking) open. Ports without a file
descriptor (RFC 2217) cannot use pyserial-asyncio's transport at all and get `_ThreadTransport`.

Incoming bytes go straight from `data_received` into the parser; parsed items wait in a bounded
queue, each stamped with the arrival time of the bytes that completed it.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import io
import logging
import threading
import time
from abc import abstractmethod
from collections.abc import Callable, Sequence
from typing import Any, Generic, Protocol, TypeVar

import serial
import serial_asyncio

from drivers.readers.base import (
    Reader,
    ReaderDisconnected,
    ReaderError,
    ReaderNotConnected,
    ReaderOpenFailed,
    ReaderSettings,
    ReaderTimeout,
    TagRead,
)

log = logging.getLogger(__name__)

T = TypeVar("T")
T_co = TypeVar("T_co", covariant=True)

QUEUE_LIMIT = 4096  # parsed items waiting for the driver; beyond it the oldest are dropped


class Parser(Protocol[T_co]):
    def feed(self, data: bytes) -> Sequence[T_co]: ...


class _LinkProtocol(asyncio.Protocol, Generic[T]):
    def __init__(
        self, parser: Parser[T], limit: int, on_lost: Callable[[BaseException | None], None] | None
    ) -> None:
        self.parser = parser
        self.on_lost = on_lost
        self.closing = False  # set by SerialLink.close: a loss we asked for is not reported
        self.items: collections.deque[tuple[float, T]] = collections.deque()
        self.limit = limit
        self.overflow = 0
        self.lost: BaseException | None = None
        self.closed = False
        self.bytes_in = 0
        self.wakeup = asyncio.Event()
        self.closed_event = asyncio.Event()
        self.transport: asyncio.Transport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self.transport = transport

    def data_received(self, data: bytes) -> None:
        self.bytes_in += len(data)
        items = self.parser.feed(data)
        if items:
            t = time.monotonic()
            for item in items:
                if len(self.items) >= self.limit:
                    self.items.popleft()
                    self.overflow += 1
                self.items.append((t, item))
        # Wake the reader on any bytes, not only on items: it uses byte arrival to tell an idle
        # line from a busy one (see SerialLink.next).
        self.wakeup.set()

    def connection_lost(self, exc: Exception | None) -> None:
        self.closed = True
        self.lost = exc
        self.wakeup.set()
        self.closed_event.set()
        if not self.closing and self.on_lost is not None:
            self.on_lost(exc)


class SerialLink(Generic[T]):
    """An open port plus its parser. `next()` returns the next parsed item or raises
    ReaderTimeout / ReaderDisconnected; `write()` sends bytes."""

    def __init__(self, url: str, transport: asyncio.Transport, protocol: _LinkProtocol[T]) -> None:
        self.url = url
        self._transport = transport
        self._protocol = protocol
        self._closing = False

    @property
    def parser(self) -> Parser[T]:
        return self._protocol.parser

    @property
    def alive(self) -> bool:
        return not self._protocol.closed and not self._closing

    @property
    def overflow(self) -> int:
        return self._protocol.overflow

    def write(self, data: bytes) -> None:
        self._raise_if_lost()
        self._transport.write(data)

    def drain(self) -> list[tuple[float, T]]:
        """Take the parsed items nobody asked for yet: late replies to an earlier command, or
        unsolicited events; called before a command so they are not taken for its reply."""
        items = list(self._protocol.items)
        self._protocol.items.clear()
        return items

    async def next(
        self, timeout_s: float, on_idle: Callable[[], Sequence[T]] | None = None
    ) -> tuple[float, T]:
        """The next parsed item and the monotonic time its last byte arrived.

        `on_idle`, if given, is called once the line has been quiet for a quarter of the timeout
        while nothing is parsed (a parser's resync hook); items it returns are queued."""
        p = self._protocol
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        idle_after = timeout_s / 4
        idle_done = False
        while True:
            if p.items:
                return p.items.popleft()
            self._raise_if_lost()
            remaining = deadline - loop.time()
            if remaining <= 0:
                raise ReaderTimeout(f"no reply within {timeout_s:g} s")
            p.wakeup.clear()
            seen = p.bytes_in
            wait = remaining if idle_done or on_idle is None else min(remaining, idle_after)
            # asyncio.timeout, not wait_for: on 3.11 wait_for can swallow a cancel that arrives together
            # with the wake-up, and the poll loop would then ignore a shutdown.
            try:
                async with asyncio.timeout(wait):
                    await p.wakeup.wait()
            except TimeoutError:
                if on_idle is not None and not idle_done and p.bytes_in == seen:
                    idle_done = True
                    t = time.monotonic()
                    p.items.extend((t, item) for item in on_idle())

    def _raise_if_lost(self) -> None:
        p = self._protocol
        if p.closed:
            why = f"{type(p.lost).__name__}: {p.lost}" if p.lost else "port closed"
            raise ReaderDisconnected(why)

    async def close(self) -> None:
        """Close the port and wait until pyserial has released it (so it can be reopened)."""
        if self._closing:
            return
        self._closing = True
        self._protocol.closing = True
        if not self._protocol.closed:
            # abort(), not close(): buffered output to a reader we are leaving is worthless, and
            # close() would wait to drain it, which a dead or stalled link may never do.
            self._transport.abort()
            try:
                async with asyncio.timeout(2.0):
                    await self._protocol.closed_event.wait()
            except TimeoutError:
                log.warning("%s: port did not report closed within 2 s", self.url)


class _ThreadTransport(asyncio.Transport):
    """For pyserial ports with no file descriptor to watch, i.e. ``rfc2217://``: pyserial-asyncio's
    SerialTransport needs `fileno()` and `write_timeout = 0`, which RFC 2217 ports lack
    (pyserial/pyserial-asyncio#46, still open). A reader thread blocks in `read()` and hands data
    to the loop; writes go straight to the port (it only sends on a socket, under its own lock);
    closing runs in a thread because pyserial's RFC 2217 close joins threads and sleeps."""

    def __init__(
        self, loop: asyncio.AbstractEventLoop, protocol: asyncio.Protocol, ser: serial.SerialBase
    ) -> None:
        super().__init__()
        self._loop = loop
        self._protocol = protocol
        self._serial = ser
        self._closing = False
        self._lost_reported = False
        self._abort_started = False
        ser.timeout = 0.1  # how often the reader thread looks at _closing
        self._reader = threading.Thread(
            target=self._read_loop, daemon=True, name=f"serial reader {ser.portstr}"
        )
        loop.call_soon(protocol.connection_made, self)
        loop.call_soon(self._reader.start)

    def _read_loop(self) -> None:
        ser = self._serial
        try:
            while not self._closing:
                data = ser.read(1)  # blocks up to the timeout; then take what else is there
                if data:
                    waiting = ser.in_waiting
                    if waiting:
                        data += ser.read(waiting)
                    self._loop.call_soon_threadsafe(self._protocol.data_received, data)
        except Exception as exc:  # any end of the port is reported to the protocol, not lost
            if not self._closing:
                with contextlib.suppress(RuntimeError):  # loop already closed
                    self._loop.call_soon_threadsafe(self._report_lost, exc)

    def _report_lost(self, exc: Exception | None) -> None:
        if not self._lost_reported:
            self._lost_reported = True
            self._closing = True
            self._protocol.connection_lost(exc)

    def write(self, data: bytes | bytearray | memoryview) -> None:
        if self._closing:
            return
        try:
            self._serial.write(bytes(data))
        except serial.SerialException as exc:
            self._report_lost(exc)
            self.abort()

    def is_closing(self) -> bool:
        return self._closing

    def get_extra_info(self, name: str, default: Any = None) -> Any:
        return self._serial if name == "serial" else default

    def close(self) -> None:
        self.abort()

    def abort(self) -> None:
        if self._abort_started:
            return
        self._abort_started = True
        self._closing = True
        ser = self._serial

        def close_port() -> None:
            with contextlib.suppress(Exception):  # closing a dead link may fail; it is closed either way
                ser.close()
            self._reader.join(2.0)
            with contextlib.suppress(RuntimeError):
                self._loop.call_soon_threadsafe(self._report_lost, None)

        threading.Thread(target=close_port, daemon=True, name=f"serial close {ser.portstr}").start()


def _has_fd(ser: serial.SerialBase) -> bool:
    try:
        ser.fileno()
    except (AttributeError, OSError, ValueError, io.UnsupportedOperation):
        return False
    return True


def _open_blocking(url: str, baudrate: int, serial_options: dict[str, Any]) -> serial.SerialBase:
    ser = serial.serial_for_url(url, baudrate=baudrate, do_not_open=True, **serial_options)
    ser.open()
    return ser


def _close_if_opened(fut: asyncio.Future[serial.SerialBase]) -> None:
    if not fut.cancelled() and fut.exception() is None:
        fut.result().close()


async def open_link(
    url: str,
    parser: Parser[T],
    *,
    baudrate: int = 115200,
    limit: int = QUEUE_LIMIT,
    on_lost: Callable[[BaseException | None], None] | None = None,
    **serial_options: Any,
) -> SerialLink[T]:
    """Open `url` and attach `parser`; raises ReaderOpenFailed with pyserial's reason.
    `on_lost` is called (from the event loop) when the port goes away other than by close()."""
    loop = asyncio.get_running_loop()
    fut = loop.run_in_executor(None, _open_blocking, url, baudrate, serial_options)
    try:
        ser = await asyncio.shield(fut)
    except asyncio.CancelledError:
        # The thread cannot be stopped; close whatever it opens so the port is not leaked.
        fut.add_done_callback(_close_if_opened)
        raise
    except (serial.SerialException, OSError, ValueError) as exc:
        raise ReaderOpenFailed(f"{url}: {exc}") from exc
    protocol: _LinkProtocol[T] = _LinkProtocol(parser, limit, on_lost)
    transport: asyncio.Transport
    if _has_fd(ser):
        transport, _ = await serial_asyncio.connection_for_serial(loop, lambda: protocol, ser)
    else:
        transport = _ThreadTransport(loop, protocol, ser)
    return SerialLink(url, transport, protocol)


class SerialReader(Reader, Generic[T]):
    """A reader on one `SerialLink`: connect/close, error accounting, the parser's counters.

    Subclasses give `_new_parser()`, `_setup()` (after the port opens) and `_round()`; they raise
    ReaderError subclasses and leave counting to this class. Line-noise counters of the parser
    (`checksum_errors`, `garbage_runs`, BRI's `noisy_lines`) are folded into `status().errors` as
    "checksum", "garbage" and "noisy_line" after every round and at close.
    """

    def __init__(self, settings: ReaderSettings) -> None:
        if 0 in settings.antennas:
            raise ValueError(
                "antenna 0 (all antennas) is for LLRP readers; serial readers need 1-based numbers"
            )
        super().__init__(settings)
        self._link: SerialLink[T] | None = None
        self._synced: dict[str, int] = {}

    @abstractmethod
    def _new_parser(self) -> Parser[T]: ...

    async def _setup(self, link: SerialLink[T]) -> None:
        """Configure the reader after the port opened (default: nothing)."""

    @abstractmethod
    async def _round(self, link: SerialLink[T]) -> list[TagRead]: ...

    @property
    def connected(self) -> bool:
        return self._link is not None and self._link.alive

    async def connect(self) -> None:
        await self.close()
        try:
            link = await open_link(
                self.settings.url, self._new_parser(), baudrate=self.settings.baudrate, on_lost=self._lost
            )
        except ReaderOpenFailed as exc:
            raise self._fail(exc) from exc.__cause__
        self._link = link
        self._synced = {}
        try:
            await self._setup(link)
        except ReaderError as exc:
            await self.close()
            raise self._fail(exc) from exc
        self._connects += 1

    async def inventory(self) -> list[TagRead]:
        link = self._link
        if link is None:
            raise self._fail(ReaderNotConnected("connect() first"))
        try:
            reads = await self._round(link)
        except ReaderError as exc:
            self._sync_counters(link)
            if exc.reconnect:
                await self.close()
            if isinstance(exc, ReaderDisconnected):
                raise  # already counted by _lost(), when it happened
            raise self._fail(exc) from exc
        self._sync_counters(link)
        self._round_done(reads)
        return reads

    def _lost(self, exc: BaseException | None) -> None:
        """The port went away under us (unplug, EIO, closed socket), in a round or between two."""
        why = f"{type(exc).__name__}: {exc}" if exc else "port closed"
        self._fail(ReaderDisconnected(why))

    async def close(self) -> None:
        link, self._link = self._link, None
        if link is not None:
            self._sync_counters(link)
            await link.close()

    def _sync_counters(self, link: SerialLink[T]) -> None:
        parser = link.parser
        now_values = {
            "checksum": getattr(parser, "checksum_errors", 0),
            "garbage": getattr(parser, "garbage_runs", 0),
            "noisy_line": getattr(parser, "noisy_lines", 0),
            "overflow": link.overflow,
        }
        for kind, value in now_values.items():
            self._count(kind, value - self._synced.get(kind, 0))
        self._synced = now_values
