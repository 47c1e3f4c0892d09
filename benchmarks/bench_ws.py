"""Websocket fan-out benchmark: 200 clients of /ws/poses at 30 pose updates/s, with and without one
stalled client (a raw socket that completes the handshake and never reads).

The server is the real app (create_app, hub, store, uvicorn on loopback) in a child process, fed by a
publisher task that stores a moving pose 30 times a second (no reader or camera: this measures the
fan-out). The clients run in this process. Latency = receive time - the pose's `captured_at` (same
machine, same wall clock). Five runs alternate baseline and one stalled client; memory is the
server's RSS sampled every second (growth per run would show). Targets: with the stall, others'
p50/p99 <= 1.5x the baseline; memory flat. A stalled client is closed (1013) only once its socket
blocks, i.e. after the kernel buffers (megabytes on loopback) fill: at 30 poses/s that takes longer
than a run, which tests/test_ws_slow_client.py covers with big messages instead.

Run: `python benchmarks/bench_ws.py [--clients 200] [--rate 30] [--seconds 15]`
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

from service_common import THESIS_EPC, Child, machine, quantile, rss_mb


def serve(rate: float) -> None:
    import uvicorn

    from app.commands.serve import QuietServer
    from app.models import Pose
    from app.net import tcp_listener
    from app.service.app import Parts, create_app
    from app.service.schemas import EXAMPLE_POSE
    from app.settings import Settings

    settings = Settings(reader={"url": "none"}, pose={"repose_interval_s": 0})
    app = create_app(settings, parts=Parts(no_reader=True))
    sock = tcp_listener("127.0.0.1", 0)
    print(f"http://127.0.0.1:{sock.getsockname()[1]}", flush=True)
    server = QuietServer(uvicorn.Config(app, access_log=False, log_level="warning", ws_ping_interval=None))

    async def publish() -> None:
        svc = app.state.service
        while not server.started:  # noqa: ASYNC110
            await asyncio.sleep(0.05)
        base = Pose.model_validate(EXAMPLE_POSE)
        period = 1.0 / rate
        next_at = time.monotonic()
        i = 0
        while True:
            i += 1
            pose = base.model_copy(
                update={
                    "P": [200.0 + (i % 1000) * 0.01, 150.0, 25.4],
                    "frame": i,
                    "captured_at": datetime.now(UTC),
                }
            )
            svc.store.put(pose)
            next_at += period
            await asyncio.sleep(max(0.0, next_at - time.monotonic()))

    async def main() -> None:
        task = asyncio.create_task(publish())
        await server.serve(sockets=[sock])
        task.cancel()

    asyncio.run(main())


async def run_clients(url: str, n: int, seconds: float, warmup: float = 2.0) -> dict[str, float]:
    import websockets

    latencies: list[float] = []
    stop_at = time.monotonic() + warmup + seconds
    measure_from = time.monotonic() + warmup
    closed_early = 0

    async def client() -> None:
        nonlocal closed_early
        async with websockets.connect(url, max_size=None) as ws:
            await ws.recv()  # snapshot
            while time.monotonic() < stop_at:
                try:
                    msg = await asyncio.wait_for(ws.recv(), 5)
                except TimeoutError:
                    continue
                except websockets.ConnectionClosed:
                    closed_early += 1
                    return
                now = time.time()
                if time.monotonic() < measure_from:
                    continue
                # Only the timestamp is needed: find it instead of parsing the whole pose.
                k = msg.index('"captured_at":"') + 15
                stamp = datetime.fromisoformat(msg[k : msg.index('"', k)].replace("Z", "+00:00")).timestamp()
                latencies.append((now - stamp) * 1000)

    await asyncio.gather(*(client() for _ in range(n)))
    return {
        "p50_ms": round(quantile(latencies, 0.5), 2),
        "p99_ms": round(quantile(latencies, 0.99), 2),
        "messages": len(latencies),
        "per_client_per_s": round(len(latencies) / n / seconds, 2),
        "closed_early": closed_early,
    }


async def one_run(url: str, pid: int, n: int, seconds: float, stalled: bool) -> dict[str, object]:
    from service_doubles import stalled_websocket

    host, port = url.removeprefix("ws://").split("/")[0].split(":")
    raw = await asyncio.to_thread(stalled_websocket, host, int(port), "/ws/poses") if stalled else None
    rss: list[float] = []

    async def sample() -> None:
        while True:
            rss.append(rss_mb(pid))
            await asyncio.sleep(1.0)

    sampler = asyncio.create_task(sample())
    try:
        result = await run_clients(url, n, seconds)
    finally:
        sampler.cancel()
        if raw is not None:
            raw.close()
    return {
        **result,
        "server_rss_mb_first_last_max": [round(rss[0], 1), round(rss[-1], 1), round(max(rss), 1)],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--serve", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--clients", type=int, default=200)
    parser.add_argument("--rate", type=float, default=30.0)
    parser.add_argument("--seconds", type=float, default=15.0)
    args = parser.parse_args()
    if args.serve:
        serve(args.rate)
        return
    print(
        f"machine: {machine()}; {args.clients} clients, {args.rate:g} updates/s, EPC {THESIS_EPC}", flush=True
    )
    server = Child([sys.executable, __file__, "--serve", "--rate", str(args.rate)])
    try:
        url = server.first.replace("http", "ws") + "/ws/poses"
        time.sleep(1.0)
        out = {}
        runs = (
            ("baseline", False),
            ("one_stalled", True),
            ("baseline_2", False),
            ("one_stalled_2", True),
            ("baseline_3", False),
        )
        for name, stalled in runs:
            out[name] = asyncio.run(one_run(url, server.pid, args.clients, args.seconds, stalled))
            print(json.dumps({name: out[name]}), flush=True)
        base = out["baseline"]
        stall = out["one_stalled"]
        print(
            json.dumps(
                {
                    "p50_ratio_stalled_vs_baseline": round(stall["p50_ms"] / base["p50_ms"], 2),  # type: ignore[operator]
                    "p99_ratio_stalled_vs_baseline": round(stall["p99_ms"] / base["p99_ms"], 2),  # type: ignore[operator]
                }
            ),
            flush=True,
        )
        import httpx

        metrics = httpx.get(server.first + "/metrics").text
        for line in metrics.splitlines():
            if line.startswith(
                (
                    "rfid_pose_ws_closed_slow",
                    "rfid_pose_ws_messages_conflated_total",
                    "rfid_pose_ws_messages_delivered_total",
                )
            ):
                print(line, flush=True)
    finally:
        server.stop()


if __name__ == "__main__":
    main()
