"""Which tags are in the field, per (EPC, antenna), with debounced arrival and departure (SPEC §10).

A tag *arrives* once it has been read `reads_to_arrive` times within `window_s` seconds and
*departs* once it has gone unread for `lost_timeout_s`. Every read counts, including several of
one tag in one round. A single missed round cannot cause a departure as long as the lost timeout
is longer than a poll interval (set it to several), and a departed tag has to earn its arrival
again, so a flaky tag does not flap.

Times are those of the reads (`TagRead.seen_at`) for arrivals and the tracker's clock for
departures; both must be the same clock (time.monotonic() by default; tests pass a fake one).
Memory is bounded by the tags actually seen: candidates that never arrive are forgotten once their
window has passed, departed tags at once.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Literal

from drivers.readers.base import TagRead

Key = tuple[str, int]  # (EPC, 1-based antenna)


@dataclass(frozen=True)
class PresenceEvent:
    kind: Literal["arrived", "departed"]
    epc: str
    antenna: int
    at: float  # arrival: the read that completed it; departure: when the lost timeout was noticed


@dataclass(frozen=True)
class Presence:
    """A tag in the field now, on one antenna."""

    epc: str
    antenna: int
    since: float  # when it arrived
    last_seen: float
    last_rssi_dbm: float | None
    reads: int  # reads since it arrived (including the ones that made it arrive)


@dataclass
class _Track:
    times: deque[float]  # the most recent read times, at most reads_to_arrive of them
    present: bool = False
    since: float = 0.0
    last_seen: float = 0.0
    last_rssi_dbm: float | None = None
    reads: int = 0


class PresenceTracker:
    def __init__(
        self,
        reads_to_arrive: int = 2,
        window_s: float = 1.0,
        lost_timeout_s: float = 2.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if reads_to_arrive < 1:
            raise ValueError("reads_to_arrive must be >= 1")
        if window_s < 0 or lost_timeout_s <= 0:
            raise ValueError("window_s must be >= 0 and lost_timeout_s > 0")
        self.reads_to_arrive = reads_to_arrive
        self.window_s = window_s
        self.lost_timeout_s = lost_timeout_s
        self.clock = clock
        self._tracks: dict[Key, _Track] = {}

    def update(self, reads: Iterable[TagRead]) -> list[PresenceEvent]:
        """Take one round's reads; returns the arrivals they complete, then any departures that
        are due by the clock (so a caller that only calls update() per round needs no expire())."""
        events: list[PresenceEvent] = []
        n = self.reads_to_arrive
        for r in sorted(reads, key=lambda r: r.seen_at):
            key = (r.epc, r.antenna)
            track = self._tracks.get(key)
            if track is None:
                track = self._tracks[key] = _Track(deque(maxlen=n))
            if r.seen_at < track.last_seen:
                continue  # older than what we have (a late round): it can neither arrive nor refresh
            track.times.append(r.seen_at)
            track.last_seen = r.seen_at
            if r.rssi_dbm is not None:
                track.last_rssi_dbm = r.rssi_dbm
            if track.present:
                track.reads += 1
            elif len(track.times) == n and r.seen_at - track.times[0] <= self.window_s:
                track.present = True
                track.since = r.seen_at
                track.reads = n
                events.append(PresenceEvent("arrived", r.epc, r.antenna, r.seen_at))
        events.extend(self.expire())
        return events

    def expire(self) -> list[PresenceEvent]:
        """Departures due now; also forgets candidates whose reads fell out of the window."""
        now = self.clock()
        events: list[PresenceEvent] = []
        for key, track in list(self._tracks.items()):
            idle = now - track.last_seen
            if track.present:
                if idle >= self.lost_timeout_s:
                    del self._tracks[key]
                    events.append(PresenceEvent("departed", key[0], key[1], now))
            elif idle > self.window_s:
                del self._tracks[key]
        return events

    def present(self) -> list[Presence]:
        """What is in the field now, one entry per (EPC, antenna), oldest arrival first."""
        out = [
            Presence(epc, ant, t.since, t.last_seen, t.last_rssi_dbm, t.reads)
            for (epc, ant), t in self._tracks.items()
            if t.present
        ]
        out.sort(key=lambda p: p.since)
        return out

    def is_present(self, epc: str, antenna: int | None = None) -> bool:
        return any(
            t.present and k[0] == epc and (antenna is None or k[1] == antenna)
            for k, t in self._tracks.items()
        )
