"""Intermec Basic Reader Interface (BRI), sans I/O (SPEC §9).

ASCII lines; every reply ends with the prompt ``OK>``. ``READ TAGID ANTENNA`` answers one
``H<hex EPC> <antenna>`` line per tag (antenna 1-based) or ``NOTAG``; errors are lines starting
``ERR``, ``RDERR``, ``CKERR``…; unsolicited events look like ``EVT:TAG H<hex> 1`` and
``EVT:ANTENNA FAULT 2``.

`BriParser` turns reply bytes into events; `BriCommandParser` turns command bytes into command
lines (for the simulator). Both accept CR, LF or CRLF, drop non-printable bytes as garbage (and a
line with such bytes inside it), and cap a line's length so that a stream without line ends cannot
grow the buffer.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

PROMPT = "OK>"
EOL = b"\r\n"
MAX_LINE = 512  # longer lines are garbage: the longest real one is an EVT with a 62-byte EPC

READ_COMMAND = "READ TAGID ANTENNA"

_TAG_RE = re.compile(r"H([0-9A-Fa-f]+)(?:\s+(\d+))?")
_ERROR_PREFIXES = ("ERR", "RDERR", "CKERR", "WRERR", "PGERR", "LKERR", "TAGERR")
# Printable ASCII plus tab; CR and LF are line ends. Everything else is line noise.
_NOISE = bytes(b for b in range(256) if not (0x20 <= b < 0x7F or b in b"\t\r\n"))
_NOISE_RE = re.compile(b"[" + re.escape(_NOISE) + b"]+")


@dataclass(frozen=True, slots=True)
class TagLine:
    epc: str  # upper-case hex
    antenna: int | None  # 1-based; None when the reader was not asked for ANTENNA
    event: bool = False  # an unsolicited EVT:TAG


@dataclass(frozen=True, slots=True)
class NoTag:
    pass


@dataclass(frozen=True, slots=True)
class Prompt:
    pass


@dataclass(frozen=True, slots=True)
class ErrorLine:
    text: str

    @property
    def code(self) -> str:
        """ERR, RDERR, CKERR…"""
        return self.text.split(None, 1)[0].rstrip(":")


@dataclass(frozen=True, slots=True)
class EventLine:
    text: str  # after "EVT:", e.g. "ANTENNA FAULT 2"


@dataclass(frozen=True, slots=True)
class OtherLine:
    text: str  # any other printable line (an echo, a banner, printable junk)


BriEvent = TagLine | NoTag | Prompt | ErrorLine | EventLine | OtherLine


def classify(line: str) -> BriEvent:
    """One reply line (without its line end) as an event."""
    s = line.strip()
    if s == PROMPT:
        return Prompt()
    if s == "NOTAG":
        return NoTag()
    m = _TAG_RE.fullmatch(s)
    if m:
        return _tag(m, event=False) or OtherLine(s)
    if s.startswith("EVT:"):
        body = s[4:].strip()
        if body.startswith("TAG"):
            m = _TAG_RE.fullmatch(body[3:].strip())
            if m:
                return _tag(m, event=True) or EventLine(body)
        return EventLine(body)
    if s.startswith(_ERROR_PREFIXES):
        return ErrorLine(s)
    return OtherLine(s)


def _tag(m: re.Match[str], *, event: bool) -> TagLine | None:
    hexepc = m.group(1)
    if len(hexepc) % 2:
        return None
    ant = m.group(2)
    return TagLine(hexepc.upper(), int(ant) if ant is not None else None, event)


class _LineSplitter:
    """Shared line assembly: noise removal, CR/LF/CRLF, length cap.

    Noise (non-printable bytes) between lines is dropped and the lines kept. Noise inside a line,
    once its first character has come, makes the whole line suspect: the noise may have replaced
    characters, and splicing the rest together could make up an EPC the reader never sent (BRI
    lines carry no checksum). Such a line is dropped and counted in `noisy_lines`; a tag line is
    repeated at the next round anyway.
    """

    # A token that ends a line without a line end (BriParser: the prompt), or None.
    prompt: bytes | None = None

    def __init__(self, max_line: int = MAX_LINE) -> None:
        self._buf = bytearray()
        self._max = max_line
        self._dropping = False  # inside an over-long line: drop until its end
        self._noisy = False  # noise came inside the current partial line: drop it at its end
        self.garbage_runs = 0
        self.garbage_bytes = 0
        self.long_lines = 0
        self.noisy_lines = 0

    @property
    def pending(self) -> int:
        return len(self._buf)

    def _lines(self, data: bytes | bytearray | memoryview) -> list[str]:
        data = bytes(data)
        out: list[str] = []
        pos = 0
        for m in _NOISE_RE.finditer(data):
            self._take(data[pos : m.start()], out)
            self.garbage_bytes += m.end() - m.start()
            self.garbage_runs += 1
            if self._buf:  # the line has begun: some of it may be lost
                self._noisy = True
            pos = m.end()
        self._take(data[pos:], out)
        return out

    def _take(self, data: bytes, out: list[str]) -> None:
        """Printable bytes (and line ends) in; the lines they complete appended to `out`."""
        buf = self._buf
        buf += data
        start = 0
        while True:
            cr = buf.find(b"\r", start)
            lf = buf.find(b"\n", start)
            ends = [e for e in (cr, lf) if e >= 0]
            if not ends:
                break
            end = min(ends)
            line = bytes(buf[start:end])
            start = end + 1
            if self._dropping:
                self._dropping = self._noisy = False
                continue
            if self._noisy:
                self._noisy = False
                self.noisy_lines += 1
                continue
            if line:
                out.append(line.decode("ascii"))
        del buf[:start]
        if self.prompt and not self._dropping and not self._noisy and buf.startswith(self.prompt):
            del buf[: len(self.prompt)]
            out.append(self.prompt.decode("ascii"))
        if len(buf) > self._max:
            self.long_lines += 1
            self.garbage_bytes += len(buf)
            buf.clear()
            self._dropping = True


class BriParser(_LineSplitter):
    """Reply bytes in, `BriEvent`s out; a partial line is kept for the next `feed`.

    The prompt is recognised as soon as its three characters arrive at the start of a line, with
    or without a line end after it, because some firmware leaves the cursor after ``OK>``; noise
    after a complete prompt is noise between lines.
    """

    prompt = PROMPT.encode("ascii")

    def feed(self, data: bytes | bytearray | memoryview) -> list[BriEvent]:
        return [classify(line) for line in self._lines(data)]


class BriCommandParser(_LineSplitter):
    """Command bytes in, command lines out (upper-cased keyword kept as sent)."""

    def feed(self, data: bytes | bytearray | memoryview) -> list[str]:
        return [line.strip() for line in self._lines(data) if line.strip()]


def tag_line(epc: str, antenna: int) -> bytes:
    return f"H{epc.upper()} {antenna}".encode("ascii") + EOL


def reply(lines: list[str]) -> bytes:
    """A full reply: the lines, then the prompt."""
    return b"".join(line.encode("ascii") + EOL for line in lines) + PROMPT.encode() + EOL


def command(text: str) -> bytes:
    return text.encode("ascii") + EOL
