"""LLRP 1.0.1 / 1.1 binary codec, sans I/O (SPEC §13): framing, the parameters a client and a
simulated reader need, and encoders for both directions.

Message header (10 bytes): 3 reserved bits, 3-bit version, 10-bit type, u32 length (header
included), u32 message id. Parameters are TLV (6 reserved bits, 10-bit type, u16 length including
the 4-byte header) or TV (1 bit set, 7-bit type, a value whose size the type fixes).

`LlrpFramer.feed(bytes)` returns whole `Message`s and keeps the rest. A header that cannot be one
(reserved bits set, unknown version, length under 10) is line noise: bytes are dropped one at a
time until a plausible header appears (LLRP has no sync marker). A plausible header announcing
more than `max_message` bytes is refused without allocating: its bytes are skipped as they arrive,
so framing stays in step. Inside messages, TLV parameters this module does not know (vendor
`Custom` parameters, type 1023, and newer standard ones) are skipped by their length; an unknown TV
parameter cannot be skipped (its size is not on the wire), so it ends the decoding of the
parameter that holds it with `LlrpDecodeError`.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass

PORT = 5084
VERSION = 1  # LLRP 1.0.1; 2 (LLRP 1.1) is accepted on input
HEADER_LEN = 10
MAX_MESSAGE_BYTES = 1 << 20  # 1 MiB: some 25,000 tag reports; a longer message is refused

# Message types ----------------------------------------------------------------------------------------
GET_READER_CAPABILITIES = 1
SET_READER_CONFIG = 3
CLOSE_CONNECTION_RESPONSE = 4
GET_READER_CAPABILITIES_RESPONSE = 11
SET_READER_CONFIG_RESPONSE = 13
CLOSE_CONNECTION = 14
ADD_ROSPEC = 20
DELETE_ROSPEC = 21
START_ROSPEC = 22
STOP_ROSPEC = 23
ENABLE_ROSPEC = 24
DISABLE_ROSPEC = 25
ADD_ROSPEC_RESPONSE = 30
DELETE_ROSPEC_RESPONSE = 31
START_ROSPEC_RESPONSE = 32
STOP_ROSPEC_RESPONSE = 33
ENABLE_ROSPEC_RESPONSE = 34
DISABLE_ROSPEC_RESPONSE = 35
RO_ACCESS_REPORT = 61
KEEPALIVE = 62
READER_EVENT_NOTIFICATION = 63
ENABLE_EVENTS_AND_REPORTS = 64
KEEPALIVE_ACK = 72
ERROR_MESSAGE = 100
CUSTOM_MESSAGE = 1023

# The response type of each request a client sends.
RESPONSE_OF = {
    GET_READER_CAPABILITIES: GET_READER_CAPABILITIES_RESPONSE,
    SET_READER_CONFIG: SET_READER_CONFIG_RESPONSE,
    CLOSE_CONNECTION: CLOSE_CONNECTION_RESPONSE,
    ADD_ROSPEC: ADD_ROSPEC_RESPONSE,
    DELETE_ROSPEC: DELETE_ROSPEC_RESPONSE,
    START_ROSPEC: START_ROSPEC_RESPONSE,
    STOP_ROSPEC: STOP_ROSPEC_RESPONSE,
    ENABLE_ROSPEC: ENABLE_ROSPEC_RESPONSE,
    DISABLE_ROSPEC: DISABLE_ROSPEC_RESPONSE,
}
MESSAGE_NAMES = {
    GET_READER_CAPABILITIES: "GET_READER_CAPABILITIES",
    SET_READER_CONFIG: "SET_READER_CONFIG",
    CLOSE_CONNECTION: "CLOSE_CONNECTION",
    ADD_ROSPEC: "ADD_ROSPEC",
    DELETE_ROSPEC: "DELETE_ROSPEC",
    START_ROSPEC: "START_ROSPEC",
    STOP_ROSPEC: "STOP_ROSPEC",
    ENABLE_ROSPEC: "ENABLE_ROSPEC",
    DISABLE_ROSPEC: "DISABLE_ROSPEC",
    RO_ACCESS_REPORT: "RO_ACCESS_REPORT",
    KEEPALIVE: "KEEPALIVE",
    KEEPALIVE_ACK: "KEEPALIVE_ACK",
    READER_EVENT_NOTIFICATION: "READER_EVENT_NOTIFICATION",
    ENABLE_EVENTS_AND_REPORTS: "ENABLE_EVENTS_AND_REPORTS",
    ERROR_MESSAGE: "ERROR_MESSAGE",
    CUSTOM_MESSAGE: "CUSTOM_MESSAGE",
}

# Parameter types --------------------------------------------------------------------------------------
TV_ANTENNA_ID = 1
TV_FIRST_SEEN_UTC = 2
TV_PEAK_RSSI = 6
TV_TAG_SEEN_COUNT = 8
TV_EPC96 = 13
# Value sizes of the TV parameters (LLRP 1.0.1 §16.2 plus 1.1's XPC words); others cannot be skipped.
TV_SIZES = {1: 2, 2: 8, 3: 8, 4: 8, 5: 8, 6: 1, 7: 2, 8: 2, 9: 4, 10: 2, 11: 2, 12: 2, 13: 12,
            14: 2, 15: 2, 16: 4, 17: 2, 18: 4, 19: 2, 20: 2}  # fmt: skip

P_UTC_TIMESTAMP = 128
P_GENERAL_DEVICE_CAPABILITIES = 137
P_ROSPEC = 177
P_RO_BOUNDARY_SPEC = 178
P_ROSPEC_START_TRIGGER = 179
P_ROSPEC_STOP_TRIGGER = 182
P_AISPEC = 183
P_AISPEC_STOP_TRIGGER = 184
P_INVENTORY_PARAMETER_SPEC = 186
P_KEEPALIVE_SPEC = 220
P_RO_REPORT_SPEC = 237
P_TAG_REPORT_CONTENT_SELECTOR = 238
P_TAG_REPORT_DATA = 240
P_EPC_DATA = 241
P_READER_EVENT_NOTIFICATION_DATA = 246
P_ANTENNA_EVENT = 255
P_CONNECTION_ATTEMPT_EVENT = 256
P_CONNECTION_CLOSE_EVENT = 257
P_LLRP_STATUS = 287
P_CUSTOM = 1023

# ConnectionAttemptEvent status (LLRP 1.0.1 §13.2.6.8)
CONNECTION_SUCCESS = 0
CONNECTION_NAMES = {
    0: "success",
    1: "failed, a reader-initiated connection already exists",
    2: "failed, a client is already connected",
    3: "failed for a reason other than an existing connection",
    4: "another connection attempted",
}

# LLRPStatus codes (the ones this package produces or names; any u16 decodes)
M_SUCCESS = 0
M_PARAMETER_ERROR = 100
M_UNSUPPORTED_MESSAGE = 109
A_INVALID = 400
R_DEVICE_ERROR = 500

# TagReportContentSelector flags (bit 15 first): ROSpecID, SpecIndex, InventoryParameterSpecID,
# AntennaID, ChannelIndex, PeakRSSI, FirstSeenTimestamp, LastSeenTimestamp, TagSeenCount, AccessSpecID.
SELECT_ANTENNA_ID = 1 << 12
SELECT_PEAK_RSSI = 1 << 10
SELECT_FIRST_SEEN = 1 << 9
SELECT_TAG_SEEN_COUNT = 1 << 7

_HEADER = struct.Struct(">HII")
_TLV = struct.Struct(">HH")
_U16 = struct.Struct(">H")
_U32 = struct.Struct(">I")
_U64 = struct.Struct(">Q")


class LlrpDecodeError(ValueError):
    """A message or parameter that does not decode: overrunning lengths, a missing field, an
    unknown TV parameter."""


@dataclass(frozen=True, slots=True)
class Message:
    type: int
    id: int
    body: bytes  # after the header
    version: int = VERSION

    @property
    def name(self) -> str:
        return MESSAGE_NAMES.get(self.type, f"type {self.type}")

    def to_bytes(self) -> bytes:
        return message(self.type, self.id, self.body, self.version)


class LlrpFramer:
    """Bytes in, whole messages out; a partial message is kept for the next `feed`."""

    def __init__(self, max_message: int = MAX_MESSAGE_BYTES) -> None:
        if max_message < HEADER_LEN:
            raise ValueError(f"max_message must be at least {HEADER_LEN}")
        self.max_message = max_message
        self._buf = bytearray()
        self._skip = 0  # bytes of a refused (oversized) message still to drop
        self._in_garbage = False
        self.garbage_runs = 0  # stretches of bytes that were no header
        self.garbage_bytes = 0
        self.oversized = 0  # messages refused for their length

    @property
    def pending(self) -> int:
        """Bytes held for an incomplete message (never more than `max_message`)."""
        return len(self._buf)

    def feed(self, data: bytes | bytearray | memoryview) -> list[Message]:
        buf = self._buf
        pos = 0
        if self._skip:
            n = min(self._skip, len(data))
            self._skip -= n
            data = data[n:]
        buf += data
        out: list[Message] = []
        end = len(buf)
        while end - pos >= HEADER_LEN:
            word, length, mid = _HEADER.unpack_from(buf, pos)
            version = (word >> 10) & 7
            if word >> 13 or not 1 <= version <= 2 or length < HEADER_LEN:
                if not self._in_garbage:
                    self._in_garbage = True
                    self.garbage_runs += 1
                self.garbage_bytes += 1
                pos += 1
                continue
            self._in_garbage = False
            if length > self.max_message:
                self.oversized += 1
                take = min(length, end - pos)
                pos += take
                self._skip = length - take
                continue
            if end - pos < length:
                break
            out.append(Message(word & 0x3FF, mid, bytes(buf[pos + HEADER_LEN : pos + length]), version))
            pos += length
        del buf[:pos]
        return out


# Encoding ---------------------------------------------------------------------------------------------


def message(msg_type: int, msg_id: int, body: bytes = b"", version: int = VERSION) -> bytes:
    return _HEADER.pack((version << 10) | msg_type, HEADER_LEN + len(body), msg_id & 0xFFFFFFFF) + body


def message_type_of(data: bytes) -> int:
    """The type of an encoded message, from its first two bytes."""
    return ((data[0] << 8) | data[1]) & 0x3FF


def tlv(param_type: int, value: bytes = b"") -> bytes:
    return _TLV.pack(param_type, 4 + len(value)) + value


def tv(param_type: int, value: bytes) -> bytes:
    return bytes((0x80 | param_type,)) + value


def utf8v(text: str) -> bytes:
    raw = text.encode("utf-8")
    return _U16.pack(len(raw)) + raw


def custom(vendor: int, subtype: int, data: bytes = b"") -> bytes:
    """A vendor parameter (type 1023): what Impinj, Zebra and others add to reports and messages."""
    return tlv(P_CUSTOM, struct.pack(">II", vendor, subtype) + data)


def llrp_status(code: int = M_SUCCESS, description: str = "") -> bytes:
    return tlv(P_LLRP_STATUS, _U16.pack(code) + utf8v(description))


def get_reader_capabilities(msg_id: int, requested: int = 0) -> bytes:
    """`requested`: 0 all, 1 general device capabilities."""
    return message(GET_READER_CAPABILITIES, msg_id, bytes((requested,)))


def rospec_id_message(msg_type: int, msg_id: int, rospec_id: int) -> bytes:
    """DELETE/START/STOP/ENABLE/DISABLE_ROSPEC (0 = all ROSpecs)."""
    return message(msg_type, msg_id, _U32.pack(rospec_id))


def set_reader_config_keepalive(msg_id: int, period_ms: int) -> bytes:
    """SET_READER_CONFIG asking for a periodic KEEPALIVE every `period_ms` (0 turns them off)."""
    spec = tlv(P_KEEPALIVE_SPEC, bytes((1 if period_ms else 0,)) + _U32.pack(period_ms))
    return message(SET_READER_CONFIG, msg_id, b"\x00" + spec)


def keepalive(msg_id: int) -> bytes:
    return message(KEEPALIVE, msg_id)


def keepalive_ack(msg_id: int) -> bytes:
    return message(KEEPALIVE_ACK, msg_id)


def close_connection(msg_id: int) -> bytes:
    return message(CLOSE_CONNECTION, msg_id)


def enable_events_and_reports(msg_id: int) -> bytes:
    return message(ENABLE_EVENTS_AND_REPORTS, msg_id)


@dataclass(frozen=True)
class ROSpec:
    """The one inventory ROSpec the driver installs: started by START_ROSPEC only (null start
    trigger), never stopping by itself (null stop triggers), reporting every `report_every` tags."""

    rospec_id: int = 1
    antennas: tuple[int, ...] = (0,)  # LLRP AntennaIDs, 1-based; (0,) = all antennas
    report_every: int = 1  # ROReportSpec N: a report after this many tags (0: at the ROSpec's end)
    start_trigger: int = 0  # 0 null (START_ROSPEC starts it), 1 immediate
    content: int = SELECT_ANTENNA_ID | SELECT_PEAK_RSSI | SELECT_FIRST_SEEN | SELECT_TAG_SEEN_COUNT

    def to_param(self) -> bytes:
        boundary = tlv(
            P_RO_BOUNDARY_SPEC,
            tlv(P_ROSPEC_START_TRIGGER, bytes((self.start_trigger,)))
            + tlv(P_ROSPEC_STOP_TRIGGER, b"\x00" + _U32.pack(0)),
        )
        ants = _U16.pack(len(self.antennas)) + b"".join(_U16.pack(a) for a in self.antennas)
        aispec = tlv(
            P_AISPEC,
            ants
            + tlv(P_AISPEC_STOP_TRIGGER, b"\x00" + _U32.pack(0))
            + tlv(P_INVENTORY_PARAMETER_SPEC, _U16.pack(1) + b"\x01"),  # protocol 1: EPC C1G2
        )
        report = tlv(
            P_RO_REPORT_SPEC,
            b"\x02"
            + _U16.pack(self.report_every)
            + tlv(P_TAG_REPORT_CONTENT_SELECTOR, _U16.pack(self.content)),
        )
        return tlv(P_ROSPEC, _U32.pack(self.rospec_id) + b"\x00\x00" + boundary + aispec + report)


def add_rospec(msg_id: int, spec: ROSpec) -> bytes:
    return message(ADD_ROSPEC, msg_id, spec.to_param())


@dataclass(frozen=True, slots=True)
class TagReport:
    """One TagReportData: the tag's EPC and what the TagReportContentSelector asked for."""

    epc: bytes
    antenna: int | None = None  # LLRP AntennaID (1-based)
    peak_rssi: int | None = None  # dBm
    first_seen_us: int | None = None  # FirstSeenTimestampUTC, microseconds since the Unix epoch
    seen_count: int | None = None

    def to_param(self, *, epc_data: bool = False) -> bytes:
        """`epc_data` forces the EPCData TLV; otherwise 96-bit EPCs travel as the EPC-96 TV."""
        if len(self.epc) == 12 and not epc_data:
            parts = [tv(TV_EPC96, self.epc)]
        else:
            parts = [tlv(P_EPC_DATA, _U16.pack(len(self.epc) * 8) + self.epc)]
        if self.antenna is not None:
            parts.append(tv(TV_ANTENNA_ID, _U16.pack(self.antenna)))
        if self.peak_rssi is not None:
            parts.append(tv(TV_PEAK_RSSI, struct.pack(">b", self.peak_rssi)))
        if self.first_seen_us is not None:
            parts.append(tv(TV_FIRST_SEEN_UTC, _U64.pack(self.first_seen_us)))
        if self.seen_count is not None:
            parts.append(tv(TV_TAG_SEEN_COUNT, _U16.pack(self.seen_count)))
        return tlv(P_TAG_REPORT_DATA, b"".join(parts))


