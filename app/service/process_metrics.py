"""Scrape-time gauges of the service process itself: asyncio tasks, threads, open file descriptors.

They are what a leak shows up in first (a task started per request and never finished, a socket
never closed), so the soak benchmark (benchmarks/soak.py) and an operator's dashboard read them
from /metrics. Called by the metrics collector, which runs on the event loop (the /metrics route is
async), so `asyncio.all_tasks()` sees the service's loop.
"""

from __future__ import annotations

import asyncio
import os
import threading
from collections.abc import Iterator
from typing import Any

from app.service.metrics import gauge


def open_fds() -> int | None:
    """Open file descriptors of this process (Linux /proc; None elsewhere)."""
    try:
        return len(os.listdir("/proc/self/fd"))
    except OSError:
        return None


def process_gauges() -> Iterator[Any]:
    try:
        tasks = len(asyncio.all_tasks())
    except RuntimeError:  # no running loop: a scrape from a worker thread
        tasks = None
    if tasks is not None:
        yield gauge("asyncio_tasks", "asyncio tasks alive on the service's event loop", tasks)
    yield gauge("threads", "threads of the service process", threading.active_count())
    fds = open_fds()
    if fds is not None:
        yield gauge("open_fds", "open file descriptors of the service process", fds)
