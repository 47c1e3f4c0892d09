"""Impinj R2000 / Indy module serial protocol, sans I/O (SPEC §9).

Frame: ``A0 | Len | Addr | Cmd | Data… | Check``. Len counts Addr through Check, so a frame is
Len + 2 bytes; Check = (−sum of all preceding bytes) & 0xFF, i.e. a valid frame sums to 0 mod 256.
The same framing runs in both directions, so `R2000Parser` serves the driver (replies) and the
simulator (commands).

Only what the driver and the simulator use is here: real-time inventory (0x89) with its tag frames,
round-end frame and error frame, and set-work-antenna (0x74). Antennas here are the wire's 0-based
numbers; the driver converts to the package's 1-based ones.
"""

from __future__ import annotations

from dataclasses import dataclass

HEAD = 0xA0
BROADCAST = 0xFF
CMD_INVENTORY = 0x89  # cmd_real_time_inventory
CMD_SET_WORK_ANTENNA = 0x74

MIN_LEN = 3  # Addr, Cmd, Check
ROUND_END_LEN = 0x0A  # Addr Cmd Ant Rate(2) Total(4) Check
ERROR_LEN = 0x04  # Addr Cmd Code Check

# Error codes carried by a Len = 0x04 frame.
SUCCESS = 0x10
FAIL = 0x11
ANTENNA_MISSING = 0x22
INVENTORY_ERROR = 0x31
NO_TAG = 0x36
ERROR_NAMES = {
    SUCCESS: "success",
    FAIL: "fail",
    ANTENNA_MISSING: "antenna missing",
    INVENTORY_ERROR: "inventory error",
    NO_TAG: "no tag",
}


def checksum(data: bytes | bytearray | memoryview) -> int:
    """The byte that makes `data` + it sum to 0 mod 256."""
    return -sum(data) & 0xFF


@dataclass(frozen=True, slots=True)
class Frame:
    address: int
    command: int
    data: bytes  # between Cmd and Check

    @property
    def length(self) -> int:
        """The Len byte of this frame."""
        return len(self.data) + 3

    def to_bytes(self) -> bytes:
        return build_frame(self.address, self.command, self.data)


@dataclass(frozen=True, slots=True)
class TagFrame:
    epc: str  # upper-case hex, length from the PC word
    antenna: int  # 0-based, as on the wire (FreqAnt & 0x03)
    rssi_dbm: int
    pc: int
    freq_ant: int


@dataclass(frozen=True, slots=True)
class RoundEnd:
    antenna: int  # 0-based
    read_rate: int
    total_reads: int


@dataclass(frozen=True, slots=True)
class ErrorCode:
    command: int
    code: int

    @property
    def name(self) -> str:
        return ERROR_NAMES.get(self.code, f"0x{self.code:02X}")


def build_frame(address: int, command: int, data: bytes = b"") -> bytes:
    if len(data) > 0xFF - MIN_LEN:
        raise ValueError(f"frame data too long: {len(data)} bytes")
    head = bytes((HEAD, len(data) + MIN_LEN, address & 0xFF, command & 0xFF)) + bytes(data)
    return head + bytes((checksum(head),))


def inventory_command(address: int = 1, repeat: int = 1) -> bytes:
    """`A0 04 01 89 01 D1` for address 1, repeat 1."""
    return build_frame(address, CMD_INVENTORY, bytes((repeat & 0xFF,)))


def set_work_antenna_command(address: int, antenna0: int) -> bytes:
    return build_frame(address, CMD_SET_WORK_ANTENNA, bytes((antenna0 & 0xFF,)))