def ro_access_report(msg_id: int, reports: Iterable[TagReport | bytes]) -> bytes:
    """An RO_ACCESS_REPORT; items that are bytes go in as they are (vendor parameters, tests)."""
    return message(
        RO_ACCESS_REPORT, msg_id, b"".join(r if isinstance(r, bytes) else r.to_param() for r in reports)
    )


def reader_event(msg_id: int, utc_us: int, events: Sequence[bytes]) -> bytes:
    data = tlv(P_UTC_TIMESTAMP, _U64.pack(utc_us)) + b"".join(events)
    return message(READER_EVENT_NOTIFICATION, msg_id, tlv(P_READER_EVENT_NOTIFICATION_DATA, data))


def connection_attempt_event(status: int) -> bytes:
    return tlv(P_CONNECTION_ATTEMPT_EVENT, _U16.pack(status))


def antenna_event(antenna: int, connected: bool) -> bytes:
    return tlv(P_ANTENNA_EVENT, bytes((int(connected),)) + _U16.pack(antenna))


def connection_close_event() -> bytes:
    return tlv(P_CONNECTION_CLOSE_EVENT)


def response(
    msg_type: int, msg_id: int, code: int = M_SUCCESS, description: str = "", extra: bytes = b""
) -> bytes:
    """A response carrying an LLRPStatus (and `extra` parameters after it)."""
    return message(msg_type, msg_id, llrp_status(code, description) + extra)


