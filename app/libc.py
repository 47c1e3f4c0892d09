"""glibc's functions through ctypes, for tuning the C heap (`app.service.memory`, `app.pose.heap`):
None where the C library is not glibc (musl, macOS), and the caller then leaves the heap alone."""

from __future__ import annotations

import ctypes
import ctypes.util
from typing import Any


def glibc_function(name: str, argtypes: list[Any], restype: Any) -> Any | None:
    """The C library's `name` with its argument and result types set, or None when there is none."""
    lib = ctypes.util.find_library("c")
    if lib is None:
        return None
    try:
        fn = getattr(ctypes.CDLL(lib), name)
    except (OSError, AttributeError):  # not glibc
        return None
    fn.argtypes, fn.restype = argtypes, restype
    return fn
