"""Arrival latency: a tag enters the simulated field → its pose arrives on the websocket.

The server (child process) is the demo stack: reader simulator on a pty polled every 0.1 s by the
real driver, PML store over HTTP (child of the child), synthetic camera rendering the World, the
service. This process tells it over stdin to put a box (new place and angle, so a new frame must be
rendered) and its tag into the field, and gets back the CLOCK_MONOTONIC instant of the tag entering
(system-wide, so comparable across processes); it measures when the first `ok` pose of that box
arrives on /ws/poses. Then the box leaves and, after its departure, the next trial starts at a random
phase of the poll cycle.

Target: p50 <= poll interval + one frame + 50 ms, p99 <= twice that. Reported for
`reads_to_arrive` 1 (the figure's assumption: arrival on the first read) and 2 (the default
debounce, which by construction adds one poll interval).

Run: `python benchmarks/bench_latency.py [--trials 40]`
"""

from __future__ import annotations

import argparse
import asyncio
import json
import random
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from service_common import THESIS_EPC, Child, machine, quantile, run_demo_stack

POLL_S = 0.1


def serve(reads: int) -> None:
    from dataclasses import replace

    from app.service.app import Parts, create_app
    from app.settings import Settings
    from app.sim.world import catalogue_from_boxes_json, random_spot

    repo = Path(__file__).resolve().parent.parent
    box0 = next(
        b for b in catalogue_from_boxes_json(repo / "pml_store" / "boxes.json") if b.epc == THESIS_EPC
    )
    rng = random.Random(7)

    def make_app(pty: str, store_url: str, world: Any) -> tuple[Any, Any]:
        settings = Settings(
            reader={"url": pty, "poll_interval_s": POLL_S, "reads_to_arrive": reads, "lost_timeout_s": 0.5},
            pml={"url_template": store_url + "/{epc}.xml"},
            pose={"repose_interval_s": 0},
        )
        return create_app(settings, parts=Parts(world=world)), settings

    async def control(app: Any, world: Any, lines: asyncio.Queue[str]) -> None:
        while True:
            cmd = (await lines.get()).strip()
            if cmd == "enter":
                box = replace(box0, side_up=rng.choice([1, 2]), phi_deg=round(rng.uniform(0, 360), 1))
                x, y = random_spot(box, rng)
                world.put(replace(box, x=x, y=y))  # the box is in view, then its tag enters the field
                print(f"entered {time.monotonic():.6f}", flush=True)
            elif cmd == "leave":
                world.remove(THESIS_EPC)
                print("left", flush=True)

    run_demo_stack(repo / "pml_store", make_app, control)


async def measure(server: Child, trials: int) -> list[float]:
    import websockets

    assert server.popen.stdout is not None
    url = server.first.replace("http", "ws") + "/ws/poses"
    out: list[float] = []
    rng = random.Random(3)
    async with websockets.connect(url, max_size=None) as ws:
        await ws.recv()  # snapshot

        async def next_pose(pred) -> dict:  # type: ignore[no-untyped-def,type-arg]
            while True:
                msg = json.loads(await asyncio.wait_for(ws.recv(), 30))
                if isinstance(msg, dict) and msg.get("epc") == THESIS_EPC and pred(msg):
                    return msg

        for _ in range(trials):
            server.send("enter")
            line = await asyncio.to_thread(server.popen.stdout.readline)
            entered = float(line.split()[1])
            await next_pose(lambda m: m["status"] == "ok" and m["present"])
            out.append((time.monotonic() - entered) * 1000)
            server.send("leave")
            await asyncio.to_thread(server.popen.stdout.readline)
            await next_pose(lambda m: not m["present"])
            await asyncio.sleep(rng.uniform(0, POLL_S))  # a random phase of the poll cycle
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--serve", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--reads", type=int, default=1)
    parser.add_argument("--trials", type=int, default=40)
    args = parser.parse_args()
    if args.serve:
        serve(args.reads)
        return
    print(f"machine: {machine()}; poll interval {POLL_S * 1000:.0f} ms, 640x480 synthetic camera", flush=True)
    for reads in (1, 2):
        server = Child([sys.executable, __file__, "--serve", "--reads", str(reads)], stdin=True)
        try:
            lat = asyncio.run(measure(server, args.trials))
        finally:
            server.stop()
        print(
            json.dumps(
                {
                    "reads_to_arrive": reads,
                    "trials": len(lat),
                    "p50_ms": round(quantile(lat, 0.5), 1),
                    "p99_ms": round(quantile(lat, 0.99), 1),
                    "min_ms": round(min(lat), 1),
                    "max_ms": round(max(lat), 1),
                }
            ),
            flush=True,
        )


if __name__ == "__main__":
    main()
