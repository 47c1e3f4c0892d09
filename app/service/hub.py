"""Websocket fan-out: one bounded, conflating mailbox per client, keyed by EPC, newest pose wins.

`publish` never waits: it drops the pose's JSON (serialised once for all clients) into each
subscribed client's mailbox, replacing any older undelivered pose of the same EPC. Each client has its
own sender task, so a client that reads slowly only makes its own mailbox conflate; the others are
not slowed. A mailbox holds at most one entry per EPC, so memory is bounded by the number of EPCs,
and by `max_pending` on top. A client whose oldest undelivered update has waited longer than
`max_lag_s` (it stopped reading, its TCP window is full) is told to go with close code 1013
("try again later") by the watchdog.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Awaitable, Callable, Iterable
from dataclasses import dataclass, field

log = logging.getLogger(__name__)

CLOSE_TRY_AGAIN_LATER = 1013
CONTROL = "\x00"  # mailbox keys of non-pose messages start with this; no EPC can


@dataclass(slots=True)
class HubStats:
    clients: int = 0
    connected_total: int = 0
    published: int = 0
    delivered: int = 0
    conflated: int = 0
    closed_slow: int = 0
    refused: int = 0  # connections refused over RFID_POSE_WS__MAX_CLIENTS


@dataclass(eq=False)
class Client:
    """One websocket's mailbox. `subscription` None means every EPC."""

    max_pending: int
    name: str = "client"
    subscription: frozenset[str] | None = None
    pending: dict[str, str] = field(default_factory=dict)
    oldest_pending_at: float | None = None
    wake: asyncio.Event = field(default_factory=asyncio.Event)
    close_requested: asyncio.Event = field(default_factory=asyncio.Event)
    close_code: int | None = None
    close_reason: str = ""
    delivered: int = 0
    conflated: int = 0

    def wants(self, epc: str) -> bool:
        return self.subscription is None or epc in self.subscription

    def offer(self, epc: str, message: str, now: float) -> int:
        """Queue `message`; returns 1 if it replaced an undelivered one (conflation), else 0."""
        replaced = epc in self.pending
        if replaced:
            del self.pending[epc]  # re-insert at the end: the mailbox stays in order of last change
        self.pending[epc] = message
        if self.oldest_pending_at is None:
            self.oldest_pending_at = now
        self.wake.set()
        if replaced:
            self.conflated += 1
        return int(replaced)

    def take(self) -> list[str]:
        """Everything pending, oldest change first; empties the mailbox."""
        messages = list(self.pending.values())
        self.pending.clear()
        self.oldest_pending_at = None
        self.wake.clear()
        return messages

    def request_close(self, code: int, reason: str) -> None:
        if self.close_code is None:
            self.close_code = code
            self.close_reason = reason
        self.wake.set()
        self.close_requested.set()

    def subscribe(self, epcs: Iterable[str] | None) -> None:
        """Change the filter; undelivered poses of EPCs no longer wanted are dropped."""
        self.subscription = None if epcs is None else frozenset(epcs)
        for key in [k for k in self.pending if not k.startswith(CONTROL) and not self.wants(k)]:
            del self.pending[key]

    def control(self, key: str, message: str, now: float) -> None:
        """Queue a non-pose message (snapshot, error); conflated with the previous one of its key."""
        self.offer(CONTROL + key, message, now)

    def drop_control(self, key: str) -> None:
        """Withdraw an undelivered non-pose message (a truncation notice a newer snapshot outdates)."""
        self.pending.pop(CONTROL + key, None)
        if not self.pending:
            self.oldest_pending_at = None

    @property
    def closing(self) -> bool:
        return self.close_code is not None


class Hub:
    def __init__(
        self, *, max_lag_s: float = 5.0, max_pending: int = 10_000, check_interval_s: float = 0.25
    ) -> None:
        self.max_lag_s = max_lag_s
        self.max_pending = max_pending
        self.check_interval_s = check_interval_s
        self.stats = HubStats()
        self._clients: set[Client] = set()
        self._watchdog: asyncio.Task[None] | None = None

    @property
    def clients(self) -> frozenset[Client]:
        return frozenset(self._clients)

    def register(self, name: str = "client", subscription: Iterable[str] | None = None) -> Client:
        client = Client(
            max_pending=self.max_pending,
            name=name,
            subscription=None if subscription is None else frozenset(subscription),
        )
        self._clients.add(client)
        self.stats.clients = len(self._clients)
        self.stats.connected_total += 1
        return client

    def unregister(self, client: Client) -> None:
        self._clients.discard(client)
        self.stats.clients = len(self._clients)

    def publish(self, epc: str, message: str) -> None:
        """Hand one pose (already JSON) to every client that wants it; never blocks."""
        now = time.monotonic()
        self.stats.published += 1
        conflated = 0
        for client in self._clients:
            if client.closing or not client.wants(epc):
                continue
            conflated += client.offer(epc, message, now)
            if len(client.pending) > client.max_pending:
                self._close_slow(client, f"more than {client.max_pending} undelivered EPCs")
        self.stats.conflated += conflated

    def delivered(self, client: Client, count: int) -> None:
        client.delivered += count
        self.stats.delivered += count

    def _close_slow(self, client: Client, why: str) -> None:
        if client.closing:
            return
        self.stats.closed_slow += 1
        log.warning(
            "websocket %s is too far behind (%s): closing it with %d", client.name, why, CLOSE_TRY_AGAIN_LATER
        )
        client.request_close(CLOSE_TRY_AGAIN_LATER, "too far behind")
        client.pending.clear()  # it will never get them; free the memory now

    def check_lag(self, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        for client in list(self._clients):
            since = client.oldest_pending_at
            if since is not None and now - since > self.max_lag_s and not client.closing:
                self._close_slow(client, f"an update waited {now - since:.1f} s")

    async def _watch(self) -> None:
        while True:
            await asyncio.sleep(self.check_interval_s)
            self.check_lag()

    def start(self, spawn: Callable[[str, Callable[[], Awaitable[None]]], object] | None = None) -> None:
        """Start the lag watchdog; `spawn(name, loop)` runs it under a supervisor instead (it then
        owns the task and stops it)."""
        if spawn is not None:
            spawn("ws lag watchdog", self._watch)
        elif self._watchdog is None:
            self._watchdog = asyncio.create_task(self._watch(), name="ws lag watchdog")

    async def close(self) -> None:
        for client in list(self._clients):
            client.request_close(1001, "server shutting down")
        if self._watchdog is not None:
            self._watchdog.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._watchdog
            self._watchdog = None
