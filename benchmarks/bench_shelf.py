"""Shelf latency: arrival → pose on the websocket with 1, 5 and 20 boxes in view (policy `shelf`).

The server (child process) is the demo stack of bench_latency.py: reader simulator on a pty polled
every 0.1 s by the real driver, PML store over HTTP (child of the child) serving generated PML files
of one SKU (63.5 x 50.8 x 40.6 mm, so that 20 fit the thesis bench), synthetic camera rendering the
World, the service with `reads_to_arrive` 1. N - 1 boxes of the SKU sit on the shelf, posed, before
the trials; each trial puts the N-th box (new angle, so a new frame is rendered) and its tag into the
field and measures until its first `ok` pose arrives on /ws/poses; then it leaves. Every decision
round captures one frame and poses every box in it, so the round's cost grows with N: also printed
are the pose core's time per frame in the service (mean of its histogram over the trials) and, in
this process, the pose core + policy on one rendered N-box frame (p50 / p99 of repeated runs).

The synthetic camera renders each distinct scene once (the trial box comes back at one of 4
angles; those first 4 trials are not counted): rendering 20 boxes costs the simulation several
times what it costs the service, and a real camera's frame does not get slower with more boxes.

Target: 1 box p50 < 100 ms; 20 boxes p50 within 2x the 1-box p50 of the same run.

Run: `python benchmarks/bench_shelf.py [--trials 30] [--boxes 1,5,20]`
"""

from __future__ import annotations

import argparse
import asyncio
import json
import random
import re
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from service_common import Child, machine, quantile, run_demo_stack

POLL_S = 0.1
DIMS = (63.5, 50.8, 40.64)
COLS, ROWS = 5, 4  # 20 slots on the 406 x 305 mm bench


def epc(i: int) -> str:
    return f"3500000020000010{i:08X}"


def slot_box(i: int, rng: random.Random):  # type: ignore[no-untyped-def]
    from app.pose.dims import Dims
    from app.sim.world import SHELF_MM, WorldBox

    col, row = i % COLS, i // COLS
    x = (col + 0.5) * SHELF_MM[0] / COLS + rng.uniform(-2, 2)
    y = (row + 0.5) * SHELF_MM[1] / ROWS + rng.uniform(-2, 2)
    phi = rng.choice([0.0, 180.0]) + rng.uniform(-10, 10)
    return WorldBox(epc(i), Dims.sorted(*DIMS), side_up=1, phi_deg=round(phi % 360, 1), x=x, y=y)


def write_store(directory: Path, n: int) -> None:
    for i in range(n):
        (directory / f"{epc(i)}.xml").write_text(
            f"<PML><EPC>{epc(i)}</EPC>"
            + "".join(
                f'<VAL LABEL="{label}" UNIT="mm">{v}</VAL>'
                for label, v in zip(("LENGTH", "WIDTH", "HEIGHT"), DIMS, strict=True)
            )
            + "</PML>",
            encoding="utf-8",
        )


VARIANTS = 4  # the trial box comes back at one of these angles, so its frames can be rendered once


def trial_box(n: int, k: int):  # type: ignore[no-untyped-def]
    k %= VARIANTS
    return replace(slot_box(n - 1, random.Random(k)), phi_deg=(5.0, 175.0, 355.0, 185.0)[k])


def cached_camera(world, model):  # type: ignore[no-untyped-def]
    """The synthetic camera with every distinct scene rendered once: rendering 20 boxes costs the
    simulation far more than the service, and a real camera's frame costs the same whatever is on
    the shelf; so after the first trials each capture is a lookup, as with a camera at a high rate."""
    from app.sim.camera import SyntheticCamera

    frames: dict[tuple, object] = {}  # type: ignore[type-arg]

    class Cached(SyntheticCamera):
        def _render(self):  # type: ignore[no-untyped-def]
            _, placements = self.world.snapshot()
            key = tuple((p.epc, p.x, p.y, p.phi_deg) for p in placements)
            hit = frames.get(key)
            if hit is not None:
                return hit, time.monotonic()
            result, taken = super()._render()
            frames[key] = result
            return result, taken

    return Cached(world, camera_model=model)


def serve(n: int) -> None:
    from app.service.app import Parts, create_app
    from app.settings import Settings
    from app.sim.render import CameraModel

    rng = random.Random(7)
    trial = n - 1  # the slot of the box that comes and goes

    def make_app(pty: str, store_url: str, world: Any) -> tuple[Any, Any]:
        settings = Settings(
            reader={"url": pty, "poll_interval_s": POLL_S, "reads_to_arrive": 1, "lost_timeout_s": 0.5},
            pml={"url_template": store_url + "/{epc}.xml"},
            pose={"repose_interval_s": 0, "policy": "shelf"},
        )
        model = CameraModel.thesis_bench(640, 480)
        camera = cached_camera(world, model)
        return create_app(settings, parts=Parts(world=world, camera=camera, camera_model=model)), settings

    async def control(app: Any, world: Any, lines: asyncio.Queue[str]) -> None:
        # The shelf fills one box at a time (boxes of one SKU arriving together would be ambiguous,
        # rightly): each arrives once the one before is posed.
        for i in range(trial):
            world.put(slot_box(i, rng))
            await _posed(app, epc(i))
        print("filled", flush=True)
        trials_done = 0
        while True:
            cmd = (await lines.get()).strip()
            if cmd == "enter":
                world.put(trial_box(n, trials_done))  # in view, then its tag enters the field
                trials_done += 1
                print(f"entered {time.monotonic():.6f}", flush=True)
            elif cmd == "leave":
                world.remove(epc(trial))
                print("left", flush=True)

    with tempfile.TemporaryDirectory() as tmp:
        write_store(Path(tmp), n)
        run_demo_stack(Path(tmp), make_app, control)


