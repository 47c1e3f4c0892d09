"""The poll loop around a Reader: rounds at a steady period, recovery from every fault, quiet logs.

`ReaderPoller` connects, runs one inventory round every `poll_interval_s` (start to start) and
hands each round's reads (a streaming reader's `inventory()` paces itself and is called back to
back, see `Reader.streaming`; an empty list is a round too: it tells presence tracking that nothing
was seen) to a callback and/or to `async for` consumers. On a ReaderError it waits a capped
exponential backoff with jitter, reopens the port when the error says the link is suspect, and
carries on; it only stops when stopped or cancelled.

Logging is per episode: the first failure of an outage is a warning, retries are debug, the
recovery is one info line with the outage's length and what failed. Line noise inside rounds that
still succeed (bad checksums, garbage, stale frames…) is likewise one warning per noisy stretch.
"""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import logging
import random
import time
from collections import Counter
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any

from drivers.readers.base import Reader, ReaderDisconnected, ReaderError, ReaderStatus, TagRead
from drivers.supervision import Spawn

log = logging.getLogger(__name__)

RoundCallback = Callable[[list[TagRead]], Awaitable[Any] | Any]

# Error kinds that rounds survive: counted by drivers without failing the round.
NOISE_KINDS = frozenset(
    {
        "checksum",
        "garbage",
        "stale",
        "wrong_address",
        "unexpected",
        "unsupported_epc",
        "overflow",
        "antenna_fault",
        "bad_frame",
        "oversized",
        "unknown_antenna",
    }
)


class _InternalError(ReaderError):
    kind = "internal"


