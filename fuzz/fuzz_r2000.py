"""Fuzz the R2000 sans-I/O parser (drivers/readers/r2000/protocol.py).

Two modes, chosen by the top bit of the first byte.

Raw bytes, cut anywhere: every frame out sums to 0 mod 256 and stands in the input as it came;
`decode` never raises; the buffer stays within one incomplete frame; the frames and counters do not
depend on where the stream was cut (the parser decides on complete data only); `resync` releases
only valid frames and leaves the buffer bounded.

A stream described by the input (what a reader sends, with line faults): frames with any address,
command and data, some with their check byte corrupted (by any amount, 0xA0 included), garbage
after intact frames. 0xA0 appears only as head bytes and corrupted check bytes, so nothing can
assemble a false frame, and the parser must return exactly the intact frames and count each
corrupted one once, however the stream is cut. (Issue 15's flaky test was this property.)
"""

from __future__ import annotations

import sys

from _common import chunks, instrumented, main, split_points

with instrumented(__name__ == "__main__"):
    from drivers.readers.r2000 import protocol as p

MAX_PENDING = 257


def test_one_input(data: bytes) -> None:
    if data and data[0] & 0x80:
        described_stream(data[1:])
        return
    payload, sizes = split_points(data)
    whole = p.R2000Parser()
    expected = whole.feed(payload)
    parser = p.R2000Parser()
    out: list[p.Frame] = []
    for chunk in chunks(payload, sizes):
        out += parser.feed(chunk)
        assert parser.pending <= MAX_PENDING, parser.pending
    assert out == expected, (out, expected)
    assert (parser.checksum_errors, parser.garbage_bytes, parser.garbage_runs, parser.pending) == (
        whole.checksum_errors, whole.garbage_bytes, whole.garbage_runs, whole.pending)
    assert parser.garbage_bytes <= len(payload)
    released = parser.resync()
    assert parser.pending <= MAX_PENDING
    for frame in out + released:
        raw = frame.to_bytes()
        assert sum(raw) % 256 == 0 and raw in payload
        p.decode(frame)


def _no_head(b: bytes) -> bytes:
    return b.replace(b"\xa0", b"\x55")


def described_stream(data: bytes) -> None:
    """Records of [flags, size, bytes…]: flags & 3 = 0 intact, 1 check byte + delta, 2 check byte
    set to 0xA0; flags & 4 = garbage (size bytes, no 0xA0) after an intact frame."""
    payload, sizes = split_points(data)
    stream, good, bad, garbage = b"", [], 0, 0
    i = 0
    while i + 2 <= len(payload) and len(good) + bad < 40:
        flags, size = payload[i], payload[i + 1]
        body = _no_head(payload[i + 2 : i + 2 + size])
        i += 2 + size
        if len(body) < 2:
            continue
        addr, cmd, fdata = body[0], body[1], body[2:][: 0xFF - p.MIN_LEN]
        if len(fdata) + p.MIN_LEN == p.HEAD:  # a Len byte of 0xA0 would be a head byte too
            fdata = fdata[:-1]
        frame = p.build_frame(addr, cmd, fdata)
        kind = flags & 3
        if kind == 0 or kind == 3:
            stream += frame
            good.append(frame)
            if flags & 4:
                junk = _no_head(bytes(((flags >> 3) * 37 + k) & 0xFF for k in range(flags >> 3)))
                stream += junk
                garbage += len(junk)
        else:
            delta = (flags >> 2) or 1
            check = p.HEAD if kind == 2 else (frame[-1] + delta) & 0xFF
            if check == frame[-1]:
                check = (check + 1) & 0xFF
            stream += frame[:-1] + bytes((check,))
            bad += 1
    parser = p.R2000Parser()
    out: list[p.Frame] = []
    for chunk in chunks(stream, sizes):
        out += parser.feed(chunk)
    out += parser.resync()
    assert [f.to_bytes() for f in out] == good, (stream.hex(), [f.to_bytes().hex() for f in out])
    assert parser.checksum_errors == bad, (parser.checksum_errors, bad, stream.hex())
    assert parser.garbage_bytes == garbage, (parser.garbage_bytes, garbage, stream.hex())


if __name__ == "__main__":
    main(test_one_input)
    sys.exit(0)
