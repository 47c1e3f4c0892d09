"""A thread pool whose threads never hold up the process's exit.

`concurrent.futures.ThreadPoolExecutor` joins its worker threads when the interpreter exits, and
`asyncio.run` joins the default executor, so one OpenCV call that runs for minutes (a hostile
upload) kept a stopped service alive until `kill -9`. OpenCV calls cannot be interrupted; the only
bounded shutdown is not to wait for them. `DaemonExecutor` runs jobs on daemon threads and
`shutdown()` never joins them: queued jobs are cancelled, running ones are abandoned (their results
go nowhere). Its queue is bounded by the callers (the orchestrator queues each EPC once; uploads
take a slot first), so it is a plain `queue.SimpleQueue`.
"""

from __future__ import annotations

import queue
import threading
import weakref
from collections.abc import Callable
from concurrent.futures import Executor, Future
from typing import Any

# Every pool alive in this process, so that the CLI can tell at exit whether a job is still running.
_pools: weakref.WeakSet[DaemonExecutor] = weakref.WeakSet()


def running_jobs() -> int:
    """Jobs still running on any DaemonExecutor of this process (abandoned ones included)."""
    return sum(pool.busy for pool in list(_pools))


class DaemonExecutor(Executor):
    def __init__(self, max_workers: int, thread_name_prefix: str = "worker") -> None:
        if max_workers < 1:
            raise ValueError("max_workers must be at least 1")
        _pools.add(self)
        self._jobs: queue.SimpleQueue[
            tuple[Future[Any], Callable[..., Any], tuple[Any, ...], dict[str, Any]] | None
        ]
        self._jobs = queue.SimpleQueue()
        self._closed = False
        self._lock = threading.Lock()
        self.busy = 0  # jobs running now
        self._threads = [
            threading.Thread(target=self._work, name=f"{thread_name_prefix}_{i}", daemon=True)
            for i in range(max_workers)
        ]
        for t in self._threads:
            t.start()

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future[Any]:
        with self._lock:
            if self._closed:
                raise RuntimeError("cannot submit after shutdown")
            fut: Future[Any] = Future()
            self._jobs.put((fut, fn, args, kwargs))
            return fut

    def _work(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            self._run(*job)
            # One call per job, so that an idle thread keeps nothing of its last job alive (its
            # arguments and result: a decoded 40 Mpx image is 120 MB).
            del job

    def _run(
        self, fut: Future[Any], fn: Callable[..., Any], args: tuple[Any, ...], kwargs: dict[str, Any]
    ) -> None:
        if not fut.set_running_or_notify_cancel():
            return
        with self._lock:
            self.busy += 1
        try:
            result = fn(*args, **kwargs)
        except BaseException as exc:  # handed to the awaiting side, which decides what it means
            fut.set_exception(exc)
        else:
            fut.set_result(result)
        finally:
            with self._lock:
                self.busy -= 1

    def shutdown(self, wait: bool = False, *, cancel_futures: bool = True) -> None:
        """Stop taking jobs and cancel the queued ones; running jobs are never waited for."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        if cancel_futures:
            while True:
                try:
                    job = self._jobs.get_nowait()
                except queue.Empty:
                    break
                if job is not None:
                    job[0].cancel()
        for _ in self._threads:
            self._jobs.put(None)
