"""The real drivers against the simulator, through a real pseudo-terminal and real TCP on 127.0.0.1.

Every fault of the issue is injected and recovered from through `ReaderPoller`. No timing is
asserted: waits are generous and end on conditions.
"""

from __future__ import annotations

import asyncio
import logging
import os
import random
import socket
import threading
import time
from collections.abc import Callable

import pytest
import serial
import serial.rfc2217

from drivers.readers.base import (
    Reader,
    ReaderNotConnected,
    ReaderOpenFailed,
    ReaderSettings,
    ReaderTimeout,
    TagRead,
)
from drivers.readers.poller import ReaderPoller
from drivers.readers.registry import READERS, create_reader
from drivers.readers.simserver import FAULTS, ReaderSimulator

EPC_A = "3034257BF7194E4000003039"
EPC_B = "3034257BF7194E4000003040"
PROTOCOLS = ["r2000", "bri"]
TRANSPORTS = ["pty", "tcp"]

pytestmark = pytest.mark.timeout(30)


async def wait_until(cond: Callable[[], bool], within_s: float = 10.0, what: str = "condition") -> None:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + within_s
    while not cond():
        if loop.time() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.005)


async def start(sim: ReaderSimulator, transport: str) -> str:
    return await sim.start_pty() if transport == "pty" else await sim.start_tcp()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Rounds:
    """Collects the poller's rounds."""

    def __init__(self) -> None:
        self.rounds: list[list[TagRead]] = []

    def __call__(self, reads: list[TagRead]) -> None:
        self.rounds.append(reads)

    def epcs(self, i: int = -1) -> set[tuple[str, int]]:
        return {(r.epc, r.antenna) for r in self.rounds[i]}


@pytest.fixture
async def sim_factory():
    sims: list[ReaderSimulator] = []

    def make(protocol: str, **kw) -> ReaderSimulator:
        sim = ReaderSimulator(protocol, seed=7, **kw)
        sims.append(sim)
        return sim

    yield make
    for sim in sims:
        await sim.stop()


@pytest.mark.parametrize("transport", TRANSPORTS)
@pytest.mark.parametrize("protocol", PROTOCOLS)
async def test_one_round_reads_the_field_with_1_based_antennas(protocol, transport, sim_factory):
    sim = sim_factory(protocol)
    sim.field.put(EPC_A, 1, -44)
    sim.field.put(EPC_B, 2, -61)
    url = await start(sim, transport)
    async with create_reader(protocol, url, antennas=(1, 2), reply_timeout_s=2.0) as reader:
        reads = await reader.inventory()
        assert {(r.epc, r.antenna) for r in reads} == {(EPC_A, 1), (EPC_B, 2)}
        if protocol == "r2000":
            assert {r.epc: r.rssi_dbm for r in reads} == {EPC_A: -44.0, EPC_B: -61.0}
        else:
            assert all(r.rssi_dbm is None for r in reads)
        sim.field.remove(EPC_A)
        assert {(r.epc, r.antenna) for r in await reader.inventory()} == {(EPC_B, 2)}
        sim.field.clear()
        assert await reader.inventory() == []
        st = reader.status()
        assert st.connected and st.rounds == 3 and st.protocol == protocol and st.url == url
        assert st.last_read_at is not None and st.errors == {}
    assert not reader.status().connected


@pytest.mark.parametrize("protocol", PROTOCOLS)
async def test_only_configured_antennas_are_read(protocol, sim_factory):
    sim = sim_factory(protocol)
    sim.field.put(EPC_A, 1)
    sim.field.put(EPC_B, 3)
    url = await sim.start_pty()
    async with create_reader(protocol, url, antennas="3") as reader:
        assert {(r.epc, r.antenna) for r in await reader.inventory()} == {(EPC_B, 3)}


# Faults ------------------------------------------------------------------------------------------

