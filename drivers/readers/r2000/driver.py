"""Impinj R2000 / Indy module driver: real-time inventory (0x89) on each configured antenna.

Antennas are 1-based in the settings and in every TagRead: the wire's antenna 0 (FreqAnt & 0x03)
is reported as antenna 1. With several antennas each round selects each one with set-work-antenna
(0x74) before its inventory; with one antenna it is selected once, at connect, which also proves
the reader answers.
"""

from __future__ import annotations

import logging

from drivers.readers.base import (
    EPC_HEX_DIGITS,
    ReaderErrorReply,
    ReaderSettings,
    TagRead,
)
from drivers.readers.r2000 import protocol as p
from drivers.readers.transport import SerialLink, SerialReader

log = logging.getLogger(__name__)

MAX_FRAMES_PER_ROUND = 20_000  # a reader that never ends its round is a fault, not a field of tags


class R2000Reader(SerialReader[p.Frame]):
    protocol = "r2000"

    def __init__(self, settings: ReaderSettings) -> None:
        super().__init__(settings)
        for a in settings.antennas:
            if not 1 <= a <= 4:
                raise ValueError(f"R2000 antennas are 1..4, got {a}")
        self._faulty_antennas: set[int] = set()

    def _new_parser(self) -> p.R2000Parser:
        return p.R2000Parser()

    def _ours(self, frame: p.Frame) -> bool:
        addr = self.settings.address
        return addr == p.BROADCAST or frame.address in (addr, p.BROADCAST)

    async def _setup(self, link: SerialLink[p.Frame]) -> None:
        await self._select_antenna(link, self.settings.antennas[0])

    async def _select_antenna(self, link: SerialLink[p.Frame], antenna: int) -> None:
        self._drop_stale(link)
        link.write(p.set_work_antenna_command(self.settings.address, antenna - 1))
        for _ in range(MAX_FRAMES_PER_ROUND):
            _, frame = await self._next(link)
            reply = p.decode(frame)
            if isinstance(reply, p.ErrorCode) and reply.command == p.CMD_SET_WORK_ANTENNA:
                if reply.code != p.SUCCESS:
                    raise ReaderErrorReply(f"set antenna {antenna}: {reply.name}")
                return
            self._count("unexpected")
        raise ReaderErrorReply(f"set antenna {antenna}: no answer among {MAX_FRAMES_PER_ROUND} frames")

    async def _next(self, link: SerialLink[p.Frame]) -> tuple[float, p.Frame]:
        """The next frame from our reader address, with its arrival time."""
        parser = link.parser
        assert isinstance(parser, p.R2000Parser)
        while True:
            t, frame = await link.next(self.settings.reply_timeout_s, on_idle=parser.resync)
            if self._ours(frame):
                return t, frame
            self._count("wrong_address")

    def _drop_stale(self, link: SerialLink[p.Frame]) -> None:
        self._count("stale", len(link.drain()))

    async def _round(self, link: SerialLink[p.Frame]) -> list[TagRead]:
        antennas = self.settings.antennas
        reads: list[TagRead] = []
        errors: list[str] = []
        for antenna in antennas:
            try:
                if len(antennas) > 1:
                    await self._select_antenna(link, antenna)
                await self._inventory_one(link, reads)
            except ReaderErrorReply as exc:
                errors.append(str(exc))
                if antenna not in self._faulty_antennas:
                    self._faulty_antennas.add(antenna)
                    log.warning("%s antenna %d: %s", self.settings.url, antenna, exc)
                continue
            if antenna in self._faulty_antennas:
                self._faulty_antennas.discard(antenna)
                log.info("%s antenna %d: answering again", self.settings.url, antenna)
        if errors and len(errors) == len(antennas):
            raise ReaderErrorReply("; ".join(errors))
        # Some antennas failed, some answered: return what was read, count the failures.
        self._count("error_reply", len(errors))
        return reads

    async def _inventory_one(self, link: SerialLink[p.Frame], reads: list[TagRead]) -> None:
        self._drop_stale(link)
        link.write(p.inventory_command(self.settings.address, 1))
        for _ in range(MAX_FRAMES_PER_ROUND):
            t, frame = await self._next(link)
            reply = p.decode(frame)
            if isinstance(reply, p.TagFrame) and frame.command == p.CMD_INVENTORY:
                if len(reply.epc) != EPC_HEX_DIGITS:
                    self._count("unsupported_epc")
                    continue
                reads.append(TagRead(reply.epc, reply.antenna + 1, float(reply.rssi_dbm), t))
            elif isinstance(reply, p.RoundEnd):
                return
            elif isinstance(reply, p.ErrorCode) and reply.command == p.CMD_INVENTORY:
                if reply.code in (p.SUCCESS, p.NO_TAG):
                    return
                raise ReaderErrorReply(f"inventory: {reply.name}")
            else:
                self._count("unexpected")
        raise ReaderErrorReply(f"round did not end after {MAX_FRAMES_PER_ROUND} frames")