@dataclass(frozen=True, slots=True)
class Capabilities:
    """The parts of GET_READER_CAPABILITIES_RESPONSE's GeneralDeviceCapabilities the driver uses."""

    max_antennas: int
    manufacturer: int = 0  # IANA private enterprise number (Impinj 25882, Zebra 10642)
    model: int = 0
    firmware: str = ""

    def to_param(self) -> bytes:
        return tlv(
            P_GENERAL_DEVICE_CAPABILITIES,
            _U16.pack(self.max_antennas)
            + _U16.pack(0x4000)  # HasUTCClockCapability
            + struct.pack(">II", self.manufacturer, self.model)
            + utf8v(self.firmware),
        )


def capabilities_response(msg_id: int, caps: Capabilities, extra: bytes = b"") -> bytes:
    return response(GET_READER_CAPABILITIES_RESPONSE, msg_id, extra=caps.to_param() + extra)


# Decoding ---------------------------------------------------------------------------------------------


def iter_params(data: bytes, pos: int = 0, end: int | None = None) -> Iterator[tuple[int, int, int]]:
    """(type, value start, parameter end) of each parameter in data[pos:end]; TV types come out as
    their 7-bit type, TLV types as their 10-bit type (they do not overlap: TLV types start at 128)."""
    end = len(data) if end is None else end
    while pos < end:
        first = data[pos]
        if first & 0x80:
            ptype = first & 0x7F
            size = TV_SIZES.get(ptype)
            if size is None:
                raise LlrpDecodeError(f"unknown TV parameter type {ptype} at byte {pos}: cannot skip it")
            nxt = pos + 1 + size
            if nxt > end:
                raise LlrpDecodeError(f"TV parameter {ptype} overruns its container")
            yield ptype, pos + 1, nxt
        else:
            if end - pos < 4:
                raise LlrpDecodeError(f"truncated parameter header at byte {pos}")
            word, length = _TLV.unpack_from(data, pos)
            nxt = pos + length
            if length < 4 or nxt > end:
                raise LlrpDecodeError(f"parameter {word & 0x3FF} length {length} overruns its container")
            yield word & 0x3FF, pos + 4, nxt
        pos = nxt