def tag_frame(address: int, epc: str, antenna0: int, rssi_dbm: float, freq: int = 7) -> bytes:
    """A real-time inventory tag frame: FreqAnt = freq << 2 | antenna, PC from the EPC length."""
    epc_bytes = bytes.fromhex(epc)
    if len(epc_bytes) % 2 or not 0 < len(epc_bytes) <= 62:
        raise ValueError(f"EPC must be 1..31 whole words, got {len(epc_bytes)} bytes")
    if not 0 <= antenna0 <= 3:
        raise ValueError(f"R2000 antenna must be 0..3 on the wire, got {antenna0}")
    pc = (len(epc_bytes) // 2) << 11
    rssi = max(0, min(0x7F, round(rssi_dbm) + 129))
    data = bytes(((freq & 0x3F) << 2 | antenna0,)) + pc.to_bytes(2, "big") + epc_bytes + bytes((rssi,))
    return build_frame(address, CMD_INVENTORY, data)


def round_end_frame(address: int, antenna0: int, read_rate: int, total_reads: int) -> bytes:
    data = bytes((antenna0 & 0x03,)) + (read_rate & 0xFFFF).to_bytes(2, "big")
    return build_frame(address, CMD_INVENTORY, data + (total_reads & 0xFFFFFFFF).to_bytes(4, "big"))


def error_frame(address: int, command: int, code: int) -> bytes:
    return build_frame(address, command, bytes((code & 0xFF,)))


def decode(frame: Frame) -> TagFrame | RoundEnd | ErrorCode | Frame:
    """Interpret a reply frame; frames this module does not know come back unchanged."""
    d = frame.data
    n = len(d)
    if n == 1:
        return ErrorCode(frame.command, d[0])
    if frame.command == CMD_INVENTORY:
        if n == ROUND_END_LEN - MIN_LEN:
            return RoundEnd(d[0] & 0x03, int.from_bytes(d[1:3], "big"), int.from_bytes(d[3:7], "big"))
        if n >= 4:
            pc = d[1] << 8 | d[2]
            epc_len = ((pc >> 11) & 0x1F) * 2
            if n == 1 + 2 + epc_len + 1:
                return TagFrame(d[3 : 3 + epc_len].hex().upper(), d[0] & 0x03, d[-1] - 129, pc, d[0])
    return frame


def _valid_frame_at(buf: bytearray, k: int) -> bool:
    """Whether a complete, checksum-valid frame starts at buf[k]."""
    if not (k + 1 < len(buf) and buf[k] == HEAD and buf[k + 1] >= MIN_LEN):
        return False
    end = k + buf[k + 1] + 2
    return end <= len(buf) and not sum(memoryview(buf)[k:end]) & 0xFF


def _head_at(buf: bytearray, k: int) -> bool | None:
    """Whether buf[k] starts a frame head (0xA0 and a possible Len); None before both bytes came."""
    if k < len(buf) and buf[k] != HEAD:
        return False
    if k + 1 >= len(buf):
        return None
    return buf[k + 1] >= MIN_LEN


class R2000Parser:
    """Bytes in, `Frame`s out; a partial frame is kept for the next `feed`.

    Resynchronisation: bytes before a head byte are garbage; a frame whose checksum fails is
    dropped and scanning restarts one byte after its head, so a frame that started inside the
    bad one is still found. The head bytes met while scanning inside a failed frame are probes,
    not new frames: a probe that fails too is not counted again, and a probe that runs past the
    failed frame's end loses to a frame head (0xA0, Len ≥ 3) standing exactly there. That is what
    a real stream gives after one corrupted byte (the length was right, the next frame follows),
    and it keeps a corrupted check byte that happens to be 0xA0 from posing as a second bad frame,
    or (one time in 256) as a valid frame that swallows the real ones after it.
    Counters: `checksum_errors` (bad frames), `garbage_runs` (stretches of skipped bytes not
    explained by a bad frame), `garbage_bytes`. The buffer never holds more than one incomplete
    frame (≤ 257 bytes), so it is bounded whatever comes in.
    """

    __slots__ = (
        "_bad_end",
        "_buf",
        "_garbage_end",
        "_pos",
        "checksum_errors",
        "frames",
        "garbage_bytes",
        "garbage_runs",
    )

    def __init__(self) -> None:
        self._buf = bytearray()
        self._pos = 0  # stream offset of _buf[0]
        self._bad_end = 0  # stream offset where the last checksum-failed frame ended
        self._garbage_end = -1  # stream offset just past the last garbage byte (to merge runs)
        self.checksum_errors = 0
        self.garbage_runs = 0
        self.garbage_bytes = 0
        self.frames = 0

    @property
    def pending(self) -> int:
        """Bytes held back as the start of an incomplete frame."""
        return len(self._buf)

    def feed(self, data: bytes | bytearray | memoryview) -> list[Frame]:
        buf = self._buf
        buf += data
        out: list[Frame] = []
        i = 0
        n = len(buf)
        while True:
            j = buf.find(HEAD, i)
            if j < 0:
                self._skip(i, n)
                i = n
                break
            if j > i:
                self._skip(i, j)
            i = j
            if n - i < 2:
                break
            length = buf[i + 1]
            if length < MIN_LEN:
                self._skip(i, i + 1)
                i += 1
                continue
            end = i + length + 2
            bad_end = self._bad_end - self._pos
            # A probe that runs past the failed frame's end loses to a frame head standing at
            # that end: after a corrupted byte the next frame starts there. None: not known yet.
            follows = _head_at(buf, bad_end) if i < bad_end < end else False
            if follows:
                self._skip(i, i + 1)
                i += 1
                continue
            if end > n:
                break
            if sum(memoryview(buf)[i:end]) & 0xFF:
                if self._pos + i >= self._bad_end:  # a probe inside a failed frame is not another one
                    self.checksum_errors += 1
                    self._bad_end = self._pos + end
                self._skip(i, i + 1)
                i += 1
                continue
            if follows is None:  # a valid probe: wait for the byte at the failed frame's end
                break
            out.append(Frame(buf[i + 2], buf[i + 3], bytes(buf[i + 4 : end - 1])))
            i = end
        if i:
            del buf[:i]
            self._pos += i
        self.frames += len(out)
        return out

    def resync(self) -> list[Frame]:
        """Give up on the pending partial frame if a complete valid frame starts later in the
        buffer. For a caller that has seen the line go quiet: a garbage head byte with a large
        Len would otherwise hold back the real frames behind it until more bytes arrive.
        A genuinely delayed partial frame is kept, since nothing valid follows it yet. Repeats
        until nothing more comes out: the frames released can end in another false head."""
        out: list[Frame] = []
        buf = self._buf
        k = buf.find(HEAD, 1)
        while k >= 0:
            if _valid_frame_at(buf, k):
                self._skip(0, k)
                del buf[:k]
                self._pos += k
                out += self.feed(b"")
                k = buf.find(HEAD, 1)
            else:
                k = buf.find(HEAD, k + 1)
        return out

    def _skip(self, a: int, b: int) -> None:
        """Account for dropping buf[a:b]: garbage unless it lies inside a frame that failed."""
        if b <= a:
            return
        start = max(self._pos + a, self._bad_end)
        stop = self._pos + b
        if stop > start:
            self.garbage_bytes += stop - start
            if start != self._garbage_end:  # a run split across feeds is still one run
                self.garbage_runs += 1
            self._garbage_end = stop
