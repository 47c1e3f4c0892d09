"""The reader side of the R2000 protocol for the simulator: commands in, reply bytes out.

State is that of one powered-up module: its address and its work antenna (0-based on the wire,
set by 0x74). Antennas in the field are 1-based: wire antenna 0 reads field antenna 1.
"""

from __future__ import annotations

import random

from drivers.readers.field import TagField
from drivers.readers.r2000 import protocol as p


class R2000Responder:
    protocol = "r2000"

    def __init__(
        self,
        field: TagField,
        *,
        address: int = 1,
        antennas: tuple[int, ...] = (1, 2, 3, 4),
        rng: random.Random | None = None,
    ) -> None:
        self.field = field
        self.address = address
        self.connected_antennas = set(antennas)  # 1-based antennas with a cable on them
        self.work_antenna = 0  # wire numbering
        self._parser = p.R2000Parser()
        self._rng = rng or random.Random()

    def commands(self, data: bytes) -> list[p.Frame]:
        return [f for f in self._parser.feed(data) if f.address in (self.address, p.BROADCAST)]

    def reply(self, cmd: p.Frame, fault: str | None) -> bytes:
        """The reply to `cmd`, or a faulty one: "error_frame" answers with an inventory error,
        "antenna_fault" with antenna-missing, "checksum" puts a corrupted tag frame first."""
        addr = self.address
        if fault == "error_frame":
            return p.error_frame(addr, cmd.command, p.INVENTORY_ERROR)
        if fault == "antenna_fault":
            return p.error_frame(addr, cmd.command, p.ANTENNA_MISSING)
        prefix = self._corrupt_frame() if fault == "checksum" else b""
        if cmd.command == p.CMD_SET_WORK_ANTENNA and len(cmd.data) == 1:
            if cmd.data[0] + 1 not in self.connected_antennas or cmd.data[0] > 3:
                return prefix + p.error_frame(addr, cmd.command, p.ANTENNA_MISSING)
            self.work_antenna = cmd.data[0]
            return prefix + p.error_frame(addr, cmd.command, p.SUCCESS)
        if cmd.command == p.CMD_INVENTORY:
            if self.work_antenna + 1 not in self.connected_antennas:
                return prefix + p.error_frame(addr, cmd.command, p.ANTENNA_MISSING)
            tags = self.field.sample([self.work_antenna + 1])
            frames = [
                p.tag_frame(addr, t.epc, self.work_antenna, t.rssi_dbm, freq=self._rng.randrange(50))
                for t in tags
            ]
            end = p.round_end_frame(addr, self.work_antenna, read_rate=len(tags) * 10, total_reads=len(tags))
            return prefix + b"".join(frames) + end
        return prefix + p.error_frame(addr, cmd.command, p.FAIL)

    def garbage(self) -> bytes:
        """Line noise; it may hold head bytes (0xA0) with any length after them, as noise does."""
        n = self._rng.randrange(2, 24)
        noise = bytearray(self._rng.randrange(256) for _ in range(n))
        if self._rng.random() < 0.5:
            noise[self._rng.randrange(1, n)] = p.HEAD
        if noise[0] == p.HEAD:  # start with a plain garbage byte, so the run is seen as garbage
            noise[0] = 0x55
        return bytes(noise)

    def _corrupt_frame(self) -> bytes:
        frame = bytearray(p.tag_frame(self.address, f"E200{self._rng.getrandbits(80):020X}", 0, -60))
        frame[-1] ^= 0x5A
        return bytes(frame)
