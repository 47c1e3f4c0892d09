"""`rfid-pose` with probes that say what blocks the event loop and what grows: the soak's debug mode.

    python benchmarks/soak_probe.py --report FILE [--stall-ms 20] [--tracemalloc] serve ...

Runs the CLI (`app.cli.main`) with:

- a **stall sampler**: the loop beats every 2 ms (a `call_later` chain); a watchdog thread that sees
  no beat for `--stall-ms` takes the loop thread's stack (`sys._current_frames`), every 5 ms while
  the stall lasts. Samples are counted by the innermost frame of the project (app/, drivers/) and the
  innermost frame of all, so the report names the code that held the loop and for about how long
  (samples x 5 ms). Cheap enough to leave the lag figures meaningful (one thread waking per 5 ms).
- with `--tracemalloc`, **allocation snapshots**: tracing starts at `--warm-s`, then one snapshot
  per `--snapshot-every-s`; the report lists what is still held by allocation site. tracemalloc
  slows the process down: the lag figures of such a run are not the service's.
- the duration of every garbage collection after the first 30 s (gc.callbacks; wall time, so on
  a loaded machine it includes time the process was not scheduled), and during stalls what
  the other threads' innermost project frames are (their Python code holds the GIL too).

The report (JSON) is rewritten every 10 s and at exit, so a killed run still leaves one.
benchmarks/soak.py `--probe` runs the service through this and prints the report's head.
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import json
import os
import sys
import threading
import time
import traceback
import tracemalloc
from collections import Counter
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

BEAT_S = 0.002
SAMPLE_S = 0.005
GC_WARM_S = 30.0  # collections are counted from then on
OURS = (str(REPO / "app") + os.sep, str(REPO / "drivers") + os.sep)


def _where(frame: traceback.FrameSummary) -> str:
    name = frame.filename
    for root in (str(REPO) + os.sep, *(p + os.sep for p in sys.path if p and p.endswith("-packages"))):
        if name.startswith(root):
            name = name[len(root) :]
            break
    return f"{name}:{frame.lineno} {frame.name}"


class StallSampler:
    def __init__(self, stall_s: float) -> None:
        self.stall_s = stall_s
        self.last_beat = time.monotonic()
        self.loop_thread: int | None = None
        self.by_ours: Counter[str] = Counter()
        self.by_leaf: Counter[str] = Counter()
        self.stacks: Counter[str] = Counter()
        self.others: Counter[str] = Counter()
        self.gc_ms: dict[int, list[float]] = {0: [], 1: [], 2: []}
        self._gc_start = 0.0
        self.started = time.monotonic()
        self.stalls = 0
        self.longest_s = 0.0
        self._in_stall = False

    def install(self, loop: asyncio.AbstractEventLoop) -> None:
        """Beat on `loop` while it runs (each loop the process runs: the CLI may run a short one first)."""
        first = self.loop_thread is None
        self.loop_thread = threading.get_ident()
        self.last_beat = time.monotonic()

        def beat() -> None:
            self.last_beat = time.monotonic()
            loop.call_later(BEAT_S, beat)

        loop.call_soon(beat)
        if first:
            threading.Thread(target=self._watch, name="stall sampler", daemon=True).start()

    def gc_callback(self, phase: str, info: dict[str, int]) -> None:
        if phase == "start":
            self._gc_start = time.perf_counter()
        elif time.monotonic() - self.started >= GC_WARM_S:  # start-up's collections are not steady state
            self.gc_ms[info["generation"]].append((time.perf_counter() - self._gc_start) * 1000)

    def idle(self) -> None:
        """No loop runs now (between two): what the thread does then is no stall."""
        self.last_beat = float("inf")

    def _watch(self) -> None:
        while True:
            time.sleep(SAMPLE_S)
            stalled = time.monotonic() - self.last_beat
            if not stalled >= self.stall_s:  # also False while idle (-inf)
                self._in_stall = False
                continue
            if not self._in_stall:
                self._in_stall = True
                self.stalls += 1
            self.longest_s = max(self.longest_s, stalled)
            frames = sys._current_frames()
            frame = frames.get(self.loop_thread or 0)
            if frame is None:
                continue
            for ident, other in frames.items():
                # What the other threads do meanwhile: Python code of theirs holds the GIL too.
                if ident not in (self.loop_thread, threading.get_ident()):
                    theirs = [f for f in traceback.extract_stack(other) if f.filename.startswith(OURS)]
                    if theirs:
                        self.others[_where(theirs[-1])] += 1
            stack = traceback.extract_stack(frame)
            ours = [f for f in stack if f.filename.startswith(OURS)]
            self.by_ours[_where(ours[-1]) if ours else "(no project frame)"] += 1
            self.by_leaf[_where(stack[-1])] += 1
            self.stacks[" <- ".join(_where(f) for f in reversed(stack[-8:]))] += 1

    def report(self) -> dict[str, Any]:
        return {
            "stall_ms": self.stall_s * 1000,
            "sample_ms": SAMPLE_S * 1000,
            "stalls": self.stalls,
            "longest_stall_ms": round(self.longest_s * 1000, 1),
            "samples_by_project_frame": self.by_ours.most_common(25),
            "samples_by_innermost_frame": self.by_leaf.most_common(25),
            "stacks": self.stacks.most_common(15),
            "other_threads_during_stalls": self.others.most_common(10),
            "gc_after_s": GC_WARM_S,
            "gc": {
                f"gen{g}": {"collections": len(v), "max_ms": round(max(v, default=0.0), 2),
                            "over_10ms": sum(x > 10 for x in v), "total_ms": round(sum(v), 1)}
                for g, v in self.gc_ms.items()
            },
        }


class Allocations:
    def __init__(self, warm_s: float, every_s: float) -> None:
        self.warm_s, self.every_s = warm_s, every_s
        self.first: tracemalloc.Snapshot | None = None
        self.first_at = 0.0
        self.growth: list[tuple[str, float, int]] = []
        self.traced_mb: list[tuple[float, float]] = []

    def start(self, t0: float) -> None:
        threading.Thread(target=self._run, args=(t0,), name="tracemalloc", daemon=True).start()

    def _run(self, t0: float) -> None:
        # Traced from the end of the warm-up only: start-up (imports, caches) is not what grows, and
        # tracing it made the start take over a minute. What is still held later was allocated since.
        time.sleep(self.warm_s)
        tracemalloc.start(12)
        self.first, self.first_at = self._snapshot(), time.monotonic() - t0
        while True:
            time.sleep(self.every_s)
            snap = self._snapshot()
            now = time.monotonic() - t0
            self.traced_mb.append((round(now), round(tracemalloc.get_traced_memory()[0] / 1e6, 2)))
            stats = snap.compare_to(self.first, "traceback")
            self.growth = [
                (" <- ".join(f"{_short(fr.filename)}:{fr.lineno}" for fr in list(st.traceback)[-1:-7:-1]),
                 round(st.size_diff / 1e3, 1), st.count_diff)
                for st in stats[:20]
            ]

    @staticmethod
    def _snapshot() -> tracemalloc.Snapshot:
        snap = tracemalloc.take_snapshot()
        return snap.filter_traces([tracemalloc.Filter(False, tracemalloc.__file__),
                                   tracemalloc.Filter(False, "<frozen importlib._bootstrap*>")])

    def report(self) -> dict[str, Any]:
        return {"first_snapshot_at_s": self.first_at, "traced_mb_over_time": self.traced_mb,
                "top_growth_kb_since_first": self.growth}


def _short(name: str) -> str:
    return name.removeprefix(str(REPO) + os.sep)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--report", type=Path, required=True)
    parser.add_argument("--stall-ms", type=float, default=20.0)
    parser.add_argument("--tracemalloc", action="store_true")
    parser.add_argument("--warm-s", type=float, default=60.0)
    parser.add_argument("--snapshot-every-s", type=float, default=30.0)
    args, rest = parser.parse_known_args()
    t0 = time.monotonic()
    sampler = StallSampler(args.stall_ms / 1000)
    gc.callbacks.append(sampler.gc_callback)
    allocs = Allocations(args.warm_s, args.snapshot_every_s) if args.tracemalloc else None
    if allocs is not None:
        allocs.start(t0)

    def write() -> None:
        report: dict[str, Any] = {"loop": sampler.report()}
        if allocs is not None:
            report["allocations"] = allocs.report()
        tmp = args.report.with_suffix(".tmp")
        tmp.write_text(json.dumps(report, indent=1))
        tmp.replace(args.report)

    def writer() -> None:
        while True:
            time.sleep(10)
            write()

    threading.Thread(target=writer, name="probe report", daemon=True).start()
    # Every loop the process runs beats while it runs (uvicorn's asyncio.run is the service's).
    real_run_forever = asyncio.BaseEventLoop.run_forever

    def run_forever(self: asyncio.BaseEventLoop) -> None:
        sampler.install(self)
        try:
            real_run_forever(self)
        finally:
            sampler.idle()

    asyncio.BaseEventLoop.run_forever = run_forever  # type: ignore[method-assign]
    from app.cli import main as cli_main

    sys.argv = ["rfid-pose", *rest]
    try:
        return cli_main()
    finally:
        write()


if __name__ == "__main__":
    raise SystemExit(main())
