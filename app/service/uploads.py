"""The bounded pool that `POST /detect` runs in: its own threads, never the live pipeline's.

An upload can cost far more than a camera frame (a 40 Mpx noise image ran the pose core for minutes
and, sharing the pose worker, stopped live posing). Here uploads get `workers` daemon threads of
their own (`app.service.threads`), and each request:

- is refused with 503 `busy` at once when `workers + max_waiting` uploads are running or waiting,
  and with 503 `shutting-down` once the service stops;
- waits for a slot and runs within one deadline (`deadline_s`, from the request's start): past it
  the request is 504 `detect-timeout`;
- is abandoned when its client disconnects (checked before it starts and while it runs): not
  started, or its result dropped.

OpenCV calls cannot be interrupted, so a call past its deadline goes on in its thread, and its slot
stays taken until it returns: the work in progress is bounded by `workers` whatever the clients do.
"""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import ctypes.util
import logging
from collections.abc import AsyncIterator, Awaitable, Callable
from concurrent.futures import Future
from typing import Any

from app.service.problems import ProblemError
from app.service.threads import DaemonExecutor

log = logging.getLogger(__name__)

IsGone = Callable[[], Awaitable[bool]]
POLL_S = 0.25  # how often a waiting or running upload checks its client and the deadline


class ClientGone(Exception):
    """The client disconnected; nobody is waiting for this upload's answer."""


def _malloc_trim() -> Callable[[], None]:
    """glibc keeps freed memory of big decoded images in per-thread arenas; trimming hands it back."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name) if name else None
        trim = libc.malloc_trim if libc is not None else None
    except (OSError, AttributeError):
        trim = None
    if trim is None:
        return lambda: None
    trim.argtypes = [ctypes.c_size_t]
    return lambda: trim(0)


_trim = _malloc_trim()


class Job:
    """One admitted upload: its slot, its deadline, and `run(fn, *args)` on the pool's threads."""

    def __init__(self, pool: UploadPool, deadline: float, is_gone: IsGone | None) -> None:
        self.pool = pool
        self.deadline = deadline
        self.is_gone = is_gone
        self._threads = 0  # calls of this job still running on a thread
        self._exited = False

    async def run(self, fn: Callable[..., Any], *args: Any) -> Any:
        await self.pool._check(self)
        loop = asyncio.get_running_loop()
        cfut: Future[Any] = self.pool.executor.submit(_trimmed, fn, *args)
        self._threads += 1

        def finished(_: Future[Any]) -> None:
            with contextlib.suppress(RuntimeError):  # the loop is gone: the process is exiting
                loop.call_soon_threadsafe(self._thread_done)

        cfut.add_done_callback(finished)
        afut = asyncio.wrap_future(cfut, loop=loop)
        try:
            while True:
                done, _ = await asyncio.wait({afut}, timeout=POLL_S)
                if done:
                    return afut.result()
                await self.pool._check(self)
        except BaseException:
            afut.cancel()  # the result is dropped; a call already running goes on in its thread
            raise

    def _thread_done(self) -> None:
        self._threads -= 1
        self._maybe_release()

    def _exit(self) -> None:
        self._exited = True
        self._maybe_release()

    def _maybe_release(self) -> None:
        if self._exited and self._threads == 0:
            self._exited = False  # release once
            self._threads = -1
            self.pool._release()


def _trimmed(fn: Callable[..., Any], *args: Any) -> Any:
    try:
        return fn(*args)
    finally:
        _trim()


class UploadPool:
    def __init__(self, *, workers: int = 1, deadline_s: float = 30.0, max_waiting: int = 4) -> None:
        self.workers = workers
        self.deadline_s = deadline_s
        self.max_waiting = max_waiting
        self.executor = DaemonExecutor(workers, thread_name_prefix="upload")
        self._loop = asyncio.get_running_loop()  # made in the lifespan; close_soon hands over to it
        self.waiting = 0  # admitted, waiting for a slot
        self.taken = 0  # slots held (a slot whose request timed out stays held until its call returns)
        self.closed = False
        self._freed = asyncio.Event()
        self.counts = {"done": 0, "busy": 0, "timed_out": 0, "abandoned": 0}

    @contextlib.asynccontextmanager
    async def job(self, is_gone: IsGone | None = None) -> AsyncIterator[Job]:
        """Admit one upload (or 503 at once), wait for its slot, hand it out; see the module doc."""
        if self.closed:
            raise ProblemError(503, "Shutting down", "the service is stopping", kind="shutting-down")
        if self.waiting + self.taken >= self.workers + self.max_waiting:
            self.counts["busy"] += 1
            raise ProblemError(
                503,
                "Busy",
                "too many images are being posed; try again shortly",
                kind="busy",
                headers={"Retry-After": "1"},
            )
        loop = asyncio.get_running_loop()
        job = Job(self, loop.time() + self.deadline_s, is_gone)
        self.waiting += 1
        try:
            while self.taken >= self.workers:
                self._freed.clear()
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(POLL_S):
                        await self._freed.wait()
                await self._check(job)
        except ClientGone:
            self.counts["abandoned"] += 1
            log.info("upload abandoned before it started: its client disconnected")
            raise
        except ProblemError as exc:
            if exc.status == 504:
                self.counts["timed_out"] += 1
            raise
        finally:
            self.waiting -= 1
        self.taken += 1
        try:
            yield job
            self.counts["done"] += 1
        except ClientGone:
            self.counts["abandoned"] += 1
            log.info("upload abandoned: its client disconnected")
            raise
        except ProblemError as exc:
            if exc.status == 504:
                self.counts["timed_out"] += 1
            raise
        finally:
            job._exit()

    async def _check(self, job: Job) -> None:
        """Raise when the job must not go on: shutting down (503), past its deadline (504), client gone."""
        if self.closed:
            raise ProblemError(503, "Shutting down", "the service is stopping", kind="shutting-down")
        if asyncio.get_running_loop().time() > job.deadline:
            raise ProblemError(
                504,
                "Detect timed out",
                f"the image was not posed within {self.deadline_s:g} s (RFID_POSE_HTTP__DETECT_TIMEOUT_S)",
                kind="detect-timeout",
            )
        if job.is_gone is not None and await job.is_gone():
            raise ClientGone()

    def _release(self) -> None:
        self.taken -= 1
        self._freed.set()

    def close_now(self) -> None:
        """Refuse new uploads, wake the waiting ones (they get 503), abandon running calls."""
        if self.closed:
            return
        self.closed = True
        self._freed.set()
        self.executor.shutdown(wait=False, cancel_futures=True)

    def close_soon(self) -> None:
        """`close_now` from anywhere (a signal handler, another thread): on the pool's loop."""
        with contextlib.suppress(RuntimeError):  # the loop is closed already: nothing left to close
            self._loop.call_soon_threadsafe(self.close_now)

    async def close(self) -> None:
        self.close_now()
