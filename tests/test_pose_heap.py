"""app.pose.heap: frame-sized buffers freed by one frame serve the next without new page faults.

Each case runs in its own interpreter (the thresholds are process-wide and cannot be unset): three
frame-sized float images are made, written and freed, as a local pass does, then made again; the
second round's minor page faults are counted.
"""

from __future__ import annotations

import subprocess
import sys

import pytest

SCRIPT = """
import resource, sys
import numpy as np
if sys.argv[1] == "keep":
    from app.pose.heap import keep_frame_buffers
    assert keep_frame_buffers() and keep_frame_buffers()
def frame_pass():
    images = [np.empty((1080, 1920), np.float32) for _ in range(3)]
    for im in images:
        im.fill(1.0)
    return float(sum(im[0, 0] for im in images))
frame_pass()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
frame_pass()
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _faults(mode: str) -> int:
    out = subprocess.run(
        [sys.executable, "-c", SCRIPT, mode], capture_output=True, text=True, timeout=60, check=True
    )
    return int(out.stdout.strip())


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_freed_frame_buffers_are_reused_without_page_faults() -> None:
    pages = 3 * 1080 * 1920 * 4 // 4096  # about 6,000 pages of 4 KiB
    default, kept = _faults("default"), _faults("keep")
    # glibc's default hands the freed images back to the kernel: the second round faults them in again.
    assert default > pages // 10
    assert kept < pages // 50