def _u16(data: bytes, pos: int, end: int) -> int:
    if pos + 2 > end:
        raise LlrpDecodeError("field overruns its parameter")
    return int(_U16.unpack_from(data, pos)[0])


def _u32(data: bytes, pos: int, end: int) -> int:
    if pos + 4 > end:
        raise LlrpDecodeError("field overruns its parameter")
    return int(_U32.unpack_from(data, pos)[0])


def _utf8v(data: bytes, pos: int, end: int) -> tuple[str, int]:
    n = _u16(data, pos, end)
    if pos + 2 + n > end:
        raise LlrpDecodeError("string overruns its parameter")
    return data[pos + 2 : pos + 2 + n].decode("utf-8", "replace"), pos + 2 + n


@dataclass(frozen=True, slots=True)
class Status:
    code: int
    description: str = ""

    @property
    def ok(self) -> bool:
        return self.code == M_SUCCESS

    def __str__(self) -> str:
        return f"status {self.code}" + (f" ({self.description})" if self.description else "")


def decode_status(body: bytes) -> Status:
    """The LLRPStatus of a response or an ERROR_MESSAGE."""
    for ptype, start, end in iter_params(body):
        if ptype == P_LLRP_STATUS:
            code = _u16(body, start, end)
            text, _ = _utf8v(body, start + 2, end)
            return Status(code, text)
    raise LlrpDecodeError("no LLRPStatus parameter")