# (protocol, fault) -> the error kind the driver must count for it (None: nothing to count)
EXPECTED_KIND = {
    ("r2000", "checksum"): "checksum",
    ("r2000", "garbage"): "garbage",
    ("r2000", "split"): None,
    ("r2000", "silence"): "timeout",
    ("r2000", "error_frame"): "error_reply",
    ("r2000", "antenna_fault"): "error_reply",
    ("r2000", "unplug"): "unplugged",
    ("bri", "checksum"): "error_reply",  # CKERR
    ("bri", "garbage"): "garbage",
    ("bri", "split"): None,
    ("bri", "silence"): "timeout",
    ("bri", "error_frame"): "error_reply",  # RDERR
    ("bri", "antenna_fault"): "antenna_fault",  # EVT:ANTENNA FAULT
    ("bri", "unplug"): "unplugged",
}
assert {f for _, f in EXPECTED_KIND} == set(FAULTS)


@pytest.mark.parametrize("fault", FAULTS)
@pytest.mark.parametrize("transport", TRANSPORTS)
@pytest.mark.parametrize("protocol", PROTOCOLS)
async def test_fault_is_counted_and_polling_recovers(protocol, transport, fault, sim_factory):
    sim = sim_factory(protocol, unplug_downtime_s=0.3)
    sim.field.put(EPC_A, 1, -50)
    url = await start(sim, transport)
    reader = create_reader(protocol, url, poll_interval_s=0.01, reply_timeout_s=0.4)
    rounds = Rounds()
    poller = ReaderPoller(reader, backoff_initial_s=0.01, backoff_max_s=0.1, on_round=rounds)
    async with poller:
        await wait_until(lambda: len(rounds.rounds) >= 3, what="first rounds")
        assert rounds.epcs() == {(EPC_A, 1)}
        sim.inject(fault)
        kind = EXPECTED_KIND[(protocol, fault)]
        if kind is not None:
            await wait_until(lambda: poller.status().errors.get(kind, 0) >= 1, what=f"{kind} counted")
        else:
            await wait_until(lambda: sim.stats[f"applied_{fault}"] >= 1, what=f"{fault} applied")
        seen = len(rounds.rounds)
        await wait_until(
            lambda: len(rounds.rounds) >= seen + 3 and rounds.epcs() == {(EPC_A, 1)}, what="recovered rounds"
        )
        st = poller.status()
        assert st.connected
        if fault == "unplug":
            assert st.reconnects >= 1
        if fault == "split":
            assert st.errors == {}  # a frame split at any byte is no fault at all
    assert not reader.connected


@pytest.mark.parametrize("transport", TRANSPORTS)
@pytest.mark.parametrize("protocol", PROTOCOLS)
async def test_open_failure_then_reader_appears(protocol, transport, sim_factory, tmp_path):
    """A port that refuses to open (absent device / closed TCP port) is retried until it works."""
    sim = sim_factory(protocol)
    sim.field.put(EPC_A, 1)
    if transport == "pty":
        url = str(tmp_path / "ttyLATE")
    else:
        port = free_port()
        url = f"socket://127.0.0.1:{port}"
    reader = create_reader(protocol, url, poll_interval_s=0.01, reply_timeout_s=0.5)
    rounds = Rounds()
    async with ReaderPoller(reader, backoff_initial_s=0.01, backoff_max_s=0.05, on_round=rounds) as poller:
        await wait_until(lambda: poller.status().errors.get("open_failed", 0) >= 2, what="open failures")
        assert not poller.status().connected and rounds.rounds == []
        assert poller.outage_since is not None
        if transport == "pty":
            await sim.start_pty(link=url)
        else:
            await sim.start_tcp(port=port)
        await wait_until(lambda: bool(rounds.rounds) and rounds.epcs() == {(EPC_A, 1)}, what="reads")
        assert poller.outage_since is None


