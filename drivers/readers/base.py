"""The RFID reader interface: connect, run one inventory round, report status, close.

A driver does one thing per call and never retries by itself: reconnecting, backoff and the poll
loop live in `drivers.readers.poller.ReaderPoller`, so that every driver recovers the same way and a
test can drive a reader round by round.

Antenna numbers are **1-based everywhere** in this package's public types (`TagRead.antenna`,
`ReaderSettings.antennas`), whatever the wire protocol uses: the R2000 reports antenna 0..3 and is
normalised to 1..4; BRI is 1-based already.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from collections import Counter
from dataclasses import dataclass, field
from typing import ClassVar

EPC_HEX_DIGITS = 24  # 96-bit EPCs only (SPEC §8); other lengths are counted and dropped by drivers


@dataclass(frozen=True, slots=True)
class TagRead:
    """One sighting of one tag on one antenna."""

    epc: str  # 24 upper-case hex digits
    antenna: int  # 1-based on every protocol
    rssi_dbm: float | None  # None where the protocol does not report it (BRI)
    seen_at: float  # time.monotonic() when the bytes carrying it arrived
    # The reader's own time of the sighting (LLRP FirstSeenTimestampUTC), seconds since the Unix
    # epoch on the reader's clock; None where the protocol has none. Presence uses seen_at.
    reader_time: float | None = None


@dataclass
class ReaderStatus:
    """What health checks and metrics need; a snapshot, safe to keep."""

    connected: bool
    url: str
    protocol: str
    last_read_at: float | None  # time.monotonic() of the newest TagRead, None before the first
    rounds: int  # inventory rounds completed without error
    reconnects: int  # successful connects after the first one
    errors: dict[str, int] = field(default_factory=dict)  # kind -> count (see ReaderError.kind)
    last_error: str | None = None


@dataclass(frozen=True)
class ReaderSettings:
    """Settings shared by all serial readers. `url` is anything `serial.serial_for_url` opens."""

    protocol: str
    url: str
    baudrate: int = 115200
    address: int = 1  # R2000 reader address (0xFF broadcast); unused by BRI
    antennas: tuple[int, ...] = (1,)  # 1-based; (0,) alone = all the reader has (LLRP only)
    poll_interval_s: float = 0.1  # start-to-start period of inventory rounds (used by ReaderPoller)
    reply_timeout_s: float = 1.0  # longest silence allowed while a reply is due
    keepalive_s: float = 5.0  # LLRP: KEEPALIVE period asked of the reader; two missed = dead link

    def __post_init__(self) -> None:
        if self.antennas != (0,) and (not self.antennas or any(not 1 <= a <= 255 for a in self.antennas)):
            raise ValueError(
                f"antennas must be 1-based antenna numbers (or 0 alone: all antennas), got {self.antennas!r}"
            )
        if self.reply_timeout_s <= 0 or self.poll_interval_s < 0:
            raise ValueError("reply_timeout_s must be > 0 and poll_interval_s >= 0")
        if self.keepalive_s <= 0:
            raise ValueError(f"keepalive_s must be > 0, got {self.keepalive_s}")
        if not 0 <= self.address <= 0xFF:
            raise ValueError(f"address must be 0..255, got {self.address}")


class ReaderError(Exception):
    """A round or a connect failed. `kind` is the key counted in `ReaderStatus.errors`;
    `reconnect` tells the poller whether the link itself is suspect and must be reopened."""

    kind: ClassVar[str] = "error"
    reconnect: ClassVar[bool] = True


class ReaderOpenFailed(ReaderError):
    """The port could not be opened (absent device, refused TCP connection, permission)."""

    kind = "open_failed"


class ReaderDisconnected(ReaderError):
    """The open port went away: EIO on an unplugged adapter or a closed pty, a closed socket, or
    pyserial's "device reports readiness to read but returned no data" (SPEC §9), all the same."""

    kind = "unplugged"


class ReaderTimeout(ReaderError):
    """A reply was due and did not come within the reply timeout. The link is reopened because a
    silent link is indistinguishable from a half-dead one, and reopening discards late replies."""

    kind = "timeout"


class ReaderErrorReply(ReaderError):
    """The reader answered with an error code or error line; the link itself is fine."""

    kind = "error_reply"
    reconnect = False


class ReaderNotConnected(ReaderError):
    """inventory() was called before connect() or after close()/a disconnect."""

    kind = "not_connected"


class Reader(ABC):
    """One RFID reader. Not safe for concurrent rounds: one task drives it (the poller).

    A *streaming* reader (`streaming = True`, e.g. LLRP) pushes reads on its own instead of
    answering polls: its `inventory()` returns the reads that arrived since the last call, waiting
    up to `poll_interval_s` for the first one, so the poller calls it back to back and each read
    reaches presence as soon as it arrives; an empty list still means "nothing seen meanwhile"."""

    protocol: ClassVar[str] = "?"
    streaming: ClassVar[bool] = False

    def __init__(self, settings: ReaderSettings) -> None:
        self.settings = settings
        self._errors: Counter[str] = Counter()
        self._rounds = 0
        self._connects = 0
        self._last_read_at: float | None = None
        self._last_error: str | None = None

    @property
    def url(self) -> str:
        return self.settings.url

    @abstractmethod
    async def connect(self) -> None:
        """Open the port and set the reader up; raises ReaderOpenFailed (or another ReaderError).
        Calling it while connected closes the old link first."""

    @abstractmethod
    async def inventory(self) -> list[TagRead]:
        """One inventory round over all configured antennas; raises ReaderError subclasses.
        Line noise (bad checksums, garbage) is counted in status() and does not fail the round."""

    @property
    @abstractmethod
    def connected(self) -> bool: ...

    @abstractmethod
    async def close(self) -> None:
        """Close the port; idempotent, never raises for an already dead link."""

    def status(self) -> ReaderStatus:
        return ReaderStatus(
            connected=self.connected,
            url=self.settings.url,
            protocol=self.protocol,
            last_read_at=self._last_read_at,
            rounds=self._rounds,
            reconnects=max(0, self._connects - 1),
            errors=dict(self._errors),
            last_error=self._last_error,
        )

    # Helpers for drivers ---------------------------------------------------------------------------

    def _fail(self, exc: ReaderError) -> ReaderError:
        """Count `exc` under its kind and return it, for `raise self._fail(...)`."""
        self._errors[exc.kind] += 1
        self._last_error = f"{exc.kind}: {exc}"
        return exc

    def _count(self, kind: str, n: int = 1) -> None:
        if n:
            self._errors[kind] += n

    def _round_done(self, reads: list[TagRead]) -> None:
        self._rounds += 1
        if reads:
            self._last_read_at = max(r.seen_at for r in reads)

    async def __aenter__(self) -> Reader:
        await self.connect()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()


def now() -> float:
    """The clock of TagRead.seen_at (a function so that the choice is made in one place)."""
    return time.monotonic()
