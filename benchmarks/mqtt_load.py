"""A cheap MQTT 3.1.1 publisher for the fleet benchmark's simulated stations (harness only; the
service publishes with aiomqtt and the fleet view subscribes with gmqtt).

The load generator shares the 2 cores with the broker and the fleet view it measures, so it must
cost little: gmqtt spent ~35 µs of CPU per PUBLISH (a Message object, a packet-id allocator, a
retry store, one send() per message). Here one station is one real TCP connection to the real
broker (CONNECT/CONNACK, PUBLISH at QoS 0 or 1 retained, PUBACKs counted, DISCONNECT), a station's
boxes of one tick go out in one write, and the topic part of each packet is encoded once. Wire
format: MQTT 3.1.1 (OASIS, sections 3.1 CONNECT, 3.2 CONNACK, 3.3 PUBLISH, 3.4 PUBACK, 3.14).
"""

from __future__ import annotations

import asyncio
import contextlib
import struct


def _remaining_length(n: int) -> bytes:
    out = bytearray()
    while True:
        byte, n = n % 128, n // 128
        out.append(byte | (0x80 if n else 0))
        if not n:
            return bytes(out)


def connect_packet(client_id: str, keepalive_s: int = 0) -> bytes:
    """CONNECT, clean session, no will, no credentials; keep-alive 0 = the broker never times us out."""
    cid = client_id.encode()
    body = b"\x00\x04MQTT\x04\x02" + struct.pack("!H", keepalive_s) + struct.pack("!H", len(cid)) + cid
    return b"\x10" + _remaining_length(len(body)) + body


class StationConnection(asyncio.Protocol):
    """One simulated station's connection; `publish([(topic, payload), ...])` after `ready`."""

    def __init__(self, client_id: str, qos: int) -> None:
        if qos not in (0, 1):
            raise ValueError("QoS 0 or 1")
        self.client_id = client_id
        self.qos = qos
        self.ready: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        self.closed: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        self.sent = 0
        self.acked = 0
        self._transport: asyncio.Transport | None = None
        self._buf = b""
        self._mid = 0
        self._header = 0x30 | (qos << 1) | 0x01  # PUBLISH, QoS, RETAIN
        self._topics: dict[str, bytes] = {}
        self._drained = asyncio.Event()  # every PUBLISH sent is acknowledged
        self._drained.set()

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self._transport = transport  # type: ignore[assignment]  # a stream transport (uvloop's too)
        transport.write(connect_packet(self.client_id))

    def connection_lost(self, exc: Exception | None) -> None:
        if not self.ready.done():
            self.ready.set_exception(exc or ConnectionError("closed before CONNACK"))
        if not self.closed.done():
            self.closed.set_result(None)

    def data_received(self, data: bytes) -> None:
        buf = self._buf + data
        i = 0
        # The broker sends this client only CONNACK (4 bytes) and PUBACKs (4 bytes), and PINGRESP
        # (2) if asked: every packet's remaining length fits one byte.
        while len(buf) - i >= 2 and len(buf) - i >= 2 + buf[i + 1]:
            kind, size = buf[i] >> 4, buf[i + 1]
            if kind == 4:
                self.acked += 1
                if self.acked >= self.sent:
                    self._drained.set()
            elif kind == 2:
                code = buf[i + 3]
                if code == 0:
                    self.ready.set_result(None)
                else:
                    self.ready.set_exception(ConnectionError(f"CONNACK refused: return code {code}"))
            i += 2 + size
        self._buf = buf[i:]

    def publish(self, messages: list[tuple[str, bytes]]) -> None:
        """PUBLISH each (topic, payload), retained, all in one write."""
        assert self._transport is not None
        chunks = []
        for topic, payload in messages:
            head = self._topics.get(topic)
            if head is None:
                t = topic.encode()
                head = self._topics[topic] = struct.pack("!H", len(t)) + t
            if self.qos:
                self._mid = self._mid % 65535 + 1
                variable = head + struct.pack("!H", self._mid)
            else:
                variable = head
            fixed = bytes((self._header,)) + _remaining_length(len(variable) + len(payload))
            chunks += (fixed, variable, payload)
        self._transport.write(b"".join(chunks))
        self.sent += len(messages)
        if self.qos:
            self._drained.clear()

    async def disconnect(self, timeout_s: float = 5.0) -> None:
        """Wait (bounded) for the PUBACKs of everything sent, then DISCONNECT."""
        if self._transport is None:
            return
        with contextlib.suppress(TimeoutError):  # reported: `acked` < `sent`
            await asyncio.wait_for(self._drained.wait(), timeout_s)
        if not self._transport.is_closing():
            self._transport.write(b"\xe0\x00")
            self._transport.close()
        await asyncio.wait_for(asyncio.shield(self.closed), timeout_s)


async def connect(
    host: str, port: int, client_id: str, qos: int, timeout_s: float = 10.0
) -> StationConnection:
    loop = asyncio.get_running_loop()
    _, conn = await loop.create_connection(lambda: StationConnection(client_id, qos), host, port)
    await asyncio.wait_for(conn.ready, timeout_s)
    return conn
