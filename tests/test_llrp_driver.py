"""The LLRP driver against the simulated LLRP reader over real TCP on loopback (no mocks)."""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import AsyncIterator, Callable

import pytest

from app.presence import PresenceTracker
from drivers.readers.base import TagRead
from drivers.readers.llrp import protocol as p
from drivers.readers.llrp.driver import LlrpReader, ReaderConfigMismatch, ReaderRefused
from drivers.readers.llrp.simulator import LlrpSimulator
from drivers.readers.poller import ReaderPoller
from drivers.readers.registry import create_reader

pytestmark = pytest.mark.timeout(60)

EPC_A = "3034257BF7194E4000003039"
EPC_B = "3034257BF7194E4000003040"
EPC_C = "3034257BF7194E40000030AA"


@pytest.fixture
async def sim() -> AsyncIterator[LlrpSimulator]:
    s = LlrpSimulator(round_s=0.02, seed=1)
    await s.start_tcp()
    try:
        yield s
    finally:
        await s.stop()


def reader_for(sim: LlrpSimulator, *, antennas: str = "1,2,3", keepalive_s: float = 0.5) -> LlrpReader:
    r = create_reader(
        "llrp", f"tcp://127.0.0.1:{sim.port}", antennas=antennas, keepalive_s=keepalive_s, reply_timeout_s=2.0
    )
    assert isinstance(r, LlrpReader)
    return r


async def until(cond: Callable[[], bool], within_s: float = 10.0) -> None:
    deadline = time.monotonic() + within_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError("condition not met in time")
        await asyncio.sleep(0.01)


class Collector:
    """A poller's reads, gathered as a consumer sees them."""

    def __init__(self) -> None:
        self.reads: list[TagRead] = []
        self.rounds = 0

    def __call__(self, reads: list[TagRead]) -> None:
        self.rounds += 1
        self.reads += reads

    def seen(self, epc: str, antenna: int | None = None) -> bool:
        return any(r.epc == epc and (antenna is None or r.antenna == antenna) for r in self.reads)


def poller_for(reader: LlrpReader, on_round: Callable[[list[TagRead]], object]) -> ReaderPoller:
    return ReaderPoller(reader, backoff_initial_s=0.05, backoff_max_s=0.5, on_round=on_round)


async def test_connects_installs_the_rospec_and_streams_reads_of_several_antennas(sim: LlrpSimulator) -> None:
    sim.field.put(EPC_A, 1, -44)
    sim.field.put(EPC_B, 2, -61)
    sim.field.put(EPC_C, 3)
    got = Collector()
    reader = reader_for(sim)
    async with poller_for(reader, got):
        await until(lambda: got.seen(EPC_A, 1) and got.seen(EPC_B, 2) and got.seen(EPC_C, 3))
    a = next(r for r in got.reads if r.epc == EPC_A)
    assert a.rssi_dbm == -44.0 and a.reader_time is not None and abs(a.reader_time - time.time()) < 60
    assert reader.capabilities is not None and reader.capabilities.max_antennas == 4
    # A fresh reader has no ROSpec: DELETE_ROSPEC 0 was answered with an error, and setup went on.
    assert sim.stats["delete_errors"] == 1 and sim.stats["rospecs_added"] == 1
    assert sim.stats["rospecs_started"] == 1 and sim.stats["keepalive_acks"] >= 0
    assert sim.stats["closes"] == 1  # CLOSE_CONNECTION on shutdown
    st = reader.status()
    assert st.protocol == "llrp" and st.reconnects == 0 and not st.errors, st


async def test_tags_arrive_and_depart_through_presence(sim: LlrpSimulator) -> None:
    presence = PresenceTracker(reads_to_arrive=2, window_s=1.0, lost_timeout_s=0.3)
    events: list[tuple[str, str, int]] = []

    def on_round(reads: list[TagRead]) -> None:
        events.extend((e.kind, e.epc, e.antenna) for e in presence.update(reads))

    async with poller_for(reader_for(sim), on_round):
        sim.field.put(EPC_A, 2)
        await until(lambda: ("arrived", EPC_A, 2) in events)
        sim.field.remove(EPC_A)
        await until(lambda: ("departed", EPC_A, 2) in events)
    assert events == [("arrived", EPC_A, 2), ("departed", EPC_A, 2)]


