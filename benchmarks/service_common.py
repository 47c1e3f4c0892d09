"""Shared pieces of the service benchmarks: child processes that print their URL first, wrk runs,
an open-loop HTTP load generator, Prometheus histogram quantiles, process memory.

Everything targets 127.0.0.1 only, and every load loop is bounded in count and time.
"""

from __future__ import annotations

import asyncio
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx

REPO = Path(__file__).resolve().parent.parent
THESIS_EPC = "354A57182C246FFFFFFFFFFF"


class Child:
    """A child process whose first stdout line is where it listens (or what it made)."""

    def __init__(self, args: list[str], env: dict[str, str] | None = None, stdin: bool = False) -> None:
        self.popen = subprocess.Popen(
            args,
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            stdin=subprocess.PIPE if stdin else subprocess.DEVNULL,
            env=child_env(env),
            text=True,
        )
        assert self.popen.stdout is not None
        self.first = self.popen.stdout.readline().strip()
        if not self.first:
            raise RuntimeError(f"{args} printed nothing (exit {self.popen.poll()})")

    @classmethod
    def app(cls, *args: str, env: dict[str, str] | None = None, stdin: bool = False) -> Child:
        return cls([sys.executable, "-m", "app", *args], env, stdin)

    def send(self, line: str) -> None:
        assert self.popen.stdin is not None
        self.popen.stdin.write(line + "\n")
        self.popen.stdin.flush()

    @property
    def pid(self) -> int:
        return self.popen.pid

    def stop(self) -> int:
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGINT)
            try:
                self.popen.wait(30)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait()
        return self.popen.returncode


def child_env(extra: dict[str, str] | None = None) -> dict[str, str]:
    """This environment for a child process, with this checkout first on PYTHONPATH: a child
    (`python -m app`, `bench_ws.py --serve`) must import the `app` next to the benchmark, whether or
    not the package is installed, and never another checkout's installed copy."""
    paths = [str(REPO), *(p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p)]
    return {**os.environ, "PYTHONPATH": os.pathsep.join(dict.fromkeys(paths)), **(extra or {})}


def wait_http(
    url: str,
    *,
    ok: Callable[[httpx.Response], bool] | None = None,
    timeout_s: float = 60.0,
    headers: dict[str, str] | None = None,
) -> httpx.Response:
    ok = ok or (lambda r: r.status_code == 200)
    deadline = time.monotonic() + timeout_s
    last = None
    while time.monotonic() < deadline:
        try:
            last = httpx.get(url, headers=headers, timeout=5)
            if ok(last):
                return last
        except httpx.TransportError:
            pass
        time.sleep(0.1)
    raise RuntimeError(f"{url} not ready: {last and last.text[:300]}")


@dataclass
class WrkResult:
    rps: float
    p50_ms: float
    p99_ms: float


def _ms(text: str) -> float:
    m = re.fullmatch(r"([\d.]+)(us|ms|s)", text)
    assert m, text
    value, unit = float(m.group(1)), m.group(2)
    return value / 1000 if unit == "us" else value * 1000 if unit == "s" else value


def wrk(url: str, *, seconds: int = 10, connections: int = 32, threads: int = 2) -> WrkResult:
    if shutil.which("wrk") is None:
        raise RuntimeError("wrk is not installed: apt-get install -y wrk")
    out = subprocess.run(
        ["wrk", f"-t{threads}", f"-c{connections}", f"-d{seconds}s", "--latency", url],
        capture_output=True,
        text=True,
        check=True,
        timeout=seconds + 60,
    ).stdout
    rps = float(re.search(r"Requests/sec:\s+([\d.]+)", out).group(1))  # type: ignore[union-attr]
    p50 = _ms(re.search(r"^\s+50%\s+(\S+)\s*$", out, re.M).group(1))  # type: ignore[union-attr]
    p99 = _ms(re.search(r"^\s+99%\s+(\S+)\s*$", out, re.M).group(1))  # type: ignore[union-attr]
    if re.search(r"Non-2xx", out):
        raise RuntimeError(f"wrk saw errors:\n{out}")
    return WrkResult(rps, p50, p99)


