"""The reader side of BRI for the simulator: command lines in, reply bytes out.

Kept state: the antennas enabled by ``ATTRIB ANTS=`` (1-based, as BRI numbers them).
"""

from __future__ import annotations

import random

from drivers.readers.bri import protocol as p
from drivers.readers.field import TagField


class BriResponder:
    protocol = "bri"

    def __init__(
        self, field: TagField, *, antennas: tuple[int, ...] = (1, 2, 3, 4), rng: random.Random | None = None
    ) -> None:
        self.field = field
        self.connected_antennas = set(antennas)
        self.enabled = {min(antennas)}  # a fresh reader reads on its first antenna
        self._parser = p.BriCommandParser()
        self._rng = rng or random.Random()

    def commands(self, data: bytes) -> list[str]:
        return self._parser.feed(data)

    def reply(self, cmd: str, fault: str | None) -> bytes:
        """The reply to `cmd`; faults: "error_frame" → RDERR, "checksum" → CKERR,
        "antenna_fault" → an EVT:ANTENNA FAULT line before the normal reply."""
        if fault == "error_frame":
            return p.reply(["RDERR"])
        if fault == "checksum":
            return p.reply(["CKERR"])
        prefix = b""
        if fault == "antenna_fault":
            prefix = f"EVT:ANTENNA FAULT {max(self.enabled)}".encode() + p.EOL
        words = cmd.upper().split()
        if words[:2] == ["READ", "TAGID"] or words == ["READ"]:
            tags = self.field.sample(self.enabled)
            lines = [f"H{t.epc} {t.antenna}" for t in tags] or ["NOTAG"]
            return prefix + p.reply(lines)
        if words and words[0] == "ATTRIB":
            for word in words[1:]:
                key, _, value = word.partition("=")
                if key == "ANTS":
                    try:
                        ants = {int(v) for v in value.split(",") if v}
                    except ValueError:
                        return prefix + p.reply([f"ERR invalid ANTS {value}"])
                    if not ants or not ants <= self.connected_antennas:
                        return prefix + p.reply([f"ERR no such antenna {value}"])
                    self.enabled = ants
            return prefix + p.reply([])
        return prefix + p.reply(["ERR unknown command"])

    def garbage(self) -> bytes:
        """Non-printable noise, then a printable line the protocol does not have."""
        noise = bytes(
            self._rng.choice(b"\x00\x01\x07\x1b\x7f\x80\x9f\xa0\xfe\xff")
            for _ in range(self._rng.randrange(1, 16))
        )
        return noise + b"#~junk~" + noise[:2] + b"\r\n"