@pytest.mark.parametrize("transport", TRANSPORTS)
async def test_outage_is_logged_once_not_per_retry(transport, sim_factory, caplog):
    sim = sim_factory("r2000", unplug_downtime_s=0.6)
    sim.field.put(EPC_A, 1)
    url = await start(sim, transport)
    reader = create_reader("r2000", url, poll_interval_s=0.01, reply_timeout_s=0.5)
    rounds = Rounds()
    caplog.set_level(logging.DEBUG, logger="drivers.readers")
    async with ReaderPoller(reader, backoff_initial_s=0.01, backoff_max_s=0.03, on_round=rounds) as poller:
        await wait_until(lambda: len(rounds.rounds) >= 2, what="first rounds")
        caplog.clear()
        sim.inject("unplug")
        await wait_until(lambda: poller.status().errors.get("unplugged", 0) >= 1, what="unplug seen")
        await wait_until(lambda: not sim.unplugged, what="replug")
        seen = len(rounds.rounds)
        await wait_until(lambda: len(rounds.rounds) > seen + 2, what="rounds after replug")
    st = poller.status()
    warnings = [
        r for r in caplog.records if r.levelno >= logging.WARNING and r.name == "drivers.readers.poller"
    ]
    infos = [r for r in caplog.records if r.levelno == logging.INFO and "back after" in r.getMessage()]
    retries = [r for r in caplog.records if r.levelno == logging.DEBUG and "attempt" in r.getMessage()]
    assert len(warnings) == 1, [r.getMessage() for r in warnings]
    assert len(infos) == 1
    # every failed attempt but the first is a debug line; attempts are counted all the same
    failed = st.errors.get("unplugged", 0) + st.errors.get("open_failed", 0) + st.errors.get("timeout", 0)
    assert len(retries) == failed - 1


async def test_pty_unplug_keeps_the_path_and_changes_the_pts(sim_factory):
    sim = sim_factory("bri", unplug_downtime_s=0.2)
    link = await sim.start_pty()
    before = sim.pty_slave_path
    assert os.path.realpath(link) == before  # noqa: ASYNC240 (a symlink lookup, not I/O worth a thread)
    sim.inject("unplug")
    await wait_until(lambda: not os.path.lexists(link), what="link removed")
    await wait_until(lambda: not sim.unplugged, what="replug")
    assert os.path.realpath(link) == sim.pty_slave_path  # noqa: ASYNC240


async def test_silence_raises_timeout_and_closes_link(sim_factory):
    sim = sim_factory("r2000")
    url = await sim.start_pty()
    reader = create_reader("r2000", url, reply_timeout_s=0.2)
    await reader.connect()
    sim.inject("silence")
    with pytest.raises(ReaderTimeout):
        await reader.inventory()
    assert not reader.connected
    with pytest.raises(ReaderNotConnected):
        await reader.inventory()
    await reader.connect()  # a late reply would be discarded by the reopen
    assert await reader.inventory() == []
    await reader.close()
    await reader.close()  # idempotent


async def test_connect_to_nothing_raises_open_failed(tmp_path):
    reader = create_reader("bri", str(tmp_path / "nope"))
    with pytest.raises(ReaderOpenFailed):
        await reader.connect()
    assert reader.status().errors == {"open_failed": 1}


async def test_poller_async_iteration(sim_factory):
    sim = sim_factory("r2000")
    sim.field.put(EPC_A, 2, -40)
    url = await sim.start_tcp()
    poller = ReaderPoller(create_reader("r2000", url, antennas=[1, 2], poll_interval_s=0.01))
    got: list[list[TagRead]] = []
    async for reads in poller:
        got.append(reads)
        if len(got) == 3:
            break
    await poller.stop()
    assert all({(r.epc, r.antenna) for r in reads} == {(EPC_A, 2)} for reads in got)


async def test_poller_survives_a_failing_callback(sim_factory, caplog):
    sim = sim_factory("bri")
    url = await sim.start_pty()
    calls = []

    def bad(reads):
        calls.append(reads)
        raise RuntimeError("consumer bug")

    async with ReaderPoller(create_reader("bri", url, poll_interval_s=0.005), on_round=bad) as poller:
        await wait_until(lambda: len(calls) >= 5, what="callbacks")
        assert poller.running
    assert poller.status().errors["callback"] >= 5
    assert len([r for r in caplog.records if r.levelno >= logging.ERROR]) == 1


