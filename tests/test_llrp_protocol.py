"""The LLRP codec (drivers.readers.llrp.protocol): framing, parameters, encoders, with hypothesis."""

from __future__ import annotations

import contextlib

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.readers.llrp import protocol as p
from drivers.readers.llrp.driver import parse_llrp_url

pytestmark = pytest.mark.timeout(120)

messages = st.builds(
    p.Message,
    type=st.integers(0, 1023),
    id=st.integers(0, 2**32 - 1),
    body=st.binary(max_size=300),
    version=st.sampled_from([1, 2]),
)
tag_reports = st.builds(
    p.TagReport,
    epc=st.binary(min_size=2, max_size=62),
    antenna=st.none() | st.integers(0, 65535),
    peak_rssi=st.none() | st.integers(-128, 127),
    first_seen_us=st.none() | st.integers(0, 2**64 - 1),
    seen_count=st.none() | st.integers(0, 65535),
)
vendor = st.builds(p.custom, st.integers(0, 2**32 - 1), st.integers(0, 2**32 - 1), st.binary(max_size=20))
unknown_tlv = st.builds(p.tlv, st.integers(900, 1022), st.binary(max_size=20))


def test_a_known_keepalive_on_the_wire() -> None:
    # version 1, type 62: 0x043E; length 10; id 1
    assert p.keepalive(1) == bytes.fromhex("043E0000000A00000001")
    assert p.LlrpFramer().feed(bytes.fromhex("043E0000000A00000001")) == [p.Message(p.KEEPALIVE, 1, b"")]


@given(st.lists(messages, max_size=8), st.data())
def test_messages_round_trip_through_any_chunking(msgs: list[p.Message], data: st.DataObject) -> None:
    wire = b"".join(m.to_bytes() for m in msgs)
    cuts = sorted(data.draw(st.lists(st.integers(0, len(wire)), max_size=10)))
    framer = p.LlrpFramer()
    out: list[p.Message] = []
    for a, b in zip([0, *cuts], [*cuts, len(wire)], strict=True):
        out += framer.feed(wire[a:b])
    assert out == msgs
    assert framer.pending == 0 and framer.garbage_bytes == 0


@given(st.lists(messages, min_size=1, max_size=4))
def test_truncation_at_every_byte_keeps_the_rest(msgs: list[p.Message]) -> None:
    wire = b"".join(m.to_bytes() for m in msgs)
    ends = []
    pos = 0
    for m in msgs:
        pos += p.HEADER_LEN + len(m.body)
        ends.append(pos)
    for k in range(len(wire) + 1):
        framer = p.LlrpFramer()
        first = framer.feed(wire[:k])
        assert first == msgs[: sum(1 for e in ends if e <= k)]  # only whole messages, nothing invented
        assert first + framer.feed(wire[k:]) == msgs


@given(st.binary(max_size=2000))
@settings(max_examples=300)
def test_arbitrary_bytes_never_raise_and_never_hold_more_than_the_cap(junk: bytes) -> None:
    framer = p.LlrpFramer(max_message=256)
    for i in range(0, len(junk), 97):
        for m in framer.feed(junk[i : i + 97]):
            assert len(m.body) + p.HEADER_LEN <= 256
        assert framer.pending < 256


@given(st.binary(min_size=1, max_size=200).map(lambda b: bytes(x | 0x20 for x in b)), messages)
def test_garbage_before_a_message_is_dropped_and_counted(junk: bytes, msg: p.Message) -> None:
    # Bytes >= 0x20 have a reserved header bit set, so none of them can begin a message.
    framer = p.LlrpFramer()
    assert framer.feed(junk + msg.to_bytes()) == [msg]
    assert framer.garbage_bytes == len(junk) and framer.garbage_runs == 1


