"""The hook through which a driver's owner supervises the driver's background work.

A driver with a loop of its own (the reader poller's rounds, a camera's capture thread) takes an
optional `spawn` when started: a function that runs a coroutine function as a named task and
restarts it when it raises (the service passes `app.service.supervisor.Supervisor.spawn`: log with
traceback once, count, mark `/readyz` unhealthy, back off). Without one the driver starts the work
itself, as a plain task or thread. drivers/ never imports app/, so the contract is this type alone.
"""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable

LoopFactory = Callable[[], Awaitable[None]]
# spawn(name, factory) -> the task that runs factory() (again after each failure) until cancelled.
Spawn = Callable[[str, LoopFactory], "asyncio.Task[None]"]