async def test_keepalives_are_acknowledged(sim: LlrpSimulator) -> None:
    reader = reader_for(sim, keepalive_s=0.1)
    async with poller_for(reader, Collector()):
        await until(lambda: sim.stats["keepalive_acks"] >= 3)
    assert reader.keepalives >= 3 and reader.status().reconnects == 0


@pytest.mark.parametrize("fault", ["drop", "unplug"])
async def test_a_dropped_link_reconnects_and_reinstalls_the_rospec(sim: LlrpSimulator, fault: str) -> None:
    sim.unplug_downtime_s = 0.3
    sim.field.put(EPC_A, 1)
    got = Collector()
    reader = reader_for(sim)
    async with poller_for(reader, got):
        await until(lambda: got.seen(EPC_A))
        sim.handle_control(f"fault {fault}")
        await until(lambda: reader.status().reconnects == 1)
        got.reads.clear()
        await until(lambda: got.seen(EPC_A))  # reads flow again
    assert sim.stats["rospecs_added"] == 2 and sim.stats["rospecs_started"] == 2
    assert sim.stats["delete_errors"] == 1  # only the first: the second DELETE_ROSPEC 0 found one
    st = reader.status()
    assert st.errors.get("unplugged", 0) >= 1 or st.errors.get("open_failed", 0) >= 1, st.errors


@pytest.mark.parametrize("fault", ["stop_keepalives", "half_open"])
async def test_keepalive_silence_is_a_dead_link_within_two_periods(
    sim: LlrpSimulator, fault: str, caplog: pytest.LogCaptureFixture
) -> None:
    period = 0.4
    sim.field.put(EPC_A, 1)
    got = Collector()
    reader = reader_for(sim, keepalive_s=period)
    async with poller_for(reader, got):
        await until(lambda: reader.keepalives >= 1)
        assert sim.handle_control(f"fault {fault}") == "ok"
        await until(lambda: reader.status().reconnects == 1)
        got.reads.clear()
        await until(lambda: got.seen(EPC_A))
    st = reader.status()
    assert st.errors.get("timeout") == 1, st.errors
    assert st.last_error is not None and "no KEEPALIVE" in st.last_error
    # The driver gave up after two periods (plus its tenth of grace), not earlier, not much later.
    silent = float(st.last_error.split(" for ")[1].split(" s ")[0])
    assert 2 * period <= silent <= 4 * period, st.last_error
    assert sim.stats["rospecs_added"] == 2


async def test_a_client_behind_its_reader_waits_longer_for_the_keepalive(sim: LlrpSimulator) -> None:
    """Reports that arrive late (their reader timestamps are old: a queue in between) mean the
    KEEPALIVE may be queued too, so the dead-link verdict is put off by that lag, at most by one
    more `dead_after_s`."""
    period = 0.4
    sim.field.put(EPC_A, 1)
    got = Collector()
    reader = reader_for(sim, keepalive_s=period)
    async with poller_for(reader, got):
        await until(lambda: reader.keepalives >= 1 and len(got.reads) > 5)  # the clocks' offset is known
        sim.report_delay_s = 5.0  # far behind: the cap applies
        sim.inject("stop_keepalives")
        await until(lambda: reader.status().reconnects == 1)
    st = reader.status()
    assert st.last_error is not None and "no KEEPALIVE" in st.last_error
    silent = float(st.last_error.split(" for ")[1].split(" s ")[0])
    assert 2 * reader.dead_after_s - 0.1 <= silent <= 2 * reader.dead_after_s + 1.5, st.last_error


async def test_a_second_client_is_refused_with_a_clear_message_and_retried(sim: LlrpSimulator) -> None:
    first = reader_for(sim)
    await first.connect()
    second = reader_for(sim)
    with pytest.raises(ReaderRefused, match="a client is already connected"):
        await second.connect()
    assert second.status().errors == {"refused": 1} and not second.connected
    got = Collector()
    sim.field.put(EPC_A, 1)
    async with poller_for(second, got) as poller:
        await until(lambda: poller.status().errors.get("refused", 0) >= 2)  # retried with backoff
        assert "another rfid-pose" in (poller.status().last_error or "")
        await first.close()
        await until(lambda: got.seen(EPC_A))  # once the other client leaves, it gets in
    assert poller.status().connected is False  # stopped


