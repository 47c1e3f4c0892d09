"""Reader benchmarks: parser throughput, and tag-enters-field → `arrived` latency through a pty.

    python benchmarks/bench_reader.py                 # both, default sizes
    python benchmarks/bench_reader.py --trials 300 --poll-interval 0.05 --sim-process

1. Parser throughput on one core, in tag frames (R2000) or tag lines (BRI) per second, fed in
   4 KiB chunks as they come off a port, next to the ≈ 1,100 tags/s of a fast fixed reader
   (target: ≥ 50× that). "parse" is the sans-I/O parser alone; "parse+decode" adds what the
   driver does per frame (decode to EPC/antenna/RSSI).
2. Latency: a tag is put into the simulated field at a random phase of the poll cycle; the time
   until PresenceTracker emits `arrived` for it, through the real driver, a real pty and the
   poller, is compared with the bound poll interval × N + 10 ms. By default the simulator runs in
   this process (one event loop, like the demo); --sim-process runs `rfid-pose reader-sim` as a
   child process controlled over stdin instead.

Prints tables; asserts nothing.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import platform
import random
import statistics
import sys
import time

from app.presence import PresenceTracker
from drivers.readers.bri import protocol as bri
from drivers.readers.poller import ReaderPoller
from drivers.readers.r2000 import protocol as r2k
from drivers.readers.registry import create_reader
from drivers.readers.simserver import ReaderSimulator

FAST_READER_TAGS_PER_S = 1100
CHUNK = 4096


def _epc(rng: random.Random) -> str:
    return f"{rng.getrandbits(96):024X}"


def r2000_stream(n_tags: int, rng: random.Random) -> bytes:
    parts = []
    for i in range(n_tags):
        parts.append(r2k.tag_frame(1, _epc(rng), i % 4, -40 - i % 40, freq=i % 50))
        if i % 20 == 19:
            parts.append(r2k.round_end_frame(1, 0, 1000, 20))
    return b"".join(parts)


def bri_stream(n_tags: int, rng: random.Random) -> bytes:
    parts = []
    for i in range(n_tags):
        parts.append(bri.tag_line(_epc(rng), 1 + i % 4))
        if i % 20 == 19:
            parts.append(b"OK>\r\n")
    return b"".join(parts)


def best_of(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def throughput(n_tags: int, repeats: int) -> list[tuple[str, float]]:
    rng = random.Random(1)
    r_stream = r2000_stream(n_tags, rng)
    b_stream = bri_stream(n_tags, rng)
    r_chunks = [r_stream[i : i + CHUNK] for i in range(0, len(r_stream), CHUNK)]
    b_chunks = [b_stream[i : i + CHUNK] for i in range(0, len(b_stream), CHUNK)]

    def r_parse() -> None:
        parser = r2k.R2000Parser()
        n = 0
        for c in r_chunks:
            n += len(parser.feed(c))
        assert n == n_tags + n_tags // 20

    def r_decode() -> None:
        parser = r2k.R2000Parser()
        tags = 0
        for c in r_chunks:
            for f in parser.feed(c):
                if isinstance(r2k.decode(f), r2k.TagFrame):
                    tags += 1
        assert tags == n_tags

    def b_parse() -> None:
        parser = bri.BriParser()
        tags = 0
        for c in b_chunks:
            for ev in parser.feed(c):
                if isinstance(ev, bri.TagLine):
                    tags += 1
        assert tags == n_tags

    return [
        ("r2000 parse", n_tags / best_of(r_parse, repeats)),
        ("r2000 parse+decode", n_tags / best_of(r_decode, repeats)),
        ("bri parse (lines → events)", n_tags / best_of(b_parse, repeats)),
    ]


class _ChildSim:
    """`rfid-pose reader-sim` in a child process, driven over stdin."""

    def __init__(self, protocol: str) -> None:
        self.protocol = protocol
        self.proc: asyncio.subprocess.Process | None = None

    async def start(self) -> str:
        self.proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "app", "reader-sim", "--protocol", self.protocol, "--pty", "--seed", "1",
            stdin=asyncio.subprocess.PIPE, stdout=asyncio.subprocess.PIPE,
            cwd=os.path.join(os.path.dirname(__file__), ".."),
        )  # fmt: skip
        assert self.proc.stdout is not None
        return (await self.proc.stdout.readline()).decode().strip()

    async def command(self, line: str) -> None:
        assert self.proc is not None and self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(line.encode() + b"\n")
        await self.proc.stdin.drain()
        answer = (await self.proc.stdout.readline()).decode().strip()
        if not answer.startswith("ok"):
            raise RuntimeError(answer)

    async def stop(self) -> None:
        if self.proc is not None:
            self.proc.terminate()
            await self.proc.wait()


async def latency(protocol: str, trials: int, interval: float, n: int, child: bool) -> list[float]:
    rng = random.Random(2)
    sim: ReaderSimulator | None = None
    child_sim: _ChildSim | None = None
    if child:
        child_sim = _ChildSim(protocol)
        url = await child_sim.start()
    else:
        sim = ReaderSimulator(protocol, seed=1)
        url = await sim.start_pty()
    tracker = PresenceTracker(reads_to_arrive=n, window_s=interval * (n + 2), lost_timeout_s=interval * 4)
    arrived: dict[str, float] = {}
    waiting: dict[str, asyncio.Future[None]] = {}

    def on_round(reads):
        for ev in tracker.update(reads):
            if ev.kind == "arrived" and ev.epc in waiting:
                arrived[ev.epc] = time.monotonic()
                waiting[ev.epc].set_result(None)

    reader = create_reader(protocol, url, poll_interval_s=interval, reply_timeout_s=1.0)
    out: list[float] = []
    async with ReaderPoller(reader, on_round=on_round):
        await asyncio.sleep(interval * 3)
        loop = asyncio.get_running_loop()
        for _ in range(trials):
            epc = f"{rng.getrandbits(96):024X}"
            await asyncio.sleep(rng.uniform(0, interval))  # a random phase of the poll cycle
            waiting[epc] = loop.create_future()
            t0 = time.monotonic()
            if sim is not None:
                sim.field.put(epc, 1, -50)
            else:
                assert child_sim is not None
                # t0 was taken before the command went out: the control channel's own delay is
                # included, which can only make the figure worse
                await child_sim.command(f"put {epc} 1 -50")
            await asyncio.wait_for(waiting[epc], 10)
            del waiting[epc]
            out.append(arrived.pop(epc) - t0)
            if sim is not None:
                sim.field.remove(epc)
            else:
                assert child_sim is not None
                await child_sim.command(f"remove {epc}")
    if sim is not None:
        await sim.stop()
    if child_sim is not None:
        await child_sim.stop()
    return out


def pct(values: list[float], q: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, max(0, round(q / 100 * (len(s) - 1))))]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tags", type=int, default=200_000, help="tag frames per throughput run")
    ap.add_argument("--repeats", type=int, default=3, help="throughput runs (best is reported)")
    ap.add_argument("--trials", type=int, default=150, help="tag arrivals per protocol")
    ap.add_argument("--poll-interval", type=float, default=0.05)
    ap.add_argument("--reads-to-arrive", type=int, default=2)
    ap.add_argument("--sim-process", action="store_true", help="run the simulator as a child process")
    ap.add_argument("--skip-latency", action="store_true")
    args = ap.parse_args()

    cpu = platform.processor() or platform.machine()
    print(f"machine: {cpu}, {os.cpu_count()} CPUs, Python {platform.python_version()}")
    print(f"\nParser throughput (one core, {args.tags} tags, {CHUNK}-byte chunks, best of {args.repeats})")
    print(f"{'what':<30} {'tags/s':>12} {'× 1,100 tags/s':>15}  target ≥ 50×")
    for name, rate in throughput(args.tags, args.repeats):
        verdict = "met" if rate >= 50 * FAST_READER_TAGS_PER_S else "MISSED"
        print(f"{name:<30} {rate:>12,.0f} {rate / FAST_READER_TAGS_PER_S:>14,.0f}×  {verdict}")

    if args.skip_latency:
        return 0
    bound = args.poll_interval * args.reads_to_arrive + 0.010
    where = "child process" if args.sim_process else "same process"
    print(
        f"\nTag enters field → arrived (pty, simulator in {where}, poll {args.poll_interval * 1000:g} ms, "
        f"N = {args.reads_to_arrive}, bound {bound * 1000:.0f} ms)"
    )
    heads = ("p50 ms", "p90 ms", "p99 ms", "max ms", "mean ms")
    print(f"{'protocol':<10} {'trials':>6} " + " ".join(f"{h:>8}" for h in heads) + "  p99 ≤ bound")
    for protocol in ("r2000", "bri"):
        lat = asyncio.run(
            latency(protocol, args.trials, args.poll_interval, args.reads_to_arrive, args.sim_process)
        )
        ms = [v * 1000 for v in lat]
        p99 = pct(ms, 99)
        figures = (pct(ms, 50), pct(ms, 90), p99, max(ms), statistics.fmean(ms))
        verdict = "met" if p99 <= bound * 1000 else "MISSED"
        print(f"{protocol:<10} {len(ms):>6} " + " ".join(f"{v:>8.1f}" for v in figures) + f"  {verdict}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
