"""LLRP benchmark: tag reports per second the driver + presence sustain, the CPU they take, and the
latency from a report's arrival to the tag read reaching presence.

    python benchmarks/bench_llrp.py                       # default rates, 5 s each
    python benchmarks/bench_llrp.py --rates 5000,10000,max --seconds 10 --tags 100

The simulated LLRP reader runs as a separate process (`rfid-pose reader-sim --protocol llrp`), as
a network reader is, with `--tags` tags spread over 4 antennas and one inventory round every
tags/rate seconds; each tag read is one RO_ACCESS_REPORT (the ROSpec's N = 1, what the driver asks
for), with an Impinj-like vendor parameter to skip. This process runs the real driver, the poller
and `PresenceTracker`, as `rfid-pose serve` does (on uvloop, as serve runs, unless
--asyncio-loop). Per offered rate it prints:

- reads/s reaching presence, and how many the simulator sent (nothing may be lost); "max" lets the
  simulator go as fast as it can: beyond what the driver's process gets of the CPU, reports queue
  up, and so does the reader's KEEPALIVE behind them (the driver waits longer for it by how far
  behind the reports' timestamps are, at most twice as long, then reconnects);
- CPU of this process over the same wall time, in cores (getrusage user + system): the target is
  >= 5,000 tag reports/s with one core spare on a 2-core machine, i.e. this process under 1.0;
- latency per read: "socket->presence" from `TagRead.seen_at` (stamped when the bytes came off the
  socket) to the moment `PresenceTracker.update` takes the read; "reader->presence" from the
  simulator's FirstSeenTimestampUTC (wall clock, same host) to the same moment, which adds the
  simulator's write, loopback TCP and any time the bytes waited in the kernel for the event loop.

The peer in the same run is the codec alone: framing + decoding of the same reports from memory,
per CPU second (the ceiling no driver on this codec can pass); the driver's reads per CPU second are
printed as a fraction of it. A round's reads reach presence together, after the whole round's
bytes are decoded, so with many tags per round the latency is mostly that decoding.
Prints tables; asserts nothing.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import platform
import random
import resource
import sys
import time
from pathlib import Path

from app.presence import PresenceTracker
from drivers.readers.base import TagRead
from drivers.readers.llrp import protocol as p
from drivers.readers.poller import ReaderPoller
from drivers.readers.registry import create_reader

REPO = Path(__file__).resolve().parent.parent


def cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def pct(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    values = sorted(values)
    return values[min(len(values) - 1, int(q * len(values)))]


def codec_ceiling(n: int = 100_000) -> float:
    """Tag reports per CPU second through LlrpFramer + decode_ro_access_report, in 64 KiB chunks."""
    rng = random.Random(1)
    vendor = p.custom(25882, 56, b"\x00\x01")
    msgs = [
        p.ro_access_report(
            i, [p.TagReport(rng.randbytes(12), 1 + i % 4, -40 - i % 30, 1_700_000_000_000_000 + i, 1), vendor]
        )
        for i in range(n)
    ]
    wire = b"".join(msgs)
    t0 = time.process_time()  # CPU time, as the driver's figure is per core of CPU time
    framer = p.LlrpFramer()
    count = 0
    for i in range(0, len(wire), 65536):
        for m in framer.feed(wire[i : i + 65536]):
            reports, _ = p.decode_ro_access_report(m.body)
            for r in reports:
                r.epc.hex().upper()
                count += 1
    return count / (time.process_time() - t0)


async def start_sim(tags: int, round_s: float) -> tuple[asyncio.subprocess.Process, str, tuple[str, int]]:
    rng = random.Random(7)
    args = []
    for i in range(tags):
        args += ["--tag", f"{rng.getrandbits(96):024X}:{1 + i % 4}:{-40 - i % 30}"]
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "app", "reader-sim", "--protocol", "llrp", "--tcp", "0", "--control-port", "0",
        "--no-stdin", "--round", f"{round_s:.6f}", *args,
        stdout=asyncio.subprocess.PIPE, stdin=asyncio.subprocess.DEVNULL, cwd=REPO,
    )  # fmt: skip
    assert proc.stdout is not None
    url = (await proc.stdout.readline()).decode().strip()
    control = (await proc.stdout.readline()).decode().strip().removeprefix("control socket://")
    host, port = control.rsplit(":", 1)
    return proc, url, (host, int(port))


async def sim_status(control: tuple[str, int]) -> dict[str, int]:
    r, w = await asyncio.open_connection(*control)
    w.write(b"status\n")
    await w.drain()
    line = (await r.readline()).decode().split()
    w.close()
    return {k: int(v) for k, _, v in (x.partition("=") for x in line[1:])}


async def run_rate(rate: float | None, tags: int, seconds: float) -> dict[str, float]:
    round_s = tags / rate if rate else 0.0005  # "max": the simulator as fast as it can go
    proc, url, control = await start_sim(tags, round_s)
    presence = PresenceTracker(reads_to_arrive=2, window_s=1.0, lost_timeout_s=2.0)
    sock_lat: list[float] = []
    wall_lat: list[float] = []
    counting = False
    received = 0

    def on_round(reads: list[TagRead]) -> None:
        nonlocal received
        presence.update(reads)
        if not counting or not reads:
            return
        mono, wall = time.monotonic(), time.time()
        received += len(reads)
        sample = reads[:: max(1, len(reads) // 8)]  # a few per batch keeps the measuring cheap
        for r in sample:
            sock_lat.append(mono - r.seen_at)
            if r.reader_time is not None:
                wall_lat.append(wall - r.reader_time)

    reader = create_reader("llrp", url, antennas="1,2,3,4", keepalive_s=1.0, reply_timeout_s=5.0)
    try:
        async with ReaderPoller(reader, on_round=on_round):
            await asyncio.sleep(1.0)  # connect and warm up
            before = await sim_status(control)
            counting = True
            c0, t0 = cpu_s(), time.monotonic()
            await asyncio.sleep(seconds)
            counting = False
            c1, t1 = cpu_s(), time.monotonic()
            after = await sim_status(control)
            await asyncio.sleep(0.3)  # let reads in flight land (not counted)
    finally:
        proc.terminate()
        await proc.wait()
    wall = t1 - t0
    sent = after.get("tag_reports", 0) - before.get("tag_reports", 0)
    st = reader.status()
    return {
        "offered": rate or 0.0,
        "sent_per_s": sent / wall,
        "reads_per_s": received / wall,
        "cores": (c1 - c0) / wall,
        "sock_p50": pct(sock_lat, 0.5) * 1e3,
        "sock_p99": pct(sock_lat, 0.99) * 1e3,
        "wall_p50": pct(wall_lat, 0.5) * 1e3,
        "wall_p99": pct(wall_lat, 0.99) * 1e3,
        "errors": float(sum(st.errors.values())),
        "reconnects": float(st.reconnects),
    }


async def main(args: argparse.Namespace) -> None:
    rates: list[float | None] = [None if r == "max" else float(r) for r in args.rates.split(",")]
    print(f"# bench_llrp: {platform.python_implementation()} {platform.python_version()}, "
          f"{os.cpu_count()} CPUs, {args.tags} tags on 4 antennas, {args.seconds:g} s per rate")  # fmt: skip
    ceiling = codec_ceiling()
    print(f"codec alone (framing + decoding, one core): {ceiling:,.0f} tag reports/s")
    print()
    print("| offered /s | sent /s | reads to presence /s | driver CPU (cores) | reads/s per core "
          "| socket->presence p50 / p99 (ms) | reader->presence p50 / p99 (ms) | errors | reconnects "
          "| ÷ codec |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|")
    for rate in rates:
        r = await run_rate(rate, args.tags, args.seconds)
        per_core = r["reads_per_s"] / r["cores"] if r["cores"] else float("nan")
        offered = "max" if rate is None else f"{rate:,.0f}"
        print(
            f"| {offered} | {r['sent_per_s']:,.0f} | {r['reads_per_s']:,.0f} "
            f"| {r['cores']:.2f} | {per_core:,.0f} | {r['sock_p50']:.2f} / {r['sock_p99']:.2f} "
            f"| {r['wall_p50']:.2f} / {r['wall_p99']:.2f} | {r['errors']:.0f} | {r['reconnects']:.0f} "
            f"| {per_core / ceiling:.2f} |",
            flush=True,
        )


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--rates",
        default="1000,5000,10000,20000,max",
        help="offered tag reports/s, comma-separated ('max': the simulator as fast as it goes)",
    )
    ap.add_argument("--tags", type=int, default=100, help="tags in the field (spread over 4 antennas)")
    ap.add_argument("--seconds", type=float, default=5.0, help="measured time per rate")
    ap.add_argument("--asyncio-loop", action="store_true", help="the default asyncio loop, not uvloop")
    ns = ap.parse_args()
    try:
        import uvloop  # what `rfid-pose serve` runs on (uvicorn[standard])
    except ImportError:
        uvloop = None
    factory = None if ns.asyncio_loop or uvloop is None else uvloop.new_event_loop
    print(f"# event loop: {'uvloop' if factory else 'asyncio'}")
    with asyncio.Runner(loop_factory=factory) as runner:
        runner.run(main(ns))
