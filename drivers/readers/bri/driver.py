"""Intermec BRI driver: ``READ TAGID ANTENNA`` per round, antennas set with ``ATTRIB ANTS=``.

BRI antenna numbers are 1-based on the wire, as in TagRead. Every reply ends with ``OK>``; error
lines (ERR, RDERR, CKERR…) fail the round with ReaderErrorReply once the prompt arrives.
Unsolicited ``EVT:TAG`` lines count as reads of the round during or before which they arrive;
``EVT:ANTENNA FAULT n`` is counted as "antenna_fault" and logged once per antenna until a read
on that antenna shows it back.
"""

from __future__ import annotations

import logging

from drivers.readers.base import EPC_HEX_DIGITS, ReaderErrorReply, ReaderSettings, TagRead
from drivers.readers.bri import protocol as p
from drivers.readers.transport import SerialLink, SerialReader

log = logging.getLogger(__name__)

MAX_LINES_PER_REPLY = 20_000


class BriReader(SerialReader[p.BriEvent]):
    protocol = "bri"

    def __init__(self, settings: ReaderSettings) -> None:
        super().__init__(settings)
        self._faulty_antennas: set[int] = set()

    def _new_parser(self) -> p.BriParser:
        return p.BriParser()

    async def _setup(self, link: SerialLink[p.BriEvent]) -> None:
        ants = ",".join(str(a) for a in self.settings.antennas)
        for cmd in (f"ATTRIB ANTS={ants}", "ATTRIB TAGTYPE=EPCC1G2"):
            await self._command(link, cmd, [])

    async def _round(self, link: SerialLink[p.BriEvent]) -> list[TagRead]:
        reads: list[TagRead] = []
        await self._command(link, p.READ_COMMAND, reads)
        return reads

    async def _command(self, link: SerialLink[p.BriEvent], cmd: str, reads: list[TagRead]) -> None:
        """Send `cmd`, collect tag lines into `reads` until the prompt; raise on an error line."""
        for t, ev in link.drain():
            self._handle(t, ev, reads, stale=True)
        link.write(p.command(cmd))
        errors: list[str] = []
        for _ in range(MAX_LINES_PER_REPLY):
            t, ev = await link.next(self.settings.reply_timeout_s)
            if isinstance(ev, p.Prompt):
                if errors:
                    raise ReaderErrorReply(f"{cmd}: {'; '.join(errors)}")
                return
            if isinstance(ev, p.ErrorLine):
                errors.append(ev.text)
            else:
                self._handle(t, ev, reads, stale=False)
        raise ReaderErrorReply(f"{cmd}: no prompt after {MAX_LINES_PER_REPLY} lines")

    def _handle(self, t: float, ev: p.BriEvent, reads: list[TagRead], *, stale: bool) -> None:
        if isinstance(ev, p.TagLine):
            if stale and not ev.event:
                self._count("stale")
                return
            if len(ev.epc) != EPC_HEX_DIGITS:
                self._count("unsupported_epc")
                return
            antenna = ev.antenna if ev.antenna is not None else self.settings.antennas[0]
            reads.append(TagRead(ev.epc, antenna, None, t))
            if antenna in self._faulty_antennas:
                self._faulty_antennas.discard(antenna)
                log.info("%s antenna %d: reading again", self.settings.url, antenna)
        elif isinstance(ev, p.EventLine):
            words = ev.text.split()
            if words[:2] == ["ANTENNA", "FAULT"]:
                self._count("antenna_fault")
                antenna = int(words[2]) if len(words) > 2 and words[2].isdigit() else 0
                if antenna not in self._faulty_antennas:
                    self._faulty_antennas.add(antenna)
                    log.warning("%s: antenna fault reported on antenna %d", self.settings.url, antenna)
            else:
                self._count("event")
        elif isinstance(ev, p.OtherLine):
            # Printable lines the protocol does not have: junk on the line (or an echo).
            self._count("garbage")
        elif stale:
            self._count("stale")
        # NoTag needs nothing: the prompt after it ends the reply.
