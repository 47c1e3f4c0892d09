"""Fuzz the R2000 sans-I/O parser (drivers/readers/r2000/protocol.py).

Properties, for any bytes cut anywhere: every frame out sums to 0 mod 256 and rebuilds to the same
bytes; `decode` never raises; the buffer stays within one incomplete frame; the frames and counters
do not depend on where the stream was cut (the parser decides on complete data only); `resync`
releases only valid frames and leaves the buffer bounded.
"""

from __future__ import annotations

import sys

from _common import chunks, main, split_points

from drivers.readers.r2000 import protocol as p

MAX_PENDING = 257


def test_one_input(data: bytes) -> None:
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


if __name__ == "__main__":
    main(test_one_input, ["drivers.readers.r2000.protocol"])
    sys.exit(0)