class ReaderPoller:
    def __init__(
        self,
        reader: Reader,
        *,
        poll_interval_s: float | None = None,
        backoff_initial_s: float = 0.05,
        backoff_max_s: float = 5.0,
        jitter: float = 0.5,
        on_round: RoundCallback | None = None,
        queue_size: int = 16,
        quiet_after_s: float = 30.0,
        rng: random.Random | None = None,
    ) -> None:
        """`jitter` is the fraction by which a backoff delay is randomly shortened (0 = none), so
        that readers that failed together do not retry in lockstep; delays never exceed
        `backoff_max_s`. `queue_size` bounds the rounds waiting for a slow `async for` consumer:
        beyond it the oldest round is dropped and counted as "dropped_rounds"."""
        if backoff_initial_s <= 0 or backoff_max_s < backoff_initial_s or not 0 <= jitter < 1:
            raise ValueError("need 0 < backoff_initial_s <= backoff_max_s and 0 <= jitter < 1")
        self.reader = reader
        self.poll_interval_s = reader.settings.poll_interval_s if poll_interval_s is None else poll_interval_s
        self.backoff_initial_s = backoff_initial_s
        self.backoff_max_s = backoff_max_s
        self.jitter = jitter
        self.on_round = on_round
        self.quiet_after_s = quiet_after_s
        self._rng = rng or random.Random()
        self._queues: list[asyncio.Queue[list[TagRead] | None]] = []
        self._queue_size = queue_size
        self._task: asyncio.Task[None] | None = None
        self._counts: Counter[str] = Counter()
        self._failures = 0  # consecutive failed attempts
        self._outage_since: float | None = None
        self._outage_kinds: Counter[str] = Counter()
        self._noise_seen: dict[str, int] = {}
        self._noisy_until: float | None = None
        self._callback_failing = False
        self._had_link = False  # the last round succeeded, so a dead link now is a fresh loss
        self._last_ok_at: float | None = None

    # Lifecycle ------------------------------------------------------------------------------------

    @property
    def running(self) -> bool:
        return self._task is not None and not self._task.done()

    def start(self, spawn: Spawn | None = None) -> None:
        """Run the poll loop in the background. With `spawn` (see drivers.supervision) the owner runs
        it, so that a bug that escapes the loop is reported and the loop restarted; without, it is a
        plain task, whose end by an exception is logged here."""
        if self.running:
            return
        if spawn is not None:
            self._task = spawn(f"reader poller {self.reader.url}", self.run)
            return
        self._task = asyncio.get_running_loop().create_task(self.run(), name=f"poll {self.reader.url}")
        self._task.add_done_callback(self._ended)

    def _ended(self, task: asyncio.Task[None]) -> None:
        if not task.cancelled() and task.exception() is not None:
            log.error("reader %s: poll loop ended by an error; no more rounds", self.reader.url,
                      exc_info=task.exception())

    async def stop(self) -> None:
        task, self._task = self._task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        await self.reader.close()
        for q in self._queues:
            self._put(q, None)

    async def __aenter__(self) -> ReaderPoller:
        self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    def __aiter__(self) -> AsyncIterator[list[TagRead]]:
        return self._iterate()

    async def _iterate(self) -> AsyncIterator[list[TagRead]]:
        """Each round from now on; starts the poller if needed; ends when the poller stops."""
        q: asyncio.Queue[list[TagRead] | None] = asyncio.Queue(self._queue_size)
        self._queues.append(q)
        try:
            self.start()
            while True:
                reads = await q.get()
                if reads is None:
                    return
                yield reads
        finally:
            self._queues.remove(q)

    def status(self) -> ReaderStatus:
        st = self.reader.status()
        for kind, n in self._counts.items():
            st.errors[kind] = st.errors.get(kind, 0) + n
        return st

    @property
    def outage_since(self) -> float | None:
        """time.monotonic() when the current outage began, None while rounds succeed."""
        return self._outage_since

    # The loop -------------------------------------------------------------------------------------

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        next_start = loop.time()
        while True:
            delay = await self._attempt()
            if delay is None and self.reader.streaming:
                next_start = loop.time()  # the reader paces itself (see Reader.streaming)
                await asyncio.sleep(0)
            elif delay is None:
                next_start = max(next_start + self.poll_interval_s, loop.time())
                await asyncio.sleep(next_start - loop.time())
            else:
                await asyncio.sleep(delay)
                next_start = loop.time()

    async def _attempt(self) -> float | None:
        """Connect if needed and run one round; None on success, else the backoff delay."""
        reader = self.reader
        if self._had_link and not reader.connected:
            # Lost between rounds (the driver counted it as it happened): an outage all the same.
            self._had_link = False
            why = (reader.status().last_error or "link lost").removeprefix(f"{ReaderDisconnected.kind}: ")
            return self._failed(ReaderDisconnected(why))
        try:
            if not reader.connected:
                await reader.connect()
            reads = await reader.inventory()
        except ReaderError as exc:
            self._had_link = False
            self._note_noise()
            return self._failed(exc)
        except Exception as exc:
            # A driver bug, not a reader fault: it must not stop the polling either. Logged with
            # its traceback once per outage (_failed logs the first failure), then retried.
            self._had_link = False
            self._counts["internal"] += 1
            if self._outage_since is None:
                log.exception("reader %s: driver failed unexpectedly", self.reader.url)
            await reader.close()
            return self._failed(_InternalError(f"{type(exc).__name__}: {exc}"))
        self._had_link = True
        self._recovered()
        self._note_noise()
        await self._deliver(reads)
        return None

    def _failed(self, exc: ReaderError) -> float:
        self._failures += 1
        self._outage_kinds[exc.kind] += 1
        now = time.monotonic()
        delay = min(self.backoff_max_s, self.backoff_initial_s * 2 ** min(self._failures - 1, 60))
        delay *= 1 - self.jitter * self._rng.random()
        if self._outage_since is None:
            # The outage began after the last good round (a timeout is noticed only at its end).
            self._outage_since = self._last_ok_at if self._last_ok_at is not None else now
            log.warning(
                "reader %s at %s: %s: %s; retrying with backoff (up to %g s)",
                self.reader.protocol,
                self.reader.url,
                exc.kind,
                exc,
                self.backoff_max_s,
            )
        else:
            log.debug(
                "reader %s: attempt %d failed (%s: %s); next in %.3f s",
                self.reader.url,
                self._failures,
                exc.kind,
                exc,
                delay,
            )
        return delay

    def _recovered(self) -> None:
        if self._outage_since is not None:
            kinds = ", ".join(f"{k}×{n}" for k, n in sorted(self._outage_kinds.items()))
            log.info(
                "reader %s at %s: back after %.1f s (%d failed attempts: %s)",
                self.reader.protocol,
                self.reader.url,
                time.monotonic() - self._outage_since,
                self._failures,
                kinds,
            )
        self._failures = 0
        self._outage_since = None
        self._outage_kinds.clear()
        self._last_ok_at = time.monotonic()

    def _note_noise(self) -> None:
        errors = self.reader.status().errors
        grown = {
            k: errors[k] - self._noise_seen.get(k, 0)
            for k in NOISE_KINDS
            if errors.get(k, 0) > self._noise_seen.get(k, 0)
        }
        self._noise_seen = {k: errors.get(k, 0) for k in NOISE_KINDS}
        now = time.monotonic()
        if grown:
            what = ", ".join(f"{k} +{n}" for k, n in sorted(grown.items()))
            if self._noisy_until is None:
                log.warning(
                    "reader %s: line errors (%s); further ones logged at debug level", self.reader.url, what
                )
            else:
                log.debug("reader %s: line errors (%s)", self.reader.url, what)
            self._noisy_until = now + self.quiet_after_s
        elif self._noisy_until is not None and now >= self._noisy_until:
            log.info("reader %s: no line errors for %g s", self.reader.url, self.quiet_after_s)
            self._noisy_until = None

    async def _deliver(self, reads: list[TagRead]) -> None:
        for q in self._queues:
            self._put(q, reads)
        if self.on_round is None:
            return
        try:
            result = self.on_round(reads)
            if inspect.isawaitable(result):
                await result
        except Exception:
            # The consumer's bug must not stop the polling; log its first failure in a row in full.
            self._counts["callback"] += 1
            if not self._callback_failing:
                log.exception("reader %s: round callback failed (repeats logged at debug)", self.reader.url)
            else:
                log.debug("reader %s: round callback failed again", self.reader.url, exc_info=True)
            self._callback_failing = True
        else:
            self._callback_failing = False

    def _put(self, q: asyncio.Queue[list[TagRead] | None], item: list[TagRead] | None) -> None:
        if q.full():
            q.get_nowait()
            self._counts["dropped_rounds"] += 1
        q.put_nowait(item)
