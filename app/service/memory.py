"""Flat pauses and flat RSS over weeks: two things the soak (benchmarks/soak.py --probe) found.

**Garbage-collector pauses.** A full (generation 2) collection walks every tracked object, and
after start-up that is ~90,000 of them (modules, OpenCV and numpy wrappers, pydantic and FastAPI
schemas), none of which ever becomes garbage. One took 140-190 ms on the shared 2-core machine, and
it holds the GIL: the event loop, and every thread with it, stood still that long, which is what
the loop-lag p99 above 20 ms was. `freeze_startup_objects()` collects once and then moves every
object alive into the permanent generation (`gc.freeze()`, as CPython's docs advise for long-lived
servers), so later full collections only walk what was allocated since: well under a millisecond.
Objects that become garbage later are still collected; only those alive at start-up are exempt,
and they live as long as the process anyway. Once per process (tests start many apps in one).

**Native heap growth.** Python's own memory is flat after warm-up (tracemalloc: 2.5-5.4 MB traced,
no growing allocation site), but RSS crept up a few MB per hour: frames and uploads are decoded by
OpenCV into multi-megabyte buffers on several threads, and glibc keeps freed memory in each
thread's arena instead of returning it. `trim_native_heap()` (a supervised loop) calls glibc's
`malloc_trim(0)` once a minute, in a worker thread, which hands free pages of every arena back to
the kernel. Not glibc (musl, macOS): nothing to do, said once at debug level.
"""

from __future__ import annotations

import asyncio
import ctypes
import gc
import logging
import os
from collections.abc import Callable

from app.libc import glibc_function

log = logging.getLogger(__name__)

TRIM_INTERVAL_S = 60.0

_frozen = False


def freeze_startup_objects() -> bool:
    """Collect, then exempt every object alive now from later collections; True the first time."""
    global _frozen
    if _frozen:
        return False
    _frozen = True
    gc.collect()
    gc.freeze()
    log.debug("gc: %d start-up objects frozen", gc.get_freeze_count())
    return True


def _malloc_trim() -> Callable[[int], int] | None:
    trim: Callable[[int], int] | None = glibc_function("malloc_trim", [ctypes.c_size_t], ctypes.c_int)
    return trim


def _rss_bytes() -> int:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except OSError:
        return 0


async def trim_native_heap(interval_s: float = TRIM_INTERVAL_S) -> None:
    """Forever: every `interval_s`, give the C heap's free pages back to the kernel."""
    trim = _malloc_trim()
    if trim is None:
        log.debug("no glibc malloc_trim here: the native heap is left as it is")
        return
    while True:
        await asyncio.sleep(interval_s)
        before = _rss_bytes()
        await asyncio.to_thread(trim, 0)  # walks every arena: milliseconds, not for the loop
        log.debug("malloc_trim: RSS %.1f -> %.1f MB", before / 1e6, _rss_bytes() / 1e6)
