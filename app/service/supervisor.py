"""Supervised background loops: a loop that raises is logged, counted, reported and restarted.

Without this an exception ends an `asyncio.create_task` loop silently (the reader rounds stop, the
service keeps answering 200), and the exception resurfaces only at shutdown, where it used to abort
the teardown. Each loop given to `Supervisor.spawn` runs in its own task; when it raises:

- the exception is logged with its traceback the first time (a repeat of the same error in the same
  episode is one line), and counted (`failures[name]`, exported as `rfid_pose_task_failures`);
- the loop is marked failing (`healthy` is False, `describe()` says which and why), which `/readyz`
  reports as its `tasks` component;
- the loop is started again after a back-off that doubles from `initial_backoff_s` up to
  `max_backoff_s`; a restarted loop that runs `stable_after_s` without failing is healthy again and
  its back-off starts over.

A loop that returns is finished (logged at info, not restarted). `stop()` cancels every loop and
waits for them; it never raises whatever the loops did, so teardown can go on to close the parts.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

log = logging.getLogger(__name__)

LoopFactory = Callable[[], Awaitable[None]]


@dataclass
class LoopState:
    """What one supervised loop is doing, for `/readyz` and `/metrics`."""

    name: str
    state: str = "running"  # running | failing (waiting to restart) | finished | stopped
    failures: int = 0
    restarts: int = 0
    last_error: str | None = None
    healthy: bool = True
    since: float = field(default_factory=time.monotonic)


class Supervisor:
    def __init__(
        self,
        *,
        initial_backoff_s: float = 0.1,
        max_backoff_s: float = 5.0,
        stable_after_s: float = 2.0,
        on_failure: Callable[[str, BaseException], None] | None = None,
    ) -> None:
        self.initial_backoff_s = initial_backoff_s
        self.max_backoff_s = max_backoff_s
        self.stable_after_s = stable_after_s
        self.on_failure = on_failure
        self.loops: dict[str, LoopState] = {}
        self._tasks: dict[str, asyncio.Task[None]] = {}

    def spawn(self, name: str, factory: LoopFactory) -> asyncio.Task[None]:
        """Run `factory()` (a coroutine function: the loop) under supervision, as task `name`."""
        if name in self._tasks and not self._tasks[name].done():
            raise ValueError(f"a loop named {name!r} is already supervised")
        self.loops[name] = LoopState(name)
        task = asyncio.create_task(self._supervise(name, factory), name=f"supervised {name}")
        self._tasks[name] = task
        return task

    @property
    def healthy(self) -> bool:
        return all(s.healthy for s in self.loops.values())

    def describe(self) -> str:
        failing = [s for s in self.loops.values() if not s.healthy]
        if not failing:
            return f"{len(self.loops)} loops running"
        return "; ".join(f"{s.name} failed {s.failures}x, last: {s.last_error}" for s in failing)

    def info(self) -> dict[str, Any]:
        return {
            s.name: {
                "state": s.state,
                "failures": s.failures,
                "restarts": s.restarts,
                "last_error": s.last_error,
            }
            for s in self.loops.values()
        }

    async def _supervise(self, name: str, factory: LoopFactory) -> None:
        st = self.loops[name]
        backoff = self.initial_backoff_s
        last_logged: str | None = None
        while True:
            st.state = "running"
            inner = asyncio.create_task(_run(factory), name=name)
            try:
                done, _ = await asyncio.wait({inner}, timeout=self.stable_after_s)
                if not done and not st.healthy:
                    st.healthy, st.since = True, time.monotonic()
                    backoff, last_logged = self.initial_backoff_s, None
                    log.info("loop %r running again after %d restart(s)", name, st.restarts)
                await inner
            except asyncio.CancelledError:
                inner.cancel()
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await inner
                st.state = "stopped"
                raise
            except Exception as exc:
                st.failures += 1
                st.last_error = f"{type(exc).__name__}: {exc}"
                if st.healthy:
                    st.healthy, st.since = False, time.monotonic()
                if st.last_error != last_logged:
                    log.error("loop %r failed; restarting in %.2g s", name, backoff, exc_info=exc)
                    last_logged = st.last_error
                else:
                    log.warning(
                        "loop %r failed again (%s); restarting in %.2g s", name, st.last_error, backoff
                    )
                if self.on_failure is not None:
                    self.on_failure(name, exc)
                st.state = "failing"
                await asyncio.sleep(backoff)
                backoff = min(backoff * 2, self.max_backoff_s)
                st.restarts += 1
                continue
            st.state = "finished"
            log.info("loop %r finished", name)
            return

    async def stop(self) -> None:
        """Cancel every loop and wait for it; never raises (the loops' errors were logged already)."""
        tasks = list(self._tasks.values())
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        self._tasks.clear()


class SupervisorHealth:
    """The supervisor seen as one more component of `/readyz` ("tasks"): down while a loop fails.

    Quacks like the orchestrator's other health entries (`ok`, `detail`, `since`, `set`), computed
    from the supervisor instead of stored, so a failing health loop cannot leave it stale."""

    def __init__(self, supervisor: Supervisor) -> None:
        self.supervisor = supervisor

    @property
    def ok(self) -> bool:
        return self.supervisor.healthy

    @property
    def detail(self) -> str:
        return self.supervisor.describe()

    @property
    def since(self) -> float:
        states = self.supervisor.loops.values()
        failing = [s.since for s in states if not s.healthy]
        return min(failing) if failing else max((s.since for s in states), default=time.monotonic())

    def set(self, ok: bool, detail: str) -> bool:
        return False  # computed, never set


async def _run(factory: LoopFactory) -> None:
    await factory()


async def close_all(
    closers: Sequence[tuple[str, Callable[[], Awaitable[Any]]]], *, timeout_s: float = 5.0
) -> None:
    """Await each closer in turn, bounded; one that raises or hangs is logged and the rest still run."""
    for name, close in closers:
        try:
            async with asyncio.timeout(timeout_s):
                await close()
        except TimeoutError:
            log.error("closing %s took longer than %.3g s; left behind", name, timeout_s)
        except Exception:
            log.exception("closing %s failed", name)
