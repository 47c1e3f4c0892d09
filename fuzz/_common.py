"""What every harness shares: run under atheris when it is there, replay files otherwise.

A harness module defines `test_one_input(data: bytes)`, which returns normally for any input and
raises (AssertionError or anything unexpected) only for a bug. `main(test_one_input, targets)` is its
command line: with atheris installed it is libFuzzer's (`-runs=N`, `-max_total_time=S`, corpus
directories, `-dict=`...), with the target modules instrumented for coverage (imported under
`instrumented()`); the files given as arguments without atheris are simply replayed.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


def split_points(data: bytes) -> tuple[bytes, list[int]]:
    """The first byte says how many of the next bytes are chunk sizes (1..64 each): a fuzzer can
    then explore where a stream is cut as well as what it holds."""
    if not data:
        return b"", []
    n = min(data[0] & 0x0F, len(data) - 1)
    sizes = [(b & 0x3F) + 1 for b in data[1 : 1 + n]]
    return data[1 + n :], sizes


def chunks(payload: bytes, sizes: list[int]) -> list[bytes]:
    out, i = [], 0
    for size in sizes:
        out.append(payload[i : i + size])
        i += size
    out.append(payload[i:])
    return out


def instrumented(as_script: bool) -> Any:
    """Around the harness's imports of its targets: atheris instruments the project's modules
    imported inside it for coverage (modules imported before are not, so the targets must be
    imported here first). A no-op when the harness is imported (the CI replay) or atheris is
    missing."""
    if not as_script:
        return contextlib.nullcontext()
    try:
        import atheris
    except ImportError:
        return contextlib.nullcontext()
    return atheris.instrument_imports(include=["app", "drivers"])


def main(test_one_input: Callable[[bytes], None]) -> None:
    try:
        import atheris
    except ImportError:
        files = [Path(a) for a in sys.argv[1:] if not a.startswith("-")]
        for path in files:
            for f in sorted(path.rglob("*")) if path.is_dir() else [path]:
                if f.is_file():
                    test_one_input(f.read_bytes())
        print(f"atheris is not installed: replayed {len(files)} path(s) only", file=sys.stderr)
        return
    atheris.Setup(sys.argv, test_one_input)
    atheris.Fuzz()
