"""Fuzz the BRI sans-I/O parsers (drivers/readers/bri/protocol.py): replies and commands.

Properties, for any bytes cut anywhere: no exception; the buffer stays within MAX_LINE; every tag
event holds an even-length upper-case hex EPC that was in the input as it stands (noise dropped
around a line is fine, noise inside a tag's EPC must not splice a new EPC together); only
printable text comes out.
"""

from __future__ import annotations

import sys

from _common import chunks, instrumented, main, split_points

with instrumented(__name__ == "__main__"):
    from drivers.readers.bri import protocol as p


def test_one_input(data: bytes) -> None:
    payload, sizes = split_points(data)
    replies = p.BriParser()
    commands = p.BriCommandParser()
    upper = payload.upper()
    for chunk in chunks(payload, sizes):
        for event in replies.feed(chunk):
            if isinstance(event, p.TagLine):
                epc = event.epc
                assert len(epc) % 2 == 0 and epc == epc.upper() and epc.isascii()
                int(epc, 16)
                assert epc.encode() in upper, (epc, payload)
            elif isinstance(event, p.ErrorLine | p.EventLine | p.OtherLine):
                assert event.text.isprintable() or "\t" in event.text
        assert replies.pending <= p.MAX_LINE
        for line in commands.feed(chunk):
            assert isinstance(line, str) and line == line.strip()
        assert commands.pending <= p.MAX_LINE


if __name__ == "__main__":
    main(test_one_input)
    sys.exit(0)