@given(st.integers(257, 2**32 - 1), messages.filter(lambda m: len(m.body) < 200), st.integers(1, 64))
def test_an_oversized_message_is_skipped_by_its_length_without_allocating_it(
    length: int, after: p.Message, chunk: int
) -> None:
    framer = p.LlrpFramer(max_message=256)
    header = p.message(p.RO_ACCESS_REPORT, 7, b"")[:2] + length.to_bytes(4, "big") + (7).to_bytes(4, "big")
    assert framer.feed(header) == []
    assert framer.oversized == 1 and framer.pending == 0
    if length < 5000:  # feed the whole refused body (in small chunks), then a good message
        body = b"\x00" * (length - p.HEADER_LEN)
        for i in range(0, len(body), chunk):
            assert framer.feed(body[i : i + chunk]) == []
            assert framer.pending == 0
        assert framer.feed(after.to_bytes()) == [after]


def test_a_four_gigabyte_header_costs_nothing() -> None:
    framer = p.LlrpFramer()
    framer.feed(bytes.fromhex("043D") + b"\xff\xff\xff\xff" + b"\x00\x00\x00\x01")
    assert framer.oversized == 1 and framer.pending == 0
    framer.feed(b"\x00" * 100_000)
    assert framer.pending == 0


@given(
    st.lists(st.one_of(tag_reports, vendor, unknown_tlv), max_size=12),
    st.booleans(),
    st.lists(vendor | unknown_tlv, max_size=2),
)
def test_tag_reports_round_trip_and_vendor_or_unknown_parameters_are_skipped(
    items: list[p.TagReport | bytes], epc_data: bool, inner: list[bytes]
) -> None:
    parts = []
    for item in items:
        if isinstance(item, p.TagReport):
            param = item.to_param(epc_data=epc_data)
            # vendor/unknown parameters inside the TagReportData too (Impinj puts its own there)
            inner_bytes = b"".join(inner)
            parts.append(p.tlv(p.P_TAG_REPORT_DATA, param[4:] + inner_bytes))
        else:
            parts.append(item)
    (msg,) = p.LlrpFramer().feed(p.ro_access_report(5, parts))
    reports, skipped = p.decode_ro_access_report(msg.body)
    want = [i for i in items if isinstance(i, p.TagReport)]
    assert reports == want
    assert skipped == (len(items) - len(want)) + len(want) * len(inner)


def test_epc96_uses_the_tv_and_other_lengths_epcdata() -> None:
    r = p.TagReport(bytes(12), 1)
    assert r.to_param()[4] == 0x80 | p.TV_EPC96
    assert p.TagReport(bytes(16), 1).to_param()[4:6] == p.P_EPC_DATA.to_bytes(2, "big")


@given(st.lists(tag_reports, min_size=1, max_size=5))
def test_truncated_or_corrupt_report_bodies_raise_only_decode_errors(reports: list[p.TagReport]) -> None:
    body = b"".join(r.to_param() for r in reports)
    for k in range(len(body)):
        try:
            got, _ = p.decode_ro_access_report(body[:k])
        except p.LlrpDecodeError:
            continue
        assert got == reports[: len(got)]  # a cut between parameters: the whole ones before it


@given(st.binary(max_size=300))
@settings(max_examples=300)
def test_every_decoder_raises_only_decode_errors_on_garbage(body: bytes) -> None:
    for decode in (
        p.decode_ro_access_report,
        p.decode_status,
        p.decode_capabilities,
        p.decode_reader_event,
        p.decode_add_rospec,
        p.decode_keepalive_period_ms,
        p.decode_rospec_id,
    ):
        with contextlib.suppress(p.LlrpDecodeError):
            decode(body)


def test_an_unknown_tv_parameter_cannot_be_skipped() -> None:
    body = p.tlv(p.P_TAG_REPORT_DATA, p.tv(p.TV_EPC96, bytes(12)) + bytes((0x80 | 99, 0, 0)))
    with pytest.raises(p.LlrpDecodeError, match="unknown TV parameter type 99"):
        p.decode_ro_access_report(body)


