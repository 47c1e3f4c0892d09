"""A simulated LLRP reader on TCP: the same `TagField` and control channel as the serial simulators.

`LlrpSimulator(field)` listens with `await start_tcp()` (returns ``tcp://HOST:PORT``) and behaves as
an LLRP reader does: a READER_EVENT_NOTIFICATION / ConnectionAttemptEvent on connect (status 2,
"a client is already connected", and the connection closed, for any second client), capabilities
with `max(antennas)` antennas, ROSpecs kept across connections as a reader keeps them (so a client
must DELETE_ROSPEC 0 first; with none to delete it answers with an error, as some readers do),
KEEPALIVEs at the period SET_READER_CONFIG asks for, and, once a ROSpec is started, one inventory
round every `round_s` over the ROSpec's antennas, reported as RO_ACCESS_REPORTs of N tags each
(the ROReportSpec's N; 0 = one report per round), each TagReportData with EPC-96, AntennaID,
PeakRSSI, FirstSeenTimestampUTC and TagSeenCount, followed by a vendor (Custom) parameter that a
client must skip.

Faults (`inject(kind, count)`, or ``fault KIND [COUNT]`` on the control channel). At once, on the
connected client: ``drop`` (the TCP connection is reset; the reader keeps listening), ``unplug``
(connections reset and the port closed for `unplug_downtime_s`), ``stop_keepalives`` (reports go
on, KEEPALIVEs stop), ``half_open`` (the reader freezes: it answers nothing any more, the
connection stays open; with nobody connected, the next connection is accepted and never
answered). Queued for the next `count` occasions: ``busy`` (a connection is refused as
if another client were connected), ``garbage`` (a well-framed RO_ACCESS_REPORT whose body does
not decode, sent before the next report), ``unknown_antenna`` (the next round also reports a tag
on an antenna the reader does not have).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from typing import Any

from drivers.readers.field import TagField
from drivers.readers.llrp import protocol as p
from drivers.readers.simserver import ReaderSimulator, _finish

log = logging.getLogger(__name__)

LLRP_FAULTS = ("drop", "unplug", "stop_keepalives", "half_open", "busy", "garbage", "unknown_antenna")
_AT_ONCE = frozenset({"drop", "stop_keepalives", "half_open"})
VENDOR_PEN = 25882  # Impinj's IANA number: real reports carry its Custom parameters
_VENDOR_PARAM = p.custom(VENDOR_PEN, 56, b"\x00\x01")  # an Impinj-like custom field to skip
WRITE_BUFFER_LIMIT = 256 << 10  # bytes queued to a client that lags; beyond it rounds are skipped


def _utc_us() -> int:
    return time.time_ns() // 1000


class _Session:
    """One client: its keepalive and inventory tasks, its frozen/keepalive flags."""

    def __init__(self, sim: LlrpSimulator, writer: asyncio.StreamWriter) -> None:
        self.sim = sim
        self.writer = writer
        self.framer = p.LlrpFramer()
        self.keepalive_ms = 0
        self.keepalives_on = True
        self.frozen = False
        self.tasks: list[asyncio.Task[None]] = []
        self._msg_id = 0
        self.closing = False
        self._params: dict[tuple[str, int, int], tuple[bytes, bytes]] = {}

    def next_id(self) -> int:
        self._msg_id = (self._msg_id + 1) & 0xFFFFFFFF
        return self._msg_id

    def send(self, data: bytes) -> None:
        if not self.frozen and not self.writer.is_closing():
            self.writer.write(data)

    def start(self, coro: Any, name: str) -> None:
        self.tasks.append(asyncio.get_running_loop().create_task(coro, name=name))

    async def stop_tasks(self) -> None:
        for task in self.tasks:
            task.cancel()
        for task in self.tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task
        self.tasks.clear()

    def handle(self, msg: p.Message) -> None:
        sim = self.sim
        sim.stats["messages"] += 1
        t = msg.type
        try:
            if t == p.KEEPALIVE_ACK:
                sim.stats["keepalive_acks"] += 1
            elif t == p.GET_READER_CAPABILITIES:
                caps = p.Capabilities(max(sim.antennas), 0, 0, "rfid-pose LLRP simulator")
                self.send(p.capabilities_response(msg.id, caps))
            elif t == p.SET_READER_CONFIG:
                period = p.decode_keepalive_period_ms(msg.body)
                if period is not None:
                    self.keepalive_ms = period
                    for old in [tk for tk in self.tasks if tk.get_name() == "sim keepalive"]:
                        old.cancel()
                        self.tasks.remove(old)
                    if period:
                        self.start(self._keepalives(), "sim keepalive")
                self.send(p.response(p.SET_READER_CONFIG_RESPONSE, msg.id))
            elif t == p.DELETE_ROSPEC:
                self.send(self._delete(msg))
            elif t == p.ADD_ROSPEC:
                self.send(self._add(msg))
            elif t == p.ENABLE_ROSPEC:
                rid = p.decode_rospec_id(msg.body)
                code, why = (
                    (p.M_SUCCESS, "") if rid in sim.rospecs or rid == 0 else (p.A_INVALID, f"no ROSpec {rid}")
                )
                self.send(p.response(p.ENABLE_ROSPEC_RESPONSE, msg.id, code, why))
            elif t == p.START_ROSPEC:
                rid = p.decode_rospec_id(msg.body)
                if rid not in sim.rospecs:
                    self.send(p.response(p.START_ROSPEC_RESPONSE, msg.id, p.A_INVALID, f"no ROSpec {rid}"))
                else:
                    sim.stats["rospecs_started"] += 1
                    self.send(p.response(p.START_ROSPEC_RESPONSE, msg.id))
                    self.start(self._inventory(sim.rospecs[rid]), "sim inventory")
            elif t == p.ENABLE_EVENTS_AND_REPORTS:
                pass
            elif t == p.CLOSE_CONNECTION:
                sim.stats["closes"] += 1
                self.send(p.response(p.CLOSE_CONNECTION_RESPONSE, msg.id))
                self.closing = True
            else:
                sim.stats["unsupported"] += 1
                self.send(
                    p.message(p.ERROR_MESSAGE, msg.id, p.llrp_status(p.M_UNSUPPORTED_MESSAGE, msg.name))
                )
        except p.LlrpDecodeError as exc:
            sim.stats["bad_requests"] += 1
            self.send(p.message(p.ERROR_MESSAGE, msg.id, p.llrp_status(p.M_PARAMETER_ERROR, str(exc))))

    def _delete(self, msg: p.Message) -> bytes:
        sim = self.sim
        rid = p.decode_rospec_id(msg.body)
        if rid == 0 and sim.rospecs:
            sim.rospecs.clear()
        elif rid != 0 and rid in sim.rospecs:
            del sim.rospecs[rid]
        else:
            sim.stats["delete_errors"] += 1
            return p.response(p.DELETE_ROSPEC_RESPONSE, msg.id, p.A_INVALID, f"no ROSpec {rid} to delete")
        return p.response(p.DELETE_ROSPEC_RESPONSE, msg.id)

    def _add(self, msg: p.Message) -> bytes:
        sim = self.sim
        info = p.decode_add_rospec(msg.body)
        bad = [a for a in info.antennas if a != 0 and a not in sim.antennas]
        if bad:
            return p.response(p.ADD_ROSPEC_RESPONSE, msg.id, p.A_INVALID, f"no antenna {bad[0]}")
        if info.rospec_id in sim.rospecs:
            return p.response(p.ADD_ROSPEC_RESPONSE, msg.id, p.A_INVALID, f"ROSpec {info.rospec_id} exists")
        sim.rospecs[info.rospec_id] = info
        sim.stats["rospecs_added"] += 1
        return p.response(p.ADD_ROSPEC_RESPONSE, msg.id)

    def _tag_param(self, epc: str, antenna: int, rssi: int, stamp: bytes) -> bytes:
        """The TagReportData of one read; all but the timestamp is made once per tag (the simulator
        must outrun the driver it measures)."""
        key = (epc, antenna, rssi)
        parts = self._params.get(key)
        if parts is None:
            if len(self._params) > 100_000:
                self._params.clear()
            full = p.TagReport(bytes.fromhex(epc), antenna, rssi, 0, 1).to_param()
            cut = full.index(bytes((0x80 | p.TV_FIRST_SEEN_UTC,)) + bytes(8)) + 1  # after EPC, antenna, RSSI
            parts = self._params[key] = (full[:cut], full[cut + 8 :])
        return parts[0] + stamp + parts[1]

    async def _keepalives(self) -> None:
        while True:
            await asyncio.sleep(self.keepalive_ms / 1000)
            if self.keepalives_on and not self.frozen:
                self.sim.stats["keepalives"] += 1
                self.send(p.keepalive(self.next_id()))

    async def _inventory(self, spec: p.ROSpecInfo) -> None:
        sim = self.sim
        antennas = set(sim.antennas) if 0 in spec.antennas else set(spec.antennas)
        loop = asyncio.get_running_loop()
        next_round = loop.time()
        while True:
            next_round = max(next_round + sim.round_s, loop.time())
            await asyncio.sleep(next_round - loop.time())
            if self.frozen:
                continue
            transport = self.writer.transport
            if transport.get_write_buffer_size() > WRITE_BUFFER_LIMIT:
                sim.stats["rounds_skipped"] += 1  # the client is not reading: a reader's buffer is full
                continue
            stamp = (_utc_us() - round(sim.report_delay_s * 1e6)).to_bytes(8, "big")
            params = [
                self._tag_param(t.epc, t.antenna, round(t.rssi_dbm), stamp)
                for t in sim.field.sample(antennas)
            ]
            if sim._take("unknown_antenna"):
                params.append(
                    p.TagReport(bytes(range(12)), max(sim.antennas) + 1, -60, _utc_us(), 1).to_param()
                )
            if sim._take("garbage"):
                self.send(
                    p.message(p.RO_ACCESS_REPORT, self.next_id(), p.tlv(p.P_TAG_REPORT_DATA, b"\xff\x00"))
                )
            if not params:
                continue
            n = spec.report_every or len(params)
            out = [
                p.message(p.RO_ACCESS_REPORT, self.next_id(), b"".join(params[i : i + n]) + _VENDOR_PARAM)
                for i in range(0, len(params), n)
            ]
            sim.stats["reports"] += len(out)
            sim.stats["tag_reports"] += len(params)
            self.send(b"".join(out))


class LlrpSimulator(ReaderSimulator):
    protocols = ("llrp",)
    faults = LLRP_FAULTS

    def __init__(
        self,
        field: TagField | None = None,
        *,
        antennas: tuple[int, ...] = (1, 2, 3, 4),
        seed: int | None = None,
        unplug_downtime_s: float = 0.5,
        round_s: float = 0.05,
    ) -> None:
        """`round_s` is the time between inventory rounds of a started ROSpec (a real reader's
        round over a few tags takes tens of milliseconds)."""
        if round_s <= 0:
            raise ValueError("round_s must be > 0")
        super().__init__("llrp", field, antennas=antennas, seed=seed, unplug_downtime_s=unplug_downtime_s)
        self.round_s = round_s
        # Reports leave this long after their tags were seen (their FirstSeenTimestampUTC is this
        # old): what a client sees of a queue between reader and itself.
        self.report_delay_s = 0.0
        self.rospecs: dict[int, p.ROSpecInfo] = {}
        self.session: _Session | None = None
        self._server: asyncio.Server | None = None
        self._host = "127.0.0.1"
        self._port = 0
        self._handlers: set[asyncio.Task[Any]] = set()
        self._writers: set[asyncio.StreamWriter] = set()

    async def start_pty(self, link: str | None = None) -> str:
        raise ValueError("LLRP runs over TCP only: use start_tcp() (reader-sim --protocol llrp --tcp PORT)")

    async def start_tcp(self, host: str = "127.0.0.1", port: int = 0) -> str:
        if self._server is not None:
            raise RuntimeError("tcp already started")
        self._host = host
        self._server = await asyncio.start_server(self._client, host, port)
        self._port = self._server.sockets[0].getsockname()[1]
        return f"tcp://{host}:{self._port}"

    @property
    def port(self) -> int:
        return self._port

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        assert task is not None
        self._handlers.add(task)
        self._writers.add(writer)
        self.stats["connections"] += 1
        try:
            if self.session is not None or self._take("busy"):
                self.stats["refused"] += 1
                writer.write(p.reader_event(0, _utc_us(), [p.connection_attempt_event(2)]))
                with contextlib.suppress(ConnectionError):
                    await writer.drain()
                return
            session = self.session = _Session(self, writer)
            session.frozen = self._take("half_open")  # queued while nobody was connected
            try:
                session.send(p.reader_event(session.next_id(), _utc_us(), [p.connection_attempt_event(0)]))
                while not session.closing:
                    data = await reader.read(65536)
                    if not data:
                        break
                    if session.frozen:
                        continue  # half-open: bytes are taken from the socket and never answered
                    for msg in session.framer.feed(data):
                        session.handle(msg)
                if session.closing:
                    with contextlib.suppress(ConnectionError):
                        await writer.drain()
            except ConnectionError:
                pass  # the client went away: the end of its session
            finally:
                await session.stop_tasks()
                if self.session is session:
                    self.session = None
        finally:
            self._handlers.discard(task)
            self._writers.discard(writer)
            writer.transport.abort()

    def inject(self, fault: str, count: int = 1, *, downtime_s: float | None = None) -> None:
        if fault in _AT_ONCE:
            if fault not in self.faults or count < 1:
                raise ValueError(f"bad fault {fault!r} x{count}")
            self.stats[f"injected_{fault}"] += 1
            session = self.session
            if session is None:
                if fault == "half_open":  # the next connection is accepted and never answered
                    self._pending[fault] += count
                return
            self.stats[f"applied_{fault}"] += 1
            if fault == "drop":
                session.writer.transport.abort()
            elif fault == "stop_keepalives":
                session.keepalives_on = False
            else:
                session.frozen = True
            return
        super().inject(fault, count, downtime_s=downtime_s)

    async def _unplugged_for(self, downtime_s: float) -> None:
        await self._close_server()
        await asyncio.sleep(downtime_s)
        self._server = await asyncio.start_server(self._client, self._host, self._port)
        self.unplugged = False

    async def _close_server(self) -> None:
        if self._server is not None:
            self._server.close()
            self._server = None
        for writer in list(self._writers):
            writer.transport.abort()
        await _finish(self._handlers)

    async def stop(self) -> None:
        await super().stop()  # the control channel and a pending replug
        await self._close_server()