async def _posed(app, epc_: str) -> None:  # type: ignore[no-untyped-def]
    store = app.state.service.store
    for _ in range(600):
        got = store.get(epc_)
        if got is not None and got.pose.status == "ok":
            return
        await asyncio.sleep(0.02)
    raise RuntimeError(f"{epc_} was not posed while the shelf filled")


def _core_sum_count(url: str) -> tuple[float, float]:
    import httpx

    text = httpx.get(url + "/metrics", timeout=10).text
    s = re.search(r"^rfid_pose_pose_core_seconds_sum ([\d.e+-]+)$", text, re.M)
    c = re.search(r"^rfid_pose_pose_core_seconds_count ([\d.e+-]+)$", text, re.M)
    return (float(s.group(1)) if s else 0.0, float(c.group(1)) if c else 0.0)


async def measure(server: Child, n: int, trials: int) -> tuple[list[float], float]:
    import websockets

    assert server.popen.stdout is not None
    url = server.first.replace("http", "ws") + "/ws/poses"
    target = epc(n - 1)
    out: list[float] = []
    rng = random.Random(3)
    async with websockets.connect(url, max_size=None) as ws:
        await ws.recv()  # snapshot

        async def next_pose(pred) -> dict:  # type: ignore[no-untyped-def,type-arg]
            while True:
                msg = json.loads(await asyncio.wait_for(ws.recv(), 60))
                if isinstance(msg, dict) and msg.get("epc") == target and pred(msg):
                    return msg

        filled = await asyncio.to_thread(server.popen.stdout.readline)
        assert filled.strip() == "filled", filled
        before = _core_sum_count(server.first)
        for k in range(VARIANTS + trials):  # the first VARIANTS trials render their frames: not counted
            if k == VARIANTS:
                before = _core_sum_count(server.first)
            server.send("enter")
            line = await asyncio.to_thread(server.popen.stdout.readline)
            entered = float(line.split()[1])
            await next_pose(lambda m: m["status"] == "ok" and m["present"])
            if k >= VARIANTS:
                out.append((time.monotonic() - entered) * 1000)
            server.send("leave")
            await asyncio.to_thread(server.popen.stdout.readline)
            await next_pose(lambda m: not m["present"])
            await asyncio.sleep(rng.uniform(0, POLL_S))
        after = _core_sum_count(server.first)
    frames = after[1] - before[1]
    core_ms = (after[0] - before[0]) / frames * 1000 if frames else float("nan")
    return out, core_ms


def core_in_process(n: int, repeats: int = 30) -> tuple[float, float, int]:
    """Pose core + shelf policy on one rendered n-box frame (640x480): p50, p99 ms, patterns found."""
    from app.pose.dims import Dims
    from app.pose.estimate import analyse_frame
    from app.shelf_policy import ShelfPolicy
    from app.sim.render import CameraModel, render

    rng = random.Random(11)
    boxes = [slot_box(i, rng) for i in range(n)]
    cam = CameraModel.thesis_bench(640, 480)
    image = render([b.placement() for b in boxes], cam, seed=1).image
    cal = cam.to_calibration()
    dims = [Dims.sorted(*DIMS)]
    policy = ShelfPolicy()
    for b in boxes:
        policy.arrived(b.epc, 1)
        policy.set_dims(b.epc, dims[0])
    times = []
    found = 0
    for _ in range(repeats):
        t = time.perf_counter()
        analysis = analyse_frame(image, cal, dims)
        policy.decide(dims, analysis.detections)
        times.append((time.perf_counter() - t) * 1000)
        found = len(analysis.detections)
    return quantile(times, 0.5), quantile(times, 0.99), found


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--serve", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--trials", type=int, default=30)
    parser.add_argument("--boxes", default="1,5,20", help="boxes in view, comma-separated (max 20)")
    args = parser.parse_args()
    if args.serve:
        serve(args.serve)
        return
    counts = [int(x) for x in args.boxes.split(",")]
    if any(not 1 <= c <= COLS * ROWS for c in counts):
        raise SystemExit(f"--boxes: 1..{COLS * ROWS}")
    print(
        f"machine: {machine()}; poll interval {POLL_S * 1000:.0f} ms, reads_to_arrive 1, 640x480", flush=True
    )
    p50_one = None
    for n in counts:
        server = Child([sys.executable, __file__, "--serve", str(n)], stdin=True)
        try:
            lat, core_ms = asyncio.run(measure(server, n, args.trials))
        finally:
            server.stop()
        p50 = quantile(lat, 0.5)
        if n == counts[0]:
            p50_one = p50
        c50, c99, found = core_in_process(n)
        print(
            json.dumps(
                {
                    "boxes": n,
                    "trials": len(lat),
                    "p50_ms": round(p50, 1),
                    "p99_ms": round(quantile(lat, 0.99), 1),
                    "min_ms": round(min(lat), 1),
                    "max_ms": round(max(lat), 1),
                    "ratio_to_first_p50": round(p50 / p50_one, 2) if p50_one else None,
                    "service_pose_core_ms_per_frame": round(core_ms, 1),
                    "in_process_core_and_policy_p50_ms": round(c50, 1),
                    "in_process_core_and_policy_p99_ms": round(c99, 1),
                    "patterns_found": found,
                }
            ),
            flush=True,
        )


if __name__ == "__main__":
    main()
