"""PML lookups: cached lookups per second, and cold-fetch latency against the local store server.

The store runs as a separate process (`rfid-pose pml-store --dir pml_store --port 0`, uvicorn), so
the client and the server do not share a GIL; the client runs in this process on one event loop.

- cached: `get()` of a copy younger than the TTL (no I/O), one EPC and round-robin over all boxes;
- cold, pooled: cache emptied before each `get()`; full GET + parse on a kept-alive connection;
- cold, new PmlClient: one per lookup (httpx client and SSL context setup, TCP connect, GET, parse,
  close): what a caller that does not keep its client pays;
- revalidate: TTL 0, so every `get()` is a conditional GET answered 304;
- file://: cache emptied before each `get()`, the document read in a worker thread;
- parse only: `parse_pml` of one document in memory.

    python benchmarks/bench_pml.py [--n 500] [--seconds 2]
"""

from __future__ import annotations

import argparse
import asyncio
import os
import platform
import subprocess
import sys
import time
from collections.abc import Awaitable, Callable
from pathlib import Path

from app.pml import PmlClient, parse_pml
from app.pml.store_server import load_directory

REPO = Path(__file__).resolve().parents[1]
STORE = REPO / "pml_store"


def pct(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q / 100 * (len(ordered) - 1)))]


def row(name: str, samples_s: list[float]) -> str:
    p50, p99 = pct(samples_s, 50) * 1e3, pct(samples_s, 99) * 1e3
    rate = len(samples_s) / sum(samples_s)
    return f"| {name:<28} | {len(samples_s):>7} | {p50:>9.3f} | {p99:>9.3f} | {rate:>11,.0f} |"


async def timed(n: int, step: Callable[[int], Awaitable[object]]) -> list[float]:
    samples = []
    for i in range(n):
        t0 = time.perf_counter()
        await step(i)
        samples.append(time.perf_counter() - t0)
    return samples


async def cached_rate(client: PmlClient, epcs: list[str], seconds: float) -> tuple[int, float]:
    """Lookups per second; timed in batches so the clock is not read once per lookup."""
    for epc in epcs:
        await client.get(epc)
    count, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        for i in range(1000):
            await client.get(epcs[i % len(epcs)])
        count += 1000
    return count, time.perf_counter() - t0


def start_store() -> tuple[subprocess.Popen[str], str]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "app", "pml-store", "--dir", str(STORE), "--port", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        cwd=REPO,
    )
    assert proc.stdout is not None
    url = proc.stdout.readline().strip()
    if not url.startswith("http://"):
        proc.kill()
        raise SystemExit(f"pml-store did not start (got {url!r})")
    return proc, url


async def main(n: int, seconds: float) -> None:
    epcs = list(load_directory(STORE))
    proc, url = start_store()
    template = url + "/{epc}.xml"
    lines = []
    try:
        async with PmlClient(template, ttl_s=3600) as client:
            assert await client.check()  # the CLI listens before it prints the URL
            count, elapsed = await cached_rate(client, epcs[:1], seconds)
            cached_one = count / elapsed
            count, elapsed = await cached_rate(client, epcs, seconds)
            cached_all = count / elapsed

            async def cold(i: int) -> None:
                client.invalidate()
                await client.get(epcs[i % len(epcs)])

            await timed(20, cold)  # warm-up: connections, code paths
            lines.append(row("cold, pooled connection", await timed(n, cold)))

        async def fresh_client(i: int) -> None:
            async with PmlClient(template) as c:
                await c.get(epcs[i % len(epcs)])

        lines.append(row("cold, new PmlClient each", await timed(max(n // 2, 1), fresh_client)))

        async with PmlClient(template, ttl_s=0) as client:
            for epc in epcs:
                await client.get(epc)

            async def revalidate(i: int) -> None:
                await client.get(epcs[i % len(epcs)])

            lines.append(row("revalidate (304)", await timed(n, revalidate)))
            assert client.stats()["revalidations"] >= n

        async with PmlClient(STORE.resolve().as_uri() + "/{epc}.xml", ttl_s=3600) as client:

            async def from_file(i: int) -> None:
                client.invalidate()
                await client.get(epcs[i % len(epcs)])

            lines.append(row("cold, file://", await timed(n, from_file)))

        data = (STORE / f"{epcs[0]}.xml").read_bytes()

        async def parse_only(i: int) -> None:
            parse_pml(data, expected_epc=epcs[0])

        lines.append(row("parse only", await timed(n * 4, parse_only)))
    finally:
        proc.terminate()
        proc.wait(10)

    print(f"PML benchmark: Python {platform.python_version()}, {os.cpu_count()} CPUs, {platform.machine()}")
    print(f"store: rfid-pose pml-store at {url}, {len(epcs)} documents\n")
    print(f"| {'cached lookups':<28} | {'per second':>45} |")
    print(f"|{'-' * 30}|{'-' * 47}|")
    print(f"| {'one EPC':<28} | {cached_one:>45,.0f} |")
    print(f"| {f'{len(epcs)} EPCs round-robin':<28} | {cached_all:>45,.0f} |")
    print()
    print(f"| {'lookup':<28} | {'n':>7} | {'p50 ms':>9} | {'p99 ms':>9} | {'per second':>11} |")
    print(f"|{'-' * 30}|{'-' * 9}|{'-' * 11}|{'-' * 11}|{'-' * 13}|")
    for line in lines:
        print(line)
    print("\n(lookups one at a time; per second = n / total time of the row)")


if __name__ == "__main__":
    formatter = argparse.RawDescriptionHelpFormatter
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=formatter)
    parser.add_argument("--n", type=int, default=500, help="lookups per latency row (default 500)")
    parser.add_argument("--seconds", type=float, default=2.0, help="time per cached-rate row (default 2)")
    ns = parser.parse_args()
    asyncio.run(main(ns.n, ns.seconds))