async def test_control_channel_over_tcp(sim_factory):
    sim = sim_factory("r2000")
    url = await sim.start_pty()
    host, port = await sim.start_control()
    reader_, writer = await asyncio.open_connection(host, port)

    async def ask(line: str) -> str:
        writer.write(line.encode() + b"\n")
        await writer.drain()
        return (await reader_.readline()).decode().strip()

    assert await ask(f"put {EPC_A} 2 -45 0") == f"ok {EPC_A} 2"
    assert await ask("list") == f"ok {EPC_A}:2:-45:0"
    assert (await ask("fault nonsense")).startswith("err unknown fault")
    assert (await ask("put XYZ")).startswith("err")
    assert await ask("fault checksum 2") == "ok"
    assert "pending_checksum=2" in await ask("status")
    async with create_reader("r2000", url, antennas=(2,)) as reader:
        reads = await reader.inventory()
        assert [(r.epc, r.antenna, r.rssi_dbm) for r in reads] == [(EPC_A, 2, -45.0)]
        # two commands (set antenna at connect, then inventory), each answered after a bad frame
        assert reader.status().errors == {"checksum": 2}
    assert await ask(f"remove {EPC_A}") == "ok 1"
    assert await ask("clear") == "ok"
    writer.close()
    await writer.wait_closed()


async def test_miss_probability_skips_some_rounds(sim_factory):
    sim = sim_factory("bri")
    sim.field.put(EPC_A, 1, miss_probability=0.5)
    url = await sim.start_pty()
    async with create_reader("bri", url) as reader:
        hits = [len(await reader.inventory()) for _ in range(60)]
    assert 0 < sum(hits) < 60


def test_registry_and_settings_validation():
    assert set(READERS) == {"r2000", "bri", "llrp"}
    with pytest.raises(ValueError, match="unknown reader protocol 'mqtt'"):
        create_reader("mqtt", "socket://127.0.0.1:5084")
    with pytest.raises(ValueError, match=r"tcp://HOST:PORT or HOST:PORT"):
        create_reader("llrp", "socket://127.0.0.1:5084")  # a pyserial URL is not an LLRP one
    with pytest.raises(ValueError, match="unknown reader option"):
        create_reader("bri", "/dev/null", speed=9600)
    with pytest.raises(ValueError, match="1-based"):
        create_reader("bri", "/dev/null", antennas=(0,))
    with pytest.raises(ValueError, match=r"1\.\.4"):
        create_reader("r2000", "/dev/null", antennas=(5,))
    r = create_reader("R2000", "/dev/null", antennas="1, 2", address=0xFF)
    assert r.settings == ReaderSettings("r2000", "/dev/null", address=0xFF, antennas=(1, 2))
    assert r.status().connected is False


# RFC 2217 --------------------------------------------------------------------------------------


class PtySerial(serial.Serial):
    """A pty has no modem lines: the DTR/RTS/break changes an RFC 2217 client asks for would fail
    with ENOTTY, so they are accepted and ignored, as a USB adapter without those pins would."""

    def _update_dtr_state(self) -> None:
        pass

    def _update_rts_state(self) -> None:
        pass

    def _update_break_state(self) -> None:
        pass

    # and the modem status lines read as all off
    cts = dsr = ri = cd = property(lambda self: False)  # type: ignore[assignment]


class Rfc2217Server:
    """A minimal RFC 2217 server on 127.0.0.1 in front of a serial device (here the simulator's
    pty), after pyserial's examples/rfc2217_server.py, using pyserial's own PortManager."""

    def __init__(self, device: str) -> None:
        self.device = device
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.sock.settimeout(0.1)
        self.port = self.sock.getsockname()[1]
        self.stopping = threading.Event()
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        while not self.stopping.is_set():
            try:
                conn, _ = self.sock.accept()
            except TimeoutError:
                continue
            with conn:
                self._session(conn)

    def _session(self, conn: socket.socket) -> None:
        ser = PtySerial(self.device, baudrate=115200, timeout=0.05)
        lock = threading.Lock()

        class Connection:
            @staticmethod
            def write(data: bytes) -> None:
                with lock:
                    conn.sendall(data)

        manager = serial.rfc2217.PortManager(ser, Connection())
        done = threading.Event()

        def device_to_net() -> None:
            while not done.is_set():
                data = ser.read(ser.in_waiting or 1)
                if data:
                    Connection.write(b"".join(manager.escape(data)))

        pump = threading.Thread(target=device_to_net, daemon=True)
        pump.start()
        conn.settimeout(0.1)
        try:
            while not self.stopping.is_set():
                try:
                    data = conn.recv(1024)
                except TimeoutError:
                    continue
                if not data:
                    break
                ser.write(b"".join(manager.filter(data)))
        except OSError as exc:
            print("RFC 2217 server: session ended:", exc)  # the client went away (or a port error)
        finally:
            done.set()
            pump.join(1)
            ser.close()

    def close(self) -> None:
        self.stopping.set()
        self.thread.join(5)
        self.sock.close()


