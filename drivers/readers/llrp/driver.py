"""LLRP network reader (Impinj Speedway/R700, Zebra FX…) over TCP, a streaming `Reader` (SPEC §13).

`connect()` opens TCP, waits for the reader's READER_EVENT_NOTIFICATION / ConnectionAttemptEvent
(a reader refuses a second client there: `ReaderRefused` names the cause; the poller retries with
backoff), reads the capabilities (the configured antennas must exist on the reader: one clear
`ReaderConfigMismatch` otherwise), deletes all ROSpecs (an error answer is normal on readers that
have none), asks for a KEEPALIVE every `keepalive_s`, adds, enables and starts one inventory
ROSpec (null start trigger + START_ROSPEC, null stop triggers: it runs until the link ends), then
ENABLE_EVENTS_AND_REPORTS for readers that hold reports for a reconnecting client.

From then on a pump task reads the socket: RO_ACCESS_REPORTs become `TagRead`s in a bounded
buffer that `inventory()` drains; each KEEPALIVE is answered with KEEPALIVE_ACK. No KEEPALIVE for
two periods (plus a tenth of one for scheduling jitter) is a dead link — the half-open TCP
connection of a frozen reader or a pulled cable looks exactly like an idle one otherwise — and
`inventory()` raises `ReaderTimeout`, so the poller reconnects, which re-installs the ROSpec.
When this process falls behind the reader (reports arrive faster than it gets CPU to decode
them), the KEEPALIVE waits in the socket behind them; so the verdict is put off by how far behind
the newest report is: its FirstSeenTimestampUTC against the wall clock, relative to the smallest
such offset seen on this connection (which absorbs the clocks' skew), at most by one more
`dead_after_s` (a clock step on the reader cannot blind the watchdog).
`close()` sends CLOSE_CONNECTION and waits briefly for its response.

Counted in `status().errors`: open_failed, refused, config, rejected (a setup step answered with
an error), timeout, unplugged (the reader closed the link), bad_frame (a message that does not
decode; the link survives), garbage and oversized (framing noise), unknown_antenna (a report for
an antenna that is not configured or does not exist), unsupported_epc, overflow (reads dropped
because nobody drained them), error_reply (an ERROR_MESSAGE outside setup), unexpected.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import re
import time
from collections import deque
from collections.abc import Callable
from urllib.parse import urlsplit

from drivers.readers.base import (
    EPC_HEX_DIGITS,
    Reader,
    ReaderDisconnected,
    ReaderError,
    ReaderNotConnected,
    ReaderOpenFailed,
    ReaderSettings,
    ReaderTimeout,
    TagRead,
    now,
)
from drivers.readers.llrp import protocol as p

log = logging.getLogger(__name__)

MAX_BUFFERED_READS = 50_000  # reads waiting for inventory(); beyond it the oldest are dropped
READ_CHUNK = 1 << 16
ROSPEC_ID = 1
KEEPALIVE_GRACE = 0.1  # of a period, added to the two missed periods before the link is dead


class ReaderRefused(ReaderError):
    """The reader answered the connection with a failed ConnectionAttemptEvent (usually: another
    client is connected; LLRP readers take one at a time)."""

    kind = "refused"


class ReaderConfigMismatch(ReaderError):
    """The settings ask for something this reader does not have (an antenna beyond its count)."""

    kind = "config"


class ReaderSetupRejected(ReaderError):
    """A setup request (ADD_ROSPEC, SET_READER_CONFIG…) was answered with an error status."""

    kind = "rejected"


_HOST_PORT = re.compile(r"(?:tcp://)?(\[[0-9A-Fa-f:.]+\]|[^\s:/\[\]]+)(?::(\d{1,5}))?/?")


def parse_llrp_url(url: str) -> tuple[str, int]:
    """``tcp://host:5084``, ``host:5084`` or ``host`` (port 5084) -> (host, port); ValueError with
    the accepted forms otherwise."""
    m = _HOST_PORT.fullmatch(url.strip())
    port = int(m.group(2)) if m and m.group(2) else p.PORT
    if m is None or not 1 <= port <= 65535:
        raise ValueError(f"an LLRP reader URL is tcp://HOST:PORT or HOST:PORT (LLRP's port is {p.PORT})")
    host = urlsplit(f"tcp://{m.group(1)}").hostname or m.group(1)
    return host, port


class LlrpReader(Reader):
    protocol = "llrp"
    streaming = True

    def __init__(self, settings: ReaderSettings) -> None:
        super().__init__(settings)
        self.host, self.port = parse_llrp_url(settings.url)
        self.capabilities: p.Capabilities | None = None
        self._writer: asyncio.StreamWriter | None = None
        self._pump_task: asyncio.Task[None] | None = None
        self._framer = p.LlrpFramer()
        self._synced = {"garbage": 0, "oversized": 0}
        self._reads: deque[TagRead] = deque()
        self._wake: asyncio.Event | None = None
        self._pending: dict[int, asyncio.Future[p.Message]] = {}  # response type -> waiter
        self._attempt: asyncio.Future[int] | None = None
        self._lost: ReaderError | None = None  # the link failed; raised by the next inventory()
        self._last_keepalive = 0.0
        self._ready = False  # setup done: a loss from now on is counted when it happens
        self._offset_min: float | None = None  # smallest wall clock - reader clock seen (skew + latency)
        self._lag = 0.0  # how far the newest report is behind, beyond that smallest offset
        self._msg_id = 0
        self._all_antennas = settings.antennas == (0,)  # AntennaID 0: every antenna of the reader
        self._antennas = frozenset(settings.antennas)
        self._reported_bad_antennas: set[int] = set()
        self.keepalives = 0
        self.reports = 0

    @property
    def where(self) -> str:
        return f"{self.host}:{self.port}"

    @property
    def dead_after_s(self) -> float:
        """Silence (no KEEPALIVE) after which the link counts as dead."""
        return self.settings.keepalive_s * (2 + KEEPALIVE_GRACE)

    def _patience(self) -> float:
        """Silence tolerated now: `dead_after_s`, plus how far behind the reader this process is."""
        dead = self.dead_after_s
        return dead + min(self._lag, dead)

    @property
    def connected(self) -> bool:
        return self._writer is not None and self._lost is None

    # Connection ----------------------------------------------------------------------------------

    async def connect(self) -> None:
        await self.close()
        timeout = self.settings.reply_timeout_s
        try:
            async with asyncio.timeout(timeout):
                stream_reader, writer = await asyncio.open_connection(self.host, self.port)
        except (OSError, TimeoutError) as exc:
            why = str(exc) or f"no answer within {timeout:g} s"
            raise self._fail(ReaderOpenFailed(f"cannot connect to {self.where}: {why}")) from exc
        loop = asyncio.get_running_loop()
        self._writer = writer
        self._lost = None
        self._ready = False
        self._offset_min = None
        self._lag = 0.0
        self._framer = p.LlrpFramer()
        self._synced = {"garbage": 0, "oversized": 0}
        self._reads.clear()
        self._wake = asyncio.Event()
        self._attempt = loop.create_future()
        self._pump_task = loop.create_task(self._pump(stream_reader), name=f"llrp {self.where}")
        try:
            try:
                await self._setup()
            except p.LlrpDecodeError as exc:
                raise ReaderSetupRejected(f"{self.where}: undecodable answer during setup: {exc}") from None
        except ReaderError as exc:
            # Counted here, once: a refusal is followed by the reader closing the socket, and that
            # loss must not count as a second error.
            if isinstance(exc, ReaderConfigMismatch | ReaderSetupRejected):
                await self.close()  # the link works: leave it politely, with CLOSE_CONNECTION
            else:
                await self._drop()
            raise self._fail(exc) from exc
        self._connects += 1
        self._ready = True
        self._last_keepalive = now()

    async def _setup(self) -> None:
        timeout = self.settings.reply_timeout_s
        assert self._attempt is not None
        try:
            async with asyncio.timeout(timeout):
                status = await self._attempt
        except TimeoutError:
            raise ReaderTimeout(
                f"{self.where} accepted TCP but sent no ConnectionAttemptEvent within {timeout:g} s "
                "(is it an LLRP reader? LLRP listens on port 5084)"
            ) from None
        if status != p.CONNECTION_SUCCESS:
            why = p.CONNECTION_NAMES.get(status, "failed")
            raise ReaderRefused(
                f"reader at {self.where} refuses the connection: {why} (ConnectionAttemptEvent status "
                f"{status}); an LLRP reader takes one client at a time: close the other one (another "
                "rfid-pose, the reader's web console, ItemTest, a second station)"
            )
        caps = p.decode_capabilities((await self._request(lambda i: p.get_reader_capabilities(i, 1))).body)
        self.capabilities = caps
        if self._all_antennas:
            self._antennas = frozenset(range(1, caps.max_antennas + 1))
        missing = sorted(a for a in self.settings.antennas if a > caps.max_antennas)
        if missing:
            raise ReaderConfigMismatch(
                f"RFID_POSE_READER__ANTENNAS asks for antenna(s) {','.join(map(str, missing))} but the "
                f"reader at {self.where} has {caps.max_antennas} (1..{caps.max_antennas})"
            )
        deleted = await self._request(lambda i: p.rospec_id_message(p.DELETE_ROSPEC, i, 0), check=False)
        status_of_delete = p.decode_status(deleted.body)
        if not status_of_delete.ok:
            log.debug(
                "%s: DELETE_ROSPEC 0 answered %s (normal when none exists)", self.where, status_of_delete
            )
        period_ms = max(1, round(self.settings.keepalive_s * 1000))
        await self._request(lambda i: p.set_reader_config_keepalive(i, period_ms))
        spec = p.ROSpec(ROSPEC_ID, tuple(self.settings.antennas), report_every=1)
        await self._request(lambda i: p.add_rospec(i, spec))
        await self._request(lambda i: p.rospec_id_message(p.ENABLE_ROSPEC, i, ROSPEC_ID))
        self._send(p.enable_events_and_reports(self._next_id()))
        await self._request(lambda i: p.rospec_id_message(p.START_ROSPEC, i, ROSPEC_ID))
        log.info(
            "LLRP reader %s: connected (%d antennas, manufacturer %d, model %d, firmware %r); "
            "ROSpec %d on antenna(s) %s, keepalive every %g s",
            self.where,
            caps.max_antennas,
            caps.manufacturer,
            caps.model,
            caps.firmware,
            ROSPEC_ID,
            ",".join(map(str, sorted(self._antennas))) + (" (all)" if self._all_antennas else ""),
            self.settings.keepalive_s,
        )

    def _next_id(self) -> int:
        self._msg_id = (self._msg_id + 1) & 0xFFFFFFFF
        return self._msg_id

    def _send(self, data: bytes) -> None:
        if self._writer is None or self._lost is not None:
            raise self._lost or ReaderNotConnected("connect() first")
        self._writer.write(data)

    async def _request(self, build: Callable[[int], bytes], *, check: bool = True) -> p.Message:
        """Send the request `build(message_id)` and wait for its response; a response with an error
        status raises ReaderSetupRejected unless `check` is False."""
        data = build(self._next_id())
        msg_type = p.message_type_of(data)
        waiter: asyncio.Future[p.Message] = asyncio.get_running_loop().create_future()
        self._pending[p.RESPONSE_OF[msg_type]] = waiter
        name = p.MESSAGE_NAMES[msg_type]
        try:
            self._send(data)
            async with asyncio.timeout(self.settings.reply_timeout_s):
                answer = await waiter
        except TimeoutError:
            raise ReaderTimeout(
                f"{self.where}: no answer to {name} within {self.settings.reply_timeout_s:g} s"
            ) from None
        finally:
            self._pending.pop(p.RESPONSE_OF[msg_type], None)
        if check:
            try:
                status = p.decode_status(answer.body)
            except p.LlrpDecodeError as exc:
                raise ReaderSetupRejected(f"{self.where}: bad answer to {name}: {exc}") from None
            if not status.ok:
                raise ReaderSetupRejected(f"{self.where} rejected {name}: {status}")
        return answer

    # Streaming -----------------------------------------------------------------------------------

    async def inventory(self) -> list[TagRead]:
        if self._lost is not None:
            exc = self._lost
            await self._drop()
            raise exc  # counted by the pump when it happened
        if self._writer is None:
            raise self._fail(ReaderNotConnected("connect() first"))
        assert self._wake is not None
        if not self._reads:
            wait = min(self.settings.poll_interval_s, self._last_keepalive + self._patience() - now())
            if wait > 0:
                self._wake.clear()
                with contextlib.suppress(TimeoutError):  # a quiet field: an empty round
                    async with asyncio.timeout(wait):
                        await self._wake.wait()
            if self._lost is not None:
                exc = self._lost
                await self._drop()
                raise exc
        self._sync_counters()
        silent = now() - self._last_keepalive
        if silent > self._patience():
            await self._drop()
            raise self._fail(
                ReaderTimeout(
                    f"no KEEPALIVE from {self.where} for {silent:.1f} s (asked for one every "
                    f"{self.settings.keepalive_s:g} s): dead link (half-open TCP or a frozen reader)"
                )
            )
        reads = list(self._reads)
        self._reads.clear()
        self._round_done(reads)
        return reads

    async def _pump(self, stream: asyncio.StreamReader) -> None:
        """Read the socket until it ends; every message is handled as it completes."""
        try:
            while True:
                data = await stream.read(READ_CHUNK)
                if not data:
                    self._link_lost(ReaderDisconnected(f"{self.where} closed the connection"))
                    return
                t = now()
                for msg in self._framer.feed(data):
                    self._dispatch(msg, t)
        except OSError as exc:
            self._link_lost(ReaderDisconnected(f"{self.where}: {type(exc).__name__}: {exc}"))
        except Exception as exc:
            # A bug here must not leave a zombie link that looks connected: fail it, with the trace.
            log.exception("LLRP reader %s: pump failed", self.where)
            self._link_lost(ReaderDisconnected(f"internal error: {type(exc).__name__}: {exc}"))

    def _link_lost(self, exc: ReaderError) -> None:
        if self._lost is not None or self._writer is None:
            return
        self._lost = self._fail(exc) if self._ready else exc  # during setup, connect() counts it
        for waiter in self._pending.values():
            if not waiter.done():
                waiter.set_exception(exc)
        if self._attempt is not None and not self._attempt.done():
            self._attempt.set_exception(exc)
        if self._wake is not None:
            self._wake.set()

    def _dispatch(self, msg: p.Message, t: float) -> None:
        kind = msg.type
        try:
            if kind == p.RO_ACCESS_REPORT:
                self._report(msg, t)
            elif kind == p.KEEPALIVE:
                self.keepalives += 1
                self._last_keepalive = t
                if self._writer is not None and self._lost is None:
                    self._writer.write(p.keepalive_ack(msg.id))
            elif kind == p.READER_EVENT_NOTIFICATION:
                self._event(p.decode_reader_event(msg.body))
            elif kind in self._pending:
                waiter = self._pending[kind]
                if not waiter.done():
                    waiter.set_result(msg)
            elif kind == p.ERROR_MESSAGE:
                status = p.decode_status(msg.body)
                if self._pending:
                    for waiter in self._pending.values():
                        if not waiter.done():
                            waiter.set_exception(
                                ReaderSetupRejected(f"{self.where} answered ERROR_MESSAGE: {status}")
                            )
                else:
                    self._count("error_reply")
                    log.warning("LLRP reader %s: ERROR_MESSAGE %s", self.where, status)
            elif kind == p.CUSTOM_MESSAGE:
                pass  # vendor extensions (Impinj, Zebra): nothing the driver asked for
            else:
                self._count("unexpected")
        except p.LlrpDecodeError as exc:
            self._count("bad_frame")
            log.debug("LLRP reader %s: bad %s (%d bytes): %s", self.where, msg.name, len(msg.body), exc)

    def _report(self, msg: p.Message, t: float) -> None:
        reports, _skipped = p.decode_ro_access_report(msg.body)
        self.reports += 1
        reads = self._reads
        allowed = self._antennas
        for r in reports:
            epc = r.epc.hex().upper()
            if len(epc) != EPC_HEX_DIGITS:
                self._count("unsupported_epc")
                continue
            antenna = r.antenna if r.antenna is not None else max(1, self.settings.antennas[0])
            if antenna not in allowed:
                self._unknown_antenna(antenna)
                continue
            if len(reads) >= MAX_BUFFERED_READS:
                reads.popleft()
                self._count("overflow")
            reads.append(
                TagRead(
                    epc,
                    antenna,
                    float(r.peak_rssi) if r.peak_rssi is not None else None,
                    t,
                    r.first_seen_us / 1e6 if r.first_seen_us is not None else None,
                )
            )
        stamp = reports[-1].first_seen_us if reports else None
        if stamp is not None:
            offset = time.time() - stamp / 1e6
            if self._offset_min is None or offset < self._offset_min:
                self._offset_min = offset
            self._lag = offset - self._offset_min
        if self._wake is not None:
            self._wake.set()

    def _unknown_antenna(self, antenna: int) -> None:
        self._count("unknown_antenna")
        if antenna not in self._reported_bad_antennas:
            self._reported_bad_antennas.add(antenna)
            caps = self.capabilities
            has = f"; the reader has {caps.max_antennas}" if caps else ""
            log.warning(
                "LLRP reader %s: report for antenna %d, which is not configured "
                "(RFID_POSE_READER__ANTENNAS=%s%s); its reads are dropped and counted as unknown_antenna",
                self.where,
                antenna,
                ",".join(map(str, self.settings.antennas)),
                has,
            )

    def _event(self, ev: p.ReaderEvent) -> None:
        if ev.connection_attempt is not None and self._attempt is not None and not self._attempt.done():
            self._attempt.set_result(ev.connection_attempt)
        for antenna, connected in ev.antenna_events:
            if not connected and antenna in self._antennas:
                self._count("antenna_fault")
                log.warning("LLRP reader %s: antenna %d disconnected", self.where, antenna)
            elif connected:
                log.info("LLRP reader %s: antenna %d connected", self.where, antenna)
        if ev.connection_closed:
            self._link_lost(ReaderDisconnected(f"{self.where} closed the connection (ConnectionCloseEvent)"))

    def _sync_counters(self) -> None:
        f = self._framer
        for kind, value in (("garbage", f.garbage_runs), ("oversized", f.oversized)):
            self._count(kind, value - self._synced[kind])
            self._synced[kind] = value

    # Shutdown ------------------------------------------------------------------------------------

    async def close(self) -> None:
        """CLOSE_CONNECTION (when the link still works), then drop it."""
        if self._writer is not None and self._lost is None and self._pump_task is not None:
            try:
                async with asyncio.timeout(min(1.0, self.settings.reply_timeout_s)):
                    await self._request(p.close_connection, check=False)
            except (ReaderError, TimeoutError) as exc:
                log.debug("LLRP reader %s: CLOSE_CONNECTION unanswered (%s)", self.where, exc)
        await self._drop()

    async def _drop(self) -> None:
        writer, self._writer = self._writer, None
        task, self._pump_task = self._pump_task, None
        self._sync_counters()
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        if writer is not None:
            writer.transport.abort()
        for waiter in self._pending.values():
            if not waiter.done():
                waiter.cancel()
        self._pending.clear()
        self._lost = None
        self._ready = False