def decode_capabilities(body: bytes) -> Capabilities:
    for ptype, start, end in iter_params(body):
        if ptype == P_GENERAL_DEVICE_CAPABILITIES:
            if start + 12 > end:
                raise LlrpDecodeError("GeneralDeviceCapabilities too short")
            max_ant, _flags, manufacturer, model = struct.unpack_from(">HHII", body, start)
            firmware, _ = _utf8v(body, start + 12, end)
            return Capabilities(max_ant, manufacturer, model, firmware)
    raise LlrpDecodeError("no GeneralDeviceCapabilities parameter")


@dataclass(frozen=True, slots=True)
class ReaderEvent:
    """What a READER_EVENT_NOTIFICATION says that a client acts on."""

    utc_us: int | None = None
    connection_attempt: int | None = None  # ConnectionAttemptEvent status
    connection_closed: bool = False
    antenna_events: tuple[tuple[int, bool], ...] = ()  # (antenna, connected)
    other: int = 0  # events this module does not decode (ROSpec, GPI, hopping, vendor…)


def decode_reader_event(body: bytes) -> ReaderEvent:
    for ptype, start, end in iter_params(body):
        if ptype != P_READER_EVENT_NOTIFICATION_DATA:
            continue
        utc = attempt = None
        closed = False
        ants: list[tuple[int, bool]] = []
        other = 0
        for etype, s, e in iter_params(body, start, end):
            if etype == P_UTC_TIMESTAMP:
                if s + 8 > e:
                    raise LlrpDecodeError("UTCTimestamp too short")
                utc = int(_U64.unpack_from(body, s)[0])
            elif etype == P_CONNECTION_ATTEMPT_EVENT:
                attempt = _u16(body, s, e)
            elif etype == P_CONNECTION_CLOSE_EVENT:
                closed = True
            elif etype == P_ANTENNA_EVENT:
                if s + 3 > e:
                    raise LlrpDecodeError("AntennaEvent too short")
                ants.append((_u16(body, s + 1, e), bool(body[s])))
            else:
                other += 1
        return ReaderEvent(utc, attempt, closed, tuple(ants), other)
    raise LlrpDecodeError("no ReaderEventNotificationData parameter")