async def test_a_busy_reader_fault_refuses_the_next_attempts(sim: LlrpSimulator) -> None:
    assert sim.handle_control("fault busy 2") == "ok"
    got = Collector()
    sim.field.put(EPC_B, 1)
    reader = reader_for(sim)
    async with poller_for(reader, got):
        await until(lambda: got.seen(EPC_B))
    assert reader.status().errors == {"refused": 2} and sim.stats["refused"] == 2


async def test_garbage_frames_are_counted_and_survived(sim: LlrpSimulator) -> None:
    sim.field.put(EPC_A, 1)
    got = Collector()
    reader = reader_for(sim)
    async with poller_for(reader, got) as poller:
        await until(lambda: got.seen(EPC_A))
        sim.handle_control("fault garbage 3")
        await until(lambda: poller.status().errors.get("bad_frame", 0) == 3)
        got.reads.clear()
        await until(lambda: got.seen(EPC_A))
    assert reader.status().reconnects == 0


async def test_raw_line_noise_is_counted_and_framing_recovers(sim: LlrpSimulator) -> None:
    sim.field.put(EPC_A, 1)
    got = Collector()
    reader = reader_for(sim)
    async with poller_for(reader, got) as poller:
        await until(lambda: got.seen(EPC_A))
        assert sim.session is not None
        sim.session.send(b"\xff\xfe noise \xe0" * 3)  # no byte of it can start an LLRP header
        await until(lambda: poller.status().errors.get("garbage", 0) >= 1)
        got.reads.clear()
        await until(lambda: got.seen(EPC_A))
    assert reader.status().reconnects == 0


async def test_a_report_for_an_antenna_that_does_not_exist_is_counted(
    sim: LlrpSimulator, caplog: pytest.LogCaptureFixture
) -> None:
    sim.field.put(EPC_A, 1)
    got = Collector()
    reader = reader_for(sim)
    with caplog.at_level(logging.WARNING, logger="drivers.readers.llrp.driver"):
        async with poller_for(reader, got) as poller:
            await until(lambda: got.seen(EPC_A))
            sim.handle_control("fault unknown_antenna 2")
            await until(lambda: poller.status().errors.get("unknown_antenna", 0) == 2)
    assert all(r.antenna == 1 and r.epc == EPC_A for r in got.reads)
    assert sum("report for antenna 5" in r.getMessage() for r in caplog.records) == 1  # logged once


async def test_antennas_the_reader_lacks_are_one_clear_error(sim: LlrpSimulator) -> None:
    reader = reader_for(sim, antennas="1,6")
    with pytest.raises(
        ReaderConfigMismatch, match=r"RFID_POSE_READER__ANTENNAS asks for antenna\(s\) 6 .* has 4"
    ):
        await reader.connect()
    assert not reader.connected and reader.status().errors == {"config": 1}
    await until(lambda: sim.session is None)  # the link was released for other clients
    assert sim.stats["closes"] == 1  # politely: CLOSE_CONNECTION


async def test_nothing_listening_is_open_failed(sim: LlrpSimulator) -> None:
    port = sim.port
    await sim.stop()
    reader = create_reader("llrp", f"127.0.0.1:{port}", reply_timeout_s=1.0)
    with pytest.raises(Exception, match=r"cannot connect to 127\.0\.0\.1"):
        await reader.connect()
    assert reader.status().errors == {"open_failed": 1}


