"""Messages waiting for the broker: bounded, one per topic, newest wins (pure, no I/O).

A station's retained topics only ever need their newest payload: a pose that changed twice while the
broker was slow is sent once, as it is now. Past `max_entries` distinct topics the longest-waiting one
is dropped (and counted): memory stays bounded whatever the broker does, and the next (re)connect
republishes every pose the station holds anyway.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass


@dataclass(slots=True)
class OutboxStats:
    offered: int = 0
    conflated: int = 0  # waiting payloads replaced by a newer one of the same topic
    dropped: int = 0  # waiting payloads thrown away because the outbox was full


class Outbox:
    def __init__(self, max_entries: int) -> None:
        if max_entries < 1:
            raise ValueError("max_entries must be at least 1")
        self.max_entries = max_entries
        self.stats = OutboxStats()
        self._pending: OrderedDict[str, bytes] = OrderedDict()

    def __len__(self) -> int:
        return len(self._pending)

    def put(self, topic: str, payload: bytes) -> None:
        """Queue `payload` for `topic`, replacing a waiting one; drops the oldest topic when full."""
        self.stats.offered += 1
        if topic in self._pending:
            del self._pending[topic]  # re-queued at the end: the newest change goes out last
            self.stats.conflated += 1
        self._pending[topic] = payload
        while len(self._pending) > self.max_entries:
            self._pending.popitem(last=False)
            self.stats.dropped += 1

    def take(self) -> tuple[str, bytes] | None:
        """The longest-waiting message, removed; None when empty."""
        if not self._pending:
            return None
        return self._pending.popitem(last=False)

    def clear(self) -> None:
        self._pending.clear()

    def peek_all(self) -> list[tuple[str, bytes]]:
        return list(self._pending.items())