def decode_ro_access_report(body: bytes) -> tuple[list[TagReport], int]:
    """The TagReportData of an RO_ACCESS_REPORT and the number of parameters skipped (vendor and
    unknown TLVs, survey data, TVs not asked for). Raises LlrpDecodeError when the report is
    malformed; reports decoded before the fault are then lost with it (the frame is counted as
    bad, not half-used).

    This is the driver's hot path (one call per tag read with N = 1), so it walks the parameters
    inline instead of through `iter_params`; the checks are the same."""
    out: list[TagReport] = []
    skipped = 0
    n = len(body)
    pos = 0
    tlv_at, u64_at, sizes = _TLV.unpack_from, _U64.unpack_from, TV_SIZES
    while pos < n:
        if body[pos] & 0x80:
            size = sizes.get(body[pos] & 0x7F)
            if size is None:
                raise LlrpDecodeError(
                    f"unknown TV parameter type {body[pos] & 0x7F} at byte {pos}: cannot skip it"
                )
            pos += 1 + size
            if pos > n:
                raise LlrpDecodeError("TV parameter overruns the report")
            skipped += 1
            continue
        if n - pos < 4:
            raise LlrpDecodeError(f"truncated parameter header at byte {pos}")
        word, length = tlv_at(body, pos)
        end = pos + length
        if length < 4 or end > n:
            raise LlrpDecodeError(f"parameter {word & 0x3FF} length {length} overruns the report")
        if word & 0x3FF != P_TAG_REPORT_DATA:
            skipped += 1
            pos = end
            continue
        epc: bytes | None = None
        antenna = rssi = first = count = None
        i = pos + 4
        while i < end:
            b = body[i]
            if b & 0x80:
                t = b & 0x7F
                size = sizes.get(t)
                if size is None:
                    raise LlrpDecodeError(f"unknown TV parameter type {t} at byte {i}: cannot skip it")
                nxt = i + 1 + size
                if nxt > end:
                    raise LlrpDecodeError(f"TV parameter {t} overruns its TagReportData")
                if t == TV_EPC96:
                    epc = body[i + 1 : nxt]
                elif t == TV_ANTENNA_ID:
                    antenna = (body[i + 1] << 8) | body[i + 2]
                elif t == TV_PEAK_RSSI:
                    rssi = body[i + 1] - 256 if body[i + 1] > 127 else body[i + 1]
                elif t == TV_FIRST_SEEN_UTC:
                    first = u64_at(body, i + 1)[0]
                elif t == TV_TAG_SEEN_COUNT:
                    count = (body[i + 1] << 8) | body[i + 2]
                else:
                    skipped += 1
            else:
                if end - i < 4:
                    raise LlrpDecodeError(f"truncated parameter header at byte {i}")
                w, ln = tlv_at(body, i)
                nxt = i + ln
                if ln < 4 or nxt > end:
                    raise LlrpDecodeError(f"parameter {w & 0x3FF} length {ln} overruns its TagReportData")
                if w & 0x3FF == P_EPC_DATA:
                    bits = _u16(body, i + 4, nxt)
                    nbytes = (bits + 7) // 8
                    if i + 6 + nbytes > nxt:
                        raise LlrpDecodeError("EPCData shorter than its bit count")
                    epc = body[i + 6 : i + 6 + nbytes]
                else:
                    skipped += 1
            i = nxt
        if epc is None:
            raise LlrpDecodeError("TagReportData without an EPC")
        out.append(TagReport(epc, antenna, rssi, first, count))
        pos = end
    return out, skipped