async def test_a_listener_that_is_not_an_llrp_reader_times_out_clearly() -> None:
    async def silent(r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
        await r.read()
        w.close()

    server = await asyncio.start_server(silent, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    try:
        reader = create_reader("llrp", f"127.0.0.1:{port}", reply_timeout_s=0.3)
        with pytest.raises(Exception, match="no ConnectionAttemptEvent"):
            await reader.connect()
        assert reader.status().errors == {"timeout": 1}
    finally:
        server.close()


async def test_vendor_messages_and_unsolicited_errors_do_not_break_the_stream(sim: LlrpSimulator) -> None:
    sim.field.put(EPC_A, 1)
    got = Collector()
    reader = reader_for(sim)
    async with poller_for(reader, got) as poller:
        await until(lambda: got.seen(EPC_A))
        assert sim.session is not None
        sim.session.send(p.message(p.CUSTOM_MESSAGE, 1, b"\x00\x00\x65\x1a\x05rest"))
        sim.session.send(p.message(p.ERROR_MESSAGE, 2, p.llrp_status(p.R_DEVICE_ERROR, "overheated")))
        await until(lambda: poller.status().errors.get("error_reply", 0) == 1)
        got.reads.clear()
        await until(lambda: got.seen(EPC_A))
    assert reader.status().reconnects == 0


async def test_the_poller_calls_a_streaming_reader_back_to_back() -> None:
    """A streaming reader paces itself (inventory() waits for reads), so the poller does not wait
    its poll interval between rounds: each read reaches the consumer as soon as it is returned."""
    from drivers.readers.base import Reader, ReaderSettings

    class Pushing(Reader):
        protocol = "test"
        streaming = True
        calls = 0

        async def connect(self) -> None:
            self._connects += 1

        async def inventory(self) -> list[TagRead]:
            Pushing.calls += 1
            await asyncio.sleep(0.001)  # "a report arrived"
            read = TagRead(EPC_A, 1, None, time.monotonic())
            self._round_done([read])
            return [read]

        @property
        def connected(self) -> bool:
            return True

        async def close(self) -> None:
            pass

    got = Collector()
    reader = Pushing(ReaderSettings("test", "x", poll_interval_s=30.0))
    async with ReaderPoller(reader, on_round=got):
        await until(lambda: got.rounds >= 20)  # with a 30 s poll interval, 20 rounds = no pacing
    assert len(got.reads) >= 20


async def test_antenna_zero_reads_every_antenna_the_reader_has(sim: LlrpSimulator) -> None:
    sim.field.put(EPC_A, 1)
    sim.field.put(EPC_B, 4)
    got = Collector()
    reader = reader_for(sim, antennas="0")
    async with poller_for(reader, got) as poller:
        await until(lambda: got.seen(EPC_A, 1) and got.seen(EPC_B, 4))
        assert sim.rospecs[1].antennas == (0,)  # the AISpec says "all"
        sim.handle_control("fault unknown_antenna")  # antenna 5: beyond the reader's 4
        await until(lambda: poller.status().errors.get("unknown_antenna", 0) == 1)
    assert {r.antenna for r in got.reads} == {1, 4}


async def test_a_four_gigabyte_length_is_refused_and_the_watchdog_restores_the_stream(
    sim: LlrpSimulator,
) -> None:
    """The refused message's bytes are skipped as they come (nothing is allocated), which swallows
    the stream after it too; the missing keepalives then reconnect, and reads come back."""
    sim.field.put(EPC_A, 1)
    got = Collector()
    reader = reader_for(sim, keepalive_s=0.3)
    async with poller_for(reader, got) as poller:
        await until(lambda: got.seen(EPC_A))
        assert sim.session is not None
        sim.session.send(bytes.fromhex("043D") + b"\xff\xff\xff\xff" + b"\x00\x00\x00\x09")
        await until(lambda: reader.status().reconnects == 1)
        got.reads.clear()
        await until(lambda: got.seen(EPC_A))
        st = poller.status()
    assert st.errors.get("oversized") == 1 and st.errors.get("timeout") == 1, st.errors


async def test_a_reader_that_accepts_but_never_answers_is_a_clear_timeout(sim: LlrpSimulator) -> None:
    assert sim.handle_control("fault half_open") == "ok"  # nobody connected: the next connection
    sim.field.put(EPC_A, 1)
    got = Collector()
    reader = create_reader("llrp", f"127.0.0.1:{sim.port}", reply_timeout_s=0.3, keepalive_s=0.5)
    async with poller_for(reader, got) as poller:
        await until(lambda: got.seen(EPC_A))  # the second attempt gets a working session
        st = poller.status()
    assert st.errors.get("timeout") == 1, st.errors
    assert sim.stats["applied_half_open"] == 1