async def open_loop(
    host: str, port: int, path: str, *, rate: float, seconds: float, connections: int = 16, headers: str = ""
) -> list[float]:
    """Requests at a fixed rate (keep-alive, spread over `connections`), each latency measured from
    its *scheduled* time, so a stall counts against every request it delays (no coordinated omission).
    Returns latencies in ms; raises if any response is not 200."""
    request = f"GET {path} HTTP/1.1\r\nHost: {host}\r\n{headers}\r\n".encode()
    total = int(rate * seconds)
    latencies: list[float] = []
    start = time.perf_counter() + 0.2

    async def conn(k: int) -> None:
        reader, writer = await asyncio.open_connection(host, port)
        try:
            for i in range(k, total, connections):
                due = start + i / rate
                delay = due - time.perf_counter()
                if delay > 0:
                    await asyncio.sleep(delay)
                writer.write(request)
                head = await reader.readuntil(b"\r\n\r\n")
                if not head.startswith(b"HTTP/1.1 200"):
                    raise RuntimeError(head.decode(errors="replace").splitlines()[0])
                length = int(re.search(rb"(?i)content-length:\s*(\d+)", head).group(1))  # type: ignore[union-attr]
                await reader.readexactly(length)
                latencies.append((time.perf_counter() - due) * 1000)
        finally:
            writer.close()

    await asyncio.gather(*(conn(k) for k in range(connections)))
    return latencies


def quantile(values: list[float], q: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, int(q * len(s)))]


def histogram(metrics_text: str, name: str) -> dict[float, float]:
    """Cumulative bucket counts {le: count} of a Prometheus histogram (no labels)."""
    out: dict[float, float] = {}
    for m in re.finditer(rf'^{name}_bucket\{{le="([^"]+)"\}} ([\d.e+]+)$', metrics_text, re.M):
        out[float("inf") if m.group(1) == "+Inf" else float(m.group(1))] = float(m.group(2))
    return out


def bucket_quantile(before: dict[float, float], after: dict[float, float], q: float) -> tuple[float, int]:
    """The upper bound of the bucket holding quantile q of the observations between two scrapes."""
    deltas = {le: after[le] - before.get(le, 0.0) for le in after}
    n = deltas[float("inf")]
    for le in sorted(deltas):
        if deltas[le] >= q * n:
            return le, int(n)
    return float("inf"), int(n)


def counter(metrics_text: str, name: str, labels: str = "") -> float:
    m = re.search(rf"^{name}{re.escape(labels)} ([\d.e+]+)$", metrics_text, re.M)
    return float(m.group(1)) if m else 0.0


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def machine() -> str:
    cpu = "?"
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("model name"):
            cpu = line.split(":", 1)[1].strip()
            break
    return f"{os.cpu_count()} cores ({cpu}), Python {sys.version.split()[0]}"


def run_demo_stack(
    store_dir: Path,
    make_app: Callable[[str, str, Any], tuple[Any, Any]],
    control: Callable[[Any, Any, asyncio.Queue[str]], Awaitable[None]],
) -> None:
    """The demo stack in this (child) process, for the latency benchmarks: the R2000 reader simulator on
    a pty, the PML store of `store_dir` over HTTP (its own child), a World in the simulator's field and
    the service `make_app(pty, store_url, world)` returns as (app, settings), on a free loopback port
    printed as the first stdout line once it serves. `control(app, world, lines)` then runs beside it
    with the parent's stdin lines; everything is stopped when the server ends."""
    import logging

    from app.commands.demo import _start_store, _stop_store, loop_factory, quiet_libraries
    from app.commands.serve import bind, make_server
    from app.sim.world import World
    from drivers.readers.simserver import ReaderSimulator

    logging.basicConfig(level=logging.WARNING)
    quiet_libraries()

    async def main() -> None:
        sim = ReaderSimulator("r2000", seed=1)
        pty = await sim.start_pty()
        store, store_url = await _start_store(store_dir)
        world = World(sim.field)
        app, settings = make_app(pty, store_url, world)
        sock = bind("127.0.0.1", 0)
        server = make_server(app, settings)
        loop = asyncio.get_running_loop()
        lines: asyncio.Queue[str] = asyncio.Queue()
        threading.Thread(
            target=lambda: [loop.call_soon_threadsafe(lines.put_nowait, ln) for ln in sys.stdin], daemon=True
        ).start()

        async def run_control() -> None:
            while not server.started:  # noqa: ASYNC110 (uvicorn exposes only a flag)
                await asyncio.sleep(0.05)
            print(f"http://127.0.0.1:{sock.getsockname()[1]}", flush=True)
            await control(app, world, lines)

        task = asyncio.create_task(run_control())
        try:
            await server.serve(sockets=[sock])
        finally:
            task.cancel()
            await sim.stop()
            await _stop_store(store)

    with asyncio.Runner(loop_factory=loop_factory()) as runner:
        runner.run(main())