@given(
    st.integers(0, 2**32 - 1),
    st.lists(st.integers(0, 65535), min_size=1, max_size=8),
    st.integers(0, 65535),
    st.sampled_from([0, 1]),
)
def test_rospec_round_trip(rid: int, antennas: list[int], n: int, trigger: int) -> None:
    spec = p.ROSpec(rid, tuple(antennas), n, trigger)
    (msg,) = p.LlrpFramer().feed(p.add_rospec(3, spec))
    assert msg.type == p.ADD_ROSPEC and msg.id == 3
    assert p.decode_add_rospec(msg.body) == p.ROSpecInfo(rid, tuple(antennas), n, trigger)


@given(st.integers(0, 65535), st.integers(0, 2**32 - 1), st.integers(0, 2**32 - 1), st.text(max_size=30))
def test_capabilities_round_trip(n: int, manufacturer: int, model: int, firmware: str) -> None:
    caps = p.Capabilities(n, manufacturer, model, firmware)
    extra = p.custom(25882, 1, b"x") + p.tlv(p.P_GENERAL_DEVICE_CAPABILITIES + 1, b"\x00" * 6)
    (msg,) = p.LlrpFramer().feed(p.capabilities_response(9, caps, extra))
    assert msg.type == p.GET_READER_CAPABILITIES_RESPONSE
    assert p.decode_status(msg.body).ok
    assert p.decode_capabilities(msg.body) == caps


@given(st.integers(0, 65535), st.text(max_size=50))
def test_status_round_trip(code: int, text: str) -> None:
    (msg,) = p.LlrpFramer().feed(p.response(p.DELETE_ROSPEC_RESPONSE, 4, code, text))
    assert p.decode_status(msg.body) == p.Status(code, text)


@given(
    st.integers(0, 2**64 - 1),
    st.none() | st.integers(0, 4),
    st.lists(st.tuples(st.integers(0, 65535), st.booleans()), max_size=3),
    st.booleans(),
)
def test_reader_event_round_trip(
    utc: int, attempt: int | None, ants: list[tuple[int, bool]], closed: bool
) -> None:
    events = [p.antenna_event(a, c) for a, c in ants] + [p.custom(1, 2)]
    if attempt is not None:
        events.append(p.connection_attempt_event(attempt))
    if closed:
        events.append(p.connection_close_event())
    (msg,) = p.LlrpFramer().feed(p.reader_event(1, utc, events))
    assert p.decode_reader_event(msg.body) == p.ReaderEvent(utc, attempt, closed, tuple(ants), 1)


@given(st.integers(0, 2**32 - 1))
def test_keepalive_spec_and_rospec_ids_round_trip(value: int) -> None:
    (msg,) = p.LlrpFramer().feed(p.set_reader_config_keepalive(2, value))
    assert p.decode_keepalive_period_ms(msg.body) == value
    (msg,) = p.LlrpFramer().feed(p.rospec_id_message(p.DELETE_ROSPEC, 2, value))
    assert msg.type == p.DELETE_ROSPEC and p.decode_rospec_id(msg.body) == value
    assert p.decode_keepalive_period_ms(b"\x00") is None


@pytest.mark.parametrize(
    ("url", "want"),
    [
        ("tcp://10.0.0.5:5084", ("10.0.0.5", 5084)),
        ("reader-1.local:5085", ("reader-1.local", 5085)),
        ("speedway", ("speedway", 5084)),
        ("tcp://[::1]:5084", ("::1", 5084)),
    ],
)
def test_reader_urls(url: str, want: tuple[str, int]) -> None:
    assert parse_llrp_url(url) == want


@pytest.mark.parametrize(
    "url", ["http://x:5084", "socket://x:5084", "x:0", "x:99999", "", "a b:1", "/dev/ttyUSB0"]
)
def test_bad_reader_urls_say_which_forms_work(url: str) -> None:
    with pytest.raises(ValueError, match=r"tcp://HOST:PORT or HOST:PORT"):
        parse_llrp_url(url)