@pytest.mark.parametrize("protocol", PROTOCOLS)
async def test_rfc2217_url_through_a_real_rfc2217_server(protocol, sim_factory):
    sim = sim_factory(protocol)
    sim.field.put(EPC_A, 1, -52)
    path = await sim.start_pty()
    server = await asyncio.to_thread(Rfc2217Server, path)
    try:
        url = f"rfc2217://127.0.0.1:{server.port}"
        reader = create_reader(protocol, url, poll_interval_s=0.01, reply_timeout_s=2.0)
        rounds = Rounds()
        async with ReaderPoller(reader, backoff_initial_s=0.05, on_round=rounds) as poller:
            await wait_until(lambda: len(rounds.rounds) >= 3, what="rounds over RFC 2217")
            assert rounds.epcs() == {(EPC_A, 1)}
            sim.inject("garbage")
            await wait_until(lambda: poller.status().errors.get("garbage", 0) >= 1, what="garbage counted")
            seen = len(rounds.rounds)
            await wait_until(
                lambda: len(rounds.rounds) > seen + 2 and rounds.epcs() == {(EPC_A, 1)}, what="reads"
            )
        assert not reader.connected
    finally:
        await asyncio.to_thread(server.close)


# Poller logic without I/O ----------------------------------------------------------------------


class FlakyReader(Reader):
    """A driver double for the poller's own logic: fails in scripted ways, then reads one tag."""

    protocol = "flaky"

    def __init__(self, failures: list[BaseException]) -> None:
        super().__init__(ReaderSettings("flaky", "flaky://", poll_interval_s=0.001))
        self.failures = failures
        self.is_connected = False

    @property
    def connected(self) -> bool:
        return self.is_connected

    async def connect(self) -> None:
        self.is_connected = True

    async def inventory(self) -> list[TagRead]:
        if self.failures:
            raise self.failures.pop(0)
        reads = [TagRead(EPC_A, 1, None, time.monotonic())]
        self._round_done(reads)
        return reads

    async def close(self) -> None:
        self.is_connected = False


async def test_poller_survives_a_driver_bug_and_counts_it(caplog):
    reader = FlakyReader([RuntimeError("bug"), RuntimeError("bug"), ReaderTimeout("quiet")])
    rounds = Rounds()
    async with ReaderPoller(reader, backoff_initial_s=0.001, backoff_max_s=0.01, on_round=rounds) as poller:
        await wait_until(lambda: len(rounds.rounds) >= 2, what="rounds after the bug")
    assert poller.status().errors["internal"] == 2
    tracebacks = [r for r in caplog.records if r.exc_info and r.name == "drivers.readers.poller"]
    assert len(tracebacks) == 1  # once per outage


def test_backoff_is_exponential_capped_and_jittered():
    poller = ReaderPoller(
        FlakyReader([]), backoff_initial_s=0.1, backoff_max_s=1.0, jitter=0.5, rng=random.Random(4)
    )
    delays = [poller._failed(ReaderOpenFailed("absent")) for _ in range(12)]
    for k, d in enumerate(delays):
        nominal = min(1.0, 0.1 * 2**k)
        assert nominal * 0.5 <= d <= nominal
    assert len(set(delays)) == len(delays)  # jitter: no two retries at the same delay
    poller._recovered()
    assert poller._failed(ReaderOpenFailed("absent")) <= 0.1  # a new outage starts from the bottom