@dataclass(frozen=True)
class ROSpecInfo:
    """What a simulated reader needs from an ADD_ROSPEC."""

    rospec_id: int
    antennas: tuple[int, ...]
    report_every: int
    start_trigger: int


def decode_add_rospec(body: bytes) -> ROSpecInfo:
    for ptype, start, end in iter_params(body):
        if ptype != P_ROSPEC:
            continue
        rospec_id = _u32(body, start, end)
        antennas: list[int] = []
        report_every, trigger = 0, 0
        for t, s, e in iter_params(body, start + 6, end):
            if t == P_RO_BOUNDARY_SPEC:
                for t2, s2, e2 in iter_params(body, s, e):
                    if t2 == P_ROSPEC_START_TRIGGER and s2 < e2:
                        trigger = body[s2]
            elif t == P_AISPEC:
                n = _u16(body, s, e)
                if s + 2 + 2 * n > e:
                    raise LlrpDecodeError("AISpec antenna list overruns")
                antennas += [_u16(body, s + 2 + 2 * i, e) for i in range(n)]
            elif t == P_RO_REPORT_SPEC:
                report_every = _u16(body, s + 1, e)
        if not antennas:
            raise LlrpDecodeError("ROSpec without an AISpec")
        return ROSpecInfo(rospec_id, tuple(antennas), report_every, trigger)
    raise LlrpDecodeError("no ROSpec parameter")


def decode_keepalive_period_ms(body: bytes) -> int | None:
    """The periodic KeepaliveSpec of a SET_READER_CONFIG in ms (0: off), None when it has none."""
    if not body:
        raise LlrpDecodeError("SET_READER_CONFIG without its reset byte")
    for ptype, start, end in iter_params(body, 1):
        if ptype == P_KEEPALIVE_SPEC:
            if start + 5 > end:
                raise LlrpDecodeError("KeepaliveSpec too short")
            return _u32(body, start + 1, end) if body[start] == 1 else 0
    return None


def decode_rospec_id(body: bytes) -> int:
    return _u32(body, 0, len(body))
