"""Frame-sized buffers kept by the C heap from one frame to the next (glibc), not faulted in anew.

A frame's passes allocate images of the frame's size and free them again: the grey image, binary
images, and the local pass's float level and grey images (4 bytes a pixel: 1.2 MB at 640x480, 8 MB
at 1920x1080). glibc hands the top of its heap back to the kernel as soon as more than its trim
threshold lies free there, and by default that threshold follows the largest block freed so far
(twice it). A pass that frees a few frame-sized images at once exceeds it, so the next pass's
images are new pages that the kernel zeroes one page fault at a time: 580 faults a frame on the
shelf set at 640x480, 1,400-1,700 at 1920x1080, and a fault costs about 8 µs on this project's
virtual machine (benchmarks/bench_pose.py), a quarter of the shelf frames' time.

`keep_frame_buffers()` pins the two thresholds where glibc's dynamic rule tops out (blocks under
32 MB come from the heap, 64 MB free at its top before any goes back), so the same pages serve frame
after frame. The memory is not lost: the service hands every arena's free pages back once a minute
(`app.service.memory.trim_native_heap`); a one-shot command gives it all back at exit. Called once
per process by those that pose frames (the service, `rfid-pose detect`, the pose benchmarks); not
glibc (musl, macOS): nothing is changed.
"""

from __future__ import annotations

import ctypes
import logging
import threading

from app.libc import glibc_function

log = logging.getLogger(__name__)

# glibc's malloc.h
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD = 32 * 1024 * 1024  # glibc's ceiling for its dynamic mmap threshold on 64-bit
TRIM_THRESHOLD = 2 * MMAP_THRESHOLD  # its dynamic trim threshold at that ceiling

_lock = threading.Lock()
_done: bool | None = None


def keep_frame_buffers() -> bool:
    """Set glibc's trim and mmap thresholds (see the module docstring) once per process; True when
    they are set (now or before), False where the C library is not glibc."""
    global _done
    with _lock:
        if _done is None:
            _done = _set_thresholds()
        return _done


def _set_thresholds() -> bool:
    mallopt = glibc_function("mallopt", [ctypes.c_int, ctypes.c_int], ctypes.c_int)
    if mallopt is None:
        log.debug("no glibc mallopt here: the C heap keeps its own thresholds")
        return False
    ok = mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD) == 1 and mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD) == 1
    log.debug("C heap: blocks under %d MB kept between frames: %s", MMAP_THRESHOLD >> 20, ok)
    return bool(ok)
