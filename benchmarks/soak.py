"""Soak: the service for N minutes under faults and load, sampling what a leak or a stall shows in.

    python benchmarks/soak.py --minutes 30 [--plot docs/img/soak.png] [--json out.json]

Real processes on 127.0.0.1 only: the reader simulator (`rfid-pose reader-sim`, R2000 over TCP,
with its control port), a PML store that fails on demand (benchmarks/soak_store.py), and
`rfid-pose serve` reading them, with a `file:` camera whose image this script swaps. On a schedule
(one fault every `--fault-every` seconds, in turn): reader unplug (3 s), reader line noise
(checksum errors, garbage, split replies), PML 503s (5 s), PML stalls past the read timeout (5 s),
camera drop-out (the image file gone, 4 s), noise frames (4 s). Tags arrive and leave: a resident
box, visitors that replace it, a second tag that makes the field ambiguous, a tag without a PML.
Load: a fast websocket client that records every message, slow ones, ones that connect and leave at
once, REST requests at a bounded rate, and hostile uploads to POST /detect (wrong formats, truncated
and lying headers, over-size bodies, missing fields, noise images).

Every second it samples the service process: RSS, open files, threads (from /proc), asyncio tasks,
websocket clients, loop-lag histogram, pose counts (from /metrics). At the end it prints a table over
time, the growth per hour after warm-up (least squares), loop-lag p99, the longest stretch without a
pose while exactly one box with a PML was in the field, and whether every arrival got a status; it
writes a PNG plot (matplotlib, the `bench` extra) and, with --json, the figures.

Every loop is bounded in rate and ends with the run. Exit status 0 when the run completed (the
figures say whether targets were met); tests/test_soak.py runs a short one and checks the counts.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import itertools
import json
import os
import random
import shutil
import signal
import sys
import tempfile
import time
import zlib
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from service_common import bucket_quantile, counter, histogram  # noqa: E402

from app.pml.parser import format_pml  # noqa: E402

SAMPLE = REPO / "app" / "samples"
DIMS = (152.0, 101.6, 50.8)  # the box in app/samples/shelf.png
RESIDENT = "3034257BF7194E4000003039"
VISITORS = ["3034257BF7194E400000303A", "3034257BF7194E8000000001", "3034257BF7194E8000000002"]
SECOND = "3034257BF7194EC0000003E8"  # in the field beside another: ambiguous
NO_PML = "3114257BF4499602D2000000"  # the store has no document for it
FAULTS = ("reader_unplug", "pml_5xx", "camera_drop", "reader_noise", "pml_stall", "noise_frames")
FAULT_SECONDS = {"reader_unplug": 3.0, "pml_5xx": 5.0, "camera_drop": 4.0, "reader_noise": 2.0,
                 "pml_stall": 5.0, "noise_frames": 4.0}
LOST_TIMEOUT_S = 2.0


@dataclass
class Run:
    base: str
    pid: int
    control: tuple[asyncio.StreamReader, asyncio.StreamWriter]
    store_url: str
    camera_path: Path
    shelf_png: bytes
    noise_png: bytes
    t0: float = field(default_factory=time.monotonic)
    stop: asyncio.Event = field(default_factory=asyncio.Event)
    field_log: list[tuple[float, frozenset[str]]] = field(default_factory=list)
    in_field: set[str] = field(default_factory=set)
    faults: list[tuple[float, str, float]] = field(default_factory=list)
    ws_messages: list[tuple[float, str, str]] = field(default_factory=list)
    ws_counts: Counter[str] = field(default_factory=Counter)
    http: Counter[str] = field(default_factory=Counter)
    uploads: Counter[str] = field(default_factory=Counter)
    samples: list[dict[str, Any]] = field(default_factory=list)
    lock: asyncio.Lock = field(default_factory=asyncio.Lock)
    skip: frozenset[str] = frozenset()

    def now(self) -> float:
        return time.monotonic() - self.t0


# The same 50 ms sleep as the service's lag watcher, in an otherwise idle process: what the shared
# machine's scheduler alone does to an event loop. Bucket bounds as the service's histogram.
LAG_PEER = """
import asyncio, json, signal, sys, time
BUCKETS = (0.0005, 0.001, 0.002, 0.003, 0.004, 0.005, 0.0075, 0.01, 0.02, 0.05, 0.1, 0.25, 1.0)
async def main():
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    loop.add_signal_handler(signal.SIGINT, stop.set)
    print("ready", flush=True)
    counts = [0] * (len(BUCKETS) + 1)
    while not stop.is_set():
        start = loop.time()
        await asyncio.sleep(0.05)
        lag = max(0.0, loop.time() - start - 0.05)
        counts[next((i for i, b in enumerate(BUCKETS) if lag <= b), len(BUCKETS))] += 1
    cum, total = {}, 0
    for b, c in zip((*BUCKETS, float("inf")), counts):
        total += c
        cum[b] = total
    print(json.dumps({str(k): v for k, v in cum.items()}), flush=True)
asyncio.run(main())
"""


# -- processes ----------------------------------------------------------------------------------


async def spawn(args: list[str], log: Path, env: dict[str, str], lines: int = 1) -> tuple[Any, list[str]]:
    proc = await asyncio.create_subprocess_exec(
        *args, cwd=REPO, env={**os.environ, **env}, stdin=asyncio.subprocess.DEVNULL,
        stdout=asyncio.subprocess.PIPE, stderr=log.open("ab"),
    )
    assert proc.stdout is not None
    out = []
    for _ in range(lines):
        async with asyncio.timeout(60):
            line = (await proc.stdout.readline()).decode().strip()
        if not line:
            raise RuntimeError(f"{args} printed nothing (see {log})")
        out.append(line)
    return proc, out


async def stop_process(proc: Any, timeout_s: float = 30.0) -> tuple[int | None, float]:
    """SIGINT, then the time it took to exit (SIGKILL after `timeout_s`)."""
    if proc.returncode is not None:
        return proc.returncode, 0.0
    started = time.monotonic()
    proc.send_signal(signal.SIGINT)
    try:
        async with asyncio.timeout(timeout_s):
            await proc.wait()
    except TimeoutError:
        proc.kill()
        await proc.wait()
        return None, time.monotonic() - started
    return proc.returncode, time.monotonic() - started


def proc_stats(pid: int) -> dict[str, float]:
    status = Path(f"/proc/{pid}/status").read_text()
    rss = next(int(line.split()[1]) for line in status.splitlines() if line.startswith("VmRSS:")) / 1024
    threads = next(int(line.split()[1]) for line in status.splitlines() if line.startswith("Threads:"))
    return {"rss_mb": rss, "threads": threads, "fds": len(os.listdir(f"/proc/{pid}/fd"))}


# -- the field and the faults -------------------------------------------------------------------


async def control(run: Run, line: str) -> str:
    reader, writer = run.control
    async with run.lock:
        writer.write(line.encode() + b"\n")
        await writer.drain()
        async with asyncio.timeout(10):
            answer = (await reader.readline()).decode().strip()
    if not answer.startswith("ok"):
        raise RuntimeError(f"reader-sim said {answer!r} to {line!r}")
    return answer


async def put(run: Run, epc: str) -> None:
    await control(run, f"put {epc} 1 -50 0")
    run.in_field.add(epc)
    run.field_log.append((run.now(), frozenset(run.in_field)))


async def remove(run: Run, epc: str) -> None:
    await control(run, f"remove {epc}")
    run.in_field.discard(epc)
    run.field_log.append((run.now(), frozenset(run.in_field)))


async def field_script(run: Run) -> None:
    """A 40 s cycle: the resident box, a visitor in its place, a second tag beside it, a tag
    without PML beside it."""
    visitors = iter(VISITORS * 10_000)
    await put(run, RESIDENT)
    while not run.stop.is_set():
        for step in range(4):
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(run.stop.wait(), 10.0)
            if run.stop.is_set():
                return
            if step == 0:
                visitor = next(visitors)
                await remove(run, RESIDENT)
                await put(run, visitor)
            elif step == 1:
                await remove(run, visitor)
                await put(run, RESIDENT)
            elif step == 2:
                await put(run, SECOND if random.random() < 0.5 else NO_PML)
            else:
                for epc in (SECOND, NO_PML):
                    if epc in run.in_field:
                        await remove(run, epc)


def write_atomically(path: Path, data: bytes) -> None:
    tmp = path.with_suffix(".tmp.png")
    tmp.write_bytes(data)
    os.replace(tmp, path)


async def fault_script(run: Run, every_s: float) -> None:
    async with httpx.AsyncClient(timeout=10) as store:
        k = 0
        while not run.stop.is_set():
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(run.stop.wait(), every_s)
            if run.stop.is_set():
                return
            kind = FAULTS[k % len(FAULTS)]
            k += 1
            if kind in run.skip:
                continue
            seconds = FAULT_SECONDS[kind]
            run.faults.append((run.now(), kind, seconds))
            if kind == "reader_unplug":
                await control(run, f"fault unplug {seconds}")
            elif kind == "reader_noise":
                for fault in ("checksum", "garbage", "split"):
                    await control(run, f"fault {fault} 5")
            elif kind in ("pml_5xx", "pml_stall"):
                mode = "5xx" if kind == "pml_5xx" else "stall"
                await store.post(f"{run.store_url}/_fault", params={"mode": mode, "seconds": seconds})
            elif kind == "camera_drop":
                run.camera_path.unlink()
                await asyncio.sleep(seconds)
                write_atomically(run.camera_path, run.shelf_png)
            elif kind == "noise_frames":
                write_atomically(run.camera_path, run.noise_png)
                await asyncio.sleep(seconds)
                write_atomically(run.camera_path, run.shelf_png)


# -- clients -------------------------------------------------------------------------------------


async def ws_fast(run: Run) -> None:
    """Reads everything and records (time, EPC, status) of every pose it is told about."""
    import websockets

    url = run.base.replace("http://", "ws://") + "/ws/poses"
    while not run.stop.is_set():
        try:
            async with websockets.connect(url, max_size=None, open_timeout=10) as ws:
                run.ws_counts["fast_connects"] += 1
                while not run.stop.is_set():
                    try:
                        raw = await asyncio.wait_for(ws.recv(), 1.0)
                    except TimeoutError:
                        continue
                    msg = json.loads(raw)
                    t = run.now()
                    for pose in msg if isinstance(msg, list) else [msg]:
                        if isinstance(pose, dict) and pose.get("epc"):
                            run.ws_messages.append((t, pose["epc"], pose.get("status", "?")))
        except Exception as exc:  # a close by the server is counted and the client comes back
            run.ws_counts[f"fast_closed_{type(exc).__name__}"] += 1
            await asyncio.sleep(0.5)


async def ws_slow(run: Run, k: int) -> None:
    """Reads one message every 2 s and re-subscribes now and then."""
    import websockets

    url = run.base.replace("http://", "ws://") + "/ws/poses"
    while not run.stop.is_set():
        try:
            async with websockets.connect(url, max_size=None, max_queue=2, open_timeout=10) as ws:
                run.ws_counts["slow_connects"] += 1
                n = 0
                while not run.stop.is_set():
                    await asyncio.sleep(2.0)
                    with contextlib.suppress(TimeoutError):
                        await asyncio.wait_for(ws.recv(), 0.5)
                    n += 1
                    if n % 5 == 0:
                        await ws.send(json.dumps({"subscribe": [RESIDENT, *VISITORS] if n % 10 else None}))
        except Exception as exc:
            run.ws_counts[f"slow_closed_{type(exc).__name__}"] += 1
            await asyncio.sleep(1.0)


async def ws_churn(run: Run) -> None:
    """Connects, takes the snapshot, leaves; again every 2 s (a leak per connection would show)."""
    import websockets

    url = run.base.replace("http://", "ws://") + "/ws/poses"
    while not run.stop.is_set():
        try:
            async with websockets.connect(url, open_timeout=10) as ws:
                await asyncio.wait_for(ws.recv(), 5)
                run.ws_counts["churn_connects"] += 1
        except Exception as exc:
            run.ws_counts[f"churn_failed_{type(exc).__name__}"] += 1
        await asyncio.sleep(2.0)


async def rest_load(run: Run, rate: float) -> None:
    paths = ["/healthz", "/readyz", "/poses", "/tags", f"/pose/{RESIDENT}", "/poses?present=true",
             "/pose/NOT-AN-EPC", f"/pose/{'0' * 24}", "/frame.jpg", f"/pose/{RESIDENT}?fresh=true"]
    async with httpx.AsyncClient(base_url=run.base, timeout=15) as client:
        k = 0
        while not run.stop.is_set():
            path = paths[k % len(paths)]
            k += 1
            try:
                r = await client.get(path)
                run.http[f"{r.status_code}"] += 1
            except httpx.HTTPError as exc:
                run.http[type(exc).__name__] += 1
            await asyncio.sleep(1.0 / rate)


def hostile_bodies(run: Run) -> list[tuple[str, dict[str, Any], dict[str, str]]]:
    form = {"length": "152", "width": "101.6", "height": "50.8"}
    png_magic = b"\x89PNG\r\n\x1a\n"
    ihdr = b"IHDR" + (60_000).to_bytes(4, "big") * 2 + b"\x08\x02\x00\x00\x00"
    lying = png_magic + b"\x00\x00\x00\r" + ihdr + zlib.crc32(ihdr).to_bytes(4, "big")
    jpeg_loop = b"\xff\xd8" + b"\xff\xe0\x00\x02" * 2000
    return [
        ("garbage", {"image": ("x.png", os.urandom(2000), "image/png")}, form),
        ("truncated_png", {"image": ("x.png", png_magic + b"\x00\x00", "image/png")}, form),
        ("lying_png_header", {"image": ("x.png", lying, "image/png")}, form),
        ("jpeg_marker_walk", {"image": ("x.jpg", jpeg_loop, "image/jpeg")}, form),
        ("over_size", {"image": ("x.png", png_magic + os.urandom(1_200_000), "image/png")}, form),
        ("missing_fields", {"image": ("x.png", run.shelf_png, "image/png")}, {"length": "152"}),
        ("bad_dims", {"image": ("x.png", run.shelf_png, "image/png")}, {**form, "width": "-1"}),
        ("noise_image", {"image": ("n.png", run.noise_png, "image/png")}, form),
        ("valid", {"image": ("s.png", run.shelf_png, "image/png")}, form),
    ]


async def hostile_uploads(run: Run, every_s: float) -> None:
    bodies = hostile_bodies(run)
    async with httpx.AsyncClient(base_url=run.base, timeout=30) as client:
        k = 0
        while not run.stop.is_set():
            name, files, data = bodies[k % len(bodies)]
            k += 1
            if name in run.skip:
                continue
            try:
                r = await client.post("/detect", files=files, data=data)
                run.uploads[f"{name} {r.status_code}"] += 1
            except httpx.HTTPError as exc:
                run.uploads[f"{name} {type(exc).__name__}"] += 1
            await asyncio.sleep(every_s)


# -- sampling ------------------------------------------------------------------------------------


def gauge_value(text: str, name: str) -> float:
    return counter(text, f"rfid_pose_{name}")


async def sampler(run: Run, every_s: float) -> None:
    async with httpx.AsyncClient(base_url=run.base, timeout=10) as client:
        while not run.stop.is_set():
            due = time.monotonic() + every_s
            await sample_once(run, client)
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(run.stop.wait(), max(0.0, due - time.monotonic()))


async def sample_once(run: Run, client: httpx.AsyncClient) -> None:
    try:
        text = (await client.get("/metrics")).text
    except httpx.HTTPError:
        run.http["metrics_failed"] += 1
        return
    s: dict[str, Any] = {"t": run.now(), **proc_stats(run.pid)}
    s["tasks"] = gauge_value(text, "asyncio_tasks")
    s["ws_clients"] = gauge_value(text, "ws_clients")
    s["pose_queue"] = gauge_value(text, "pose_queue")
    s["poses_ok"] = counter(text, "rfid_pose_poses_total", '{status="ok"}')
    s["poses_all"] = sum(
        counter(text, "rfid_pose_poses_total", f'{{status="{st}"}}')
        for st in ("ok", "no_pattern", "ambiguous", "pml_error", "camera_error", "reader_error", "pending")
    )
    s["arrivals"] = counter(text, "rfid_pose_presence_events_total", '{kind="arrived"}')
    s["lag"] = histogram(text, "rfid_pose_event_loop_lag_seconds")
    run.samples.append(s)


# -- analysis ------------------------------------------------------------------------------------


def slope_per_hour(ts: list[float], ys: list[float]) -> float:
    if len(ts) < 3 or max(ts) - min(ts) < 1:
        return float("nan")
    return float(np.polyfit(np.array(ts), np.array(ys, dtype=float), 1)[0] * 3600)


def posable_windows(run: Run, end: float) -> list[tuple[float, float]]:
    """Stretches in which exactly one tag with a PML was in the field (from this script's own log),
    less the time presence needs to see the change (arrival) or to forget the previous tag."""
    out = []
    log = [*run.field_log, (end, frozenset())]
    for (t, tags), (t_next, _) in itertools.pairwise(log):
        if len(tags) == 1 and NO_PML not in tags:
            start, stop = t + LOST_TIMEOUT_S + 1.0, t_next
            if stop > start:
                out.append((start, stop))
    return out


def fault_at(run: Run, a: float, b: float) -> bool:
    return any(t < b and t + d > a for t, _, d in run.faults)


def longest_pose_gap(run: Run, windows: list[tuple[float, float]]) -> tuple[float, float]:
    """The longest stretch inside a posable window without a new ok pose (from the 1 s samples),
    and the longest such stretch that overlapped no fault."""
    worst = worst_clean = 0.0
    samples = run.samples
    for a, b in windows:
        last = None
        prev_ok = None
        for s in samples:
            if not a <= s["t"] <= b:
                continue
            if prev_ok is None or s["poses_ok"] > prev_ok or last is None:
                if last is not None and prev_ok is not None:
                    gap = s["t"] - last
                    worst = max(worst, gap)
                    if not fault_at(run, last, s["t"]):
                        worst_clean = max(worst_clean, gap)
                last = s["t"]
            prev_ok = s["poses_ok"]
        if last is not None:
            gap = b - last
            worst = max(worst, gap)
            if not fault_at(run, last, b):
                worst_clean = max(worst_clean, gap)
    return worst, worst_clean


def orphan_arrivals(run: Run, end: float, settle_s: float) -> tuple[int, int]:
    """Arrivals (a `pending` message) and those never followed by another status for that EPC."""
    arrivals = orphans = 0
    by_epc: dict[str, list[tuple[float, str]]] = {}
    for t, epc, status in run.ws_messages:
        by_epc.setdefault(epc, []).append((t, status))
    for msgs in by_epc.values():
        for i, (t, status) in enumerate(msgs):
            if status != "pending" or (i and msgs[i - 1][1] == "pending"):
                continue
            if t > end - settle_s:
                continue
            arrivals += 1
            if not any(st != "pending" for _, st in msgs[i + 1 :]):
                orphans += 1
    return arrivals, orphans


def lag_p99(samples: list[dict[str, Any]]) -> float:
    if len(samples) < 2:
        return float("nan")
    le, n = bucket_quantile(samples[0]["lag"], samples[-1]["lag"], 0.99)
    return le if n else float("nan")


def analyse(run: Run, minutes: float, settle_s: float, shutdown: tuple[int | None, float]) -> dict[str, Any]:
    end = run.samples[-1]["t"]
    warm = min(120.0, max(20.0, 0.1 * minutes * 60))
    steady = [s for s in run.samples if s["t"] >= warm]
    growth = {k: slope_per_hour([s["t"] for s in steady], [s[k] for s in steady])
              for k in ("rss_mb", "fds", "threads", "tasks", "ws_clients")}
    spans = {k: (min(s[k] for s in steady), max(s[k] for s in steady)) for k in growth}
    windows = posable_windows(run, end)
    gap, gap_clean = longest_pose_gap(run, windows)
    arrivals, orphans = orphan_arrivals(run, end, settle_s)
    service_5xx = sum(v for k, v in run.http.items() if k.startswith("5") and k not in ("503", "504"))
    upload_5xx = sum(v for k, v in run.uploads.items() if k.split()[-1].startswith("5")
                     and not k.endswith(" 503"))
    return {
        "minutes": minutes,
        "warm_up_s": warm,
        "samples": len(run.samples),
        "growth_per_hour": growth,
        "steady_min_max": spans,
        "rss_mb_start_end": (steady[0]["rss_mb"], steady[-1]["rss_mb"]),
        "loop_lag_p99_s": lag_p99(steady),
        "longest_pose_gap_s": gap,
        "longest_pose_gap_without_fault_s": gap_clean,
        "longest_fault_s": max(FAULT_SECONDS.values()),
        "faults": Counter(kind for _, kind, _ in run.faults),
        "arrivals_seen_on_ws": arrivals,
        "arrivals_without_status": orphans,
        "arrivals_counted_by_service": run.samples[-1]["arrivals"],
        "poses_ok": run.samples[-1]["poses_ok"],
        "poses_all": run.samples[-1]["poses_all"],
        "ws": dict(run.ws_counts),
        "http": dict(run.http),
        "uploads": dict(run.uploads),
        "service_5xx": service_5xx,
        "upload_5xx": upload_5xx,
        "shutdown": {"exit_code": shutdown[0], "seconds": shutdown[1]},
        "timeline": {
            "faults": run.faults,
            "field": [(t, sorted(tags)) for t, tags in run.field_log],
            "samples": [{k: v for k, v in x.items() if k != "lag"} for x in run.samples],
            "lag_p99_per_10s": [
                (b["t"], lag_p99([a, b]))
                for a, b in zip(run.samples[::10], run.samples[10::10], strict=False)
            ],
            "ws_messages": run.ws_messages,
        },
    }


def table(run: Run, rows: int = 16) -> str:
    samples = run.samples
    step = max(1, len(samples) // rows)
    picked = samples[::step]
    if picked[-1] is not samples[-1]:
        picked.append(samples[-1])
    head = ("| t (s) | RSS MB | open fds | threads | asyncio tasks | ws clients | loop lag p99 ms "
            "| ok poses/s |")
    out = [head, "|" + "---|" * 8]
    prev = samples[0]
    for s in picked:
        window = [x for x in samples if prev["t"] <= x["t"] <= s["t"]]
        lag = lag_p99(window) if len(window) > 1 else float("nan")
        dt = s["t"] - prev["t"]
        rate = (s["poses_ok"] - prev["poses_ok"]) / dt if dt > 0 else float("nan")
        out.append(f"| {s['t']:.0f} | {s['rss_mb']:.1f} | {s['fds']:.0f} | {s['threads']:.0f} | "
                   f"{s['tasks']:.0f} | {s['ws_clients']:.0f} | {lag * 1000:.1f} | {rate:.2f} |")
        prev = s
    return "\n".join(out)


def plot(run: Run, path: Path, result: dict[str, Any]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.array([s["t"] for s in run.samples]) / 60
    fig, axes = plt.subplots(3, 2, figsize=(11, 8), sharex=True)
    panels = [("rss_mb", "RSS (MB)"), ("fds", "open file descriptors"), ("threads", "threads"),
              ("tasks", "asyncio tasks")]
    for ax, (key, title) in zip(axes.flat, panels, strict=False):
        ax.plot(t, [s[key] for s in run.samples], lw=1)
        ax.set_title(title, fontsize=10)
        ax.set_ylim(bottom=0)
    lag_t, lag_v, rate_t, rate_v = [], [], [], []
    w = 30
    for i in range(w, len(run.samples), w):
        a, b = run.samples[i - w], run.samples[i]
        lag_t.append(b["t"] / 60)
        lag_v.append(lag_p99([a, b]) * 1000)
        rate_t.append(b["t"] / 60)
        rate_v.append((b["poses_ok"] - a["poses_ok"]) / (b["t"] - a["t"]))
    axes[2][0].step(lag_t, lag_v, where="post")
    axes[2][0].axhline(20, color="red", lw=0.8, ls="--")
    axes[2][0].set_title("event-loop lag p99 per 30 s (ms, bucket bound; target 20)", fontsize=10)
    axes[2][1].plot(rate_t, rate_v)
    axes[2][1].set_title("ok poses per second (30 s windows)", fontsize=10)
    for ax in axes.flat:
        for ft, _kind, d in run.faults:
            ax.axvspan(ft / 60, (ft + d) / 60, color="orange", alpha=0.12, lw=0)
    for ax in axes[2]:
        ax.set_xlabel("minutes")
    fig.suptitle(f"soak: {result['minutes']:g} min, faults shaded; RSS growth "
                 f"{result['growth_per_hour']['rss_mb']:+.1f} MB/h after {result['warm_up_s']:.0f} s warm-up",
                 fontsize=11)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)


# -- main ----------------------------------------------------------------------------------------


def noise_png(shape: tuple[int, int]) -> bytes:
    rng = np.random.default_rng(1)
    ok, buf = cv2.imencode(".png", rng.integers(0, 256, (*shape, 3), dtype=np.uint8))
    assert ok
    return buf.tobytes()


async def soak(args: argparse.Namespace) -> dict[str, Any]:
    work = Path(tempfile.mkdtemp(prefix="rfid-soak-"))
    pml_dir = work / "pml"
    pml_dir.mkdir()
    for epc in (RESIDENT, *VISITORS, SECOND):
        (pml_dir / f"{epc}.xml").write_bytes(format_pml(epc, *DIMS, unit="mm"))
    shelf_png = (SAMPLE / "shelf.png").read_bytes()
    shape = cv2.imdecode(np.frombuffer(shelf_png, np.uint8), cv2.IMREAD_GRAYSCALE).shape
    camera_path = work / "camera.png"
    camera_path.write_bytes(shelf_png)
    logs = work / "logs"
    logs.mkdir()
    py = sys.executable
    store, (store_url,) = await spawn([py, str(REPO / "benchmarks" / "soak_store.py"), "--dir", str(pml_dir)],
                                      logs / "store.log", {})
    sim, (reader_url, control_line) = await spawn(
        [py, "-m", "app", "reader-sim", "--protocol", "r2000", "--tcp", "0", "--control-port", "0",
         "--no-stdin", "--seed", "1"], logs / "reader-sim.log", {}, lines=2)
    env = {
        "PYTHONPATH": str(REPO),
        "RFID_POSE_READER__PROTOCOL": "r2000",
        "RFID_POSE_READER__URL": reader_url,
        "RFID_POSE_READER__LOST_TIMEOUT_S": str(LOST_TIMEOUT_S),
        "RFID_POSE_PML__URL_TEMPLATE": store_url + "/{epc}.xml",
        "RFID_POSE_PML__TTL_S": "3",
        "RFID_POSE_PML__READ_TIMEOUT_S": "2",
        "RFID_POSE_PML__RETRIES": "1",
        "RFID_POSE_CAMERA__SOURCE": f"file:{camera_path}",
        "RFID_POSE_CAMERA__CALIBRATION": str(SAMPLE / "shelf_calibration.json"),
        "RFID_POSE_POSE__REPOSE_INTERVAL_S": "1.0",
        "RFID_POSE_HTTP__MAX_UPLOAD_BYTES": "1000000",
        "RFID_POSE_LOG_LEVEL": "warning",
    }
    peer, _ = await spawn([py, "-c", LAG_PEER], logs / "lag-peer.log", {})
    probe_report = work / "probe.json"
    entry = [py, "-m", "app"]
    if args.probe or args.tracemalloc:  # the same service, with the stall sampler (and tracemalloc)
        entry = [py, str(REPO / "benchmarks" / "soak_probe.py"), "--report", str(probe_report),
                 *(["--tracemalloc", "--warm-s", "60"] if args.tracemalloc else [])]
    service, (base,) = await spawn([*entry, "serve", "--host", "127.0.0.1", "--port", "0"],
                                   logs / "service.log", env)
    shutdown: tuple[int | None, float] = (None, 0.0)
    try:
        host, port = control_line.removeprefix("control socket://").rsplit(":", 1)
        ctl = await asyncio.open_connection(host, int(port))
        run = Run(base, service.pid, ctl, store_url, camera_path, shelf_png, noise_png(shape),
                  skip=frozenset(args.skip))
        async with httpx.AsyncClient(timeout=5) as c:
            for _ in range(300):
                with contextlib.suppress(httpx.HTTPError):
                    if (await c.get(base + "/healthz")).status_code == 200:
                        break
                await asyncio.sleep(0.1)
        print(f"soak: service {base} (pid {service.pid}), reader {reader_url}, PML {store_url}, "
              f"{args.minutes:g} min, logs in {logs}", flush=True)
        run.t0 = time.monotonic()
        loads = [
            asyncio.create_task(sampler(run, 1.0)),
            asyncio.create_task(ws_fast(run)),
            *(asyncio.create_task(ws_slow(run, k)) for k in range(3)),
            asyncio.create_task(ws_churn(run)),
            asyncio.create_task(rest_load(run, args.rest_rate)),
            asyncio.create_task(hostile_uploads(run, 2.0)),
            asyncio.create_task(field_script(run)),
        ]
        faults = asyncio.create_task(fault_script(run, args.fault_every))
        progress_every = max(30.0, args.minutes * 60 / 20)
        deadline = args.minutes * 60
        while run.now() < deadline:
            await asyncio.sleep(min(progress_every, deadline - run.now()))
            if run.samples and not args.quiet:
                s = run.samples[-1]
                print(f"  t={s['t']:.0f}s RSS {s['rss_mb']:.1f} MB fds {s['fds']} threads {s['threads']} "
                      f"tasks {s['tasks']:.0f} ws {s['ws_clients']:.0f} ok poses {s['poses_ok']:.0f} "
                      f"faults {len(run.faults)}", flush=True)
            if service.returncode is not None:
                raise RuntimeError(f"the service exited ({service.returncode}); see {logs / 'service.log'}")
        # Settle: faults off, the field left as it is, the fast client still listening.
        faults.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await faults
        write_atomically(camera_path, shelf_png)
        async with httpx.AsyncClient(timeout=5) as c:
            await c.post(f"{store_url}/_fault", params={"mode": "ok"})
        await asyncio.sleep(args.settle)
        run.stop.set()
        results = await asyncio.gather(*loads, return_exceptions=True)
        for r in results:
            if isinstance(r, BaseException):
                raise r
        ctl[1].close()
        async with httpx.AsyncClient(base_url=base, timeout=10) as c:
            left_pending = [p["epc"] for p in (await c.get("/poses")).json() if p["status"] == "pending"]
        peer.send_signal(signal.SIGINT)
        assert peer.stdout is not None
        async with asyncio.timeout(10):
            peer_hist = {float(k): v for k, v in json.loads(await peer.stdout.readline()).items()}
    finally:
        shutdown = await stop_process(service)
        await stop_process(peer)
        await stop_process(sim)
        await stop_process(store)
    result = analyse(run, args.minutes, args.settle, shutdown)
    result["pending_at_end"] = left_pending
    le, n = bucket_quantile({}, peer_hist, 0.99)
    result["peer_loop_lag_p99_s"] = le if n else float("nan")
    result["logs"] = str(logs)
    print(table(run))
    print_summary(result)
    if probe_report.exists():
        result["probe"] = json.loads(probe_report.read_text())
        print_probe(result["probe"])
    if args.plot:
        plot(run, args.plot, result)
        print(f"plot: {args.plot}")
    if not args.keep_logs:
        shutil.rmtree(work, ignore_errors=True)
    return result


def print_summary(r: dict[str, Any]) -> None:
    g, span = r["growth_per_hour"], r["steady_min_max"]
    print(f"\nafter {r['warm_up_s']:.0f} s warm-up ({r['samples']} samples, 1 s apart):")
    for key, unit in (("rss_mb", "MB"), ("fds", ""), ("threads", ""), ("tasks", ""), ("ws_clients", "")):
        lo, hi = span[key]
        print(f"  {key:10s} growth {g[key]:+8.2f} {unit}/h   min {lo:.1f} max {hi:.1f}")
    print(f"  RSS {r['rss_mb_start_end'][0]:.1f} -> {r['rss_mb_start_end'][1]:.1f} MB")
    lag = r["loop_lag_p99_s"]
    print(f"  event-loop lag p99 <= {lag * 1000:.1f} ms (histogram bucket bound; target 20 ms); an idle "
          f"asyncio process beside it, same run: p99 <= {r['peer_loop_lag_p99_s'] * 1000:.1f} ms")
    print(f"  longest stretch without an ok pose while one box with a PML was in the field: "
          f"{r['longest_pose_gap_s']:.1f} s ({r['longest_pose_gap_without_fault_s']:.1f} s with no fault "
          f"in it; longest fault {r['longest_fault_s']:.0f} s)")
    print(f"  arrivals {r['arrivals_seen_on_ws']} seen on the websocket "
          f"({r['arrivals_counted_by_service']:.0f} counted by the service), "
          f"{r['arrivals_without_status']} left without a status; EPCs still pending at the end: "
          f"{r['pending_at_end'] or 'none'}")
    print(f"  poses stored: {r['poses_all']:.0f} ({r['poses_ok']:.0f} ok); faults: {dict(r['faults'])}")
    print(f"  REST: {r['http']}  (unexpected 5xx: {r['service_5xx']})")
    print(f"  uploads: {r['uploads']}")
    print(f"  websocket: {r['ws']}")
    print(f"  shutdown: exit {r['shutdown']['exit_code']} in {r['shutdown']['seconds']:.1f} s")


def print_probe(report: dict[str, Any]) -> None:
    loop = report["loop"]
    print(f"\nprobe: {loop['stalls']} stalls of the loop over {loop['stall_ms']:.0f} ms (longest "
          f"{loop['longest_stall_ms']:.0f} ms), sampled every {loop['sample_ms']:.0f} ms; by project frame:")
    for where, n in loop["samples_by_project_frame"][:12]:
        print(f"  {n:5d}  {where}")
    print("  by innermost frame:")
    for where, n in loop["samples_by_innermost_frame"][:8]:
        print(f"  {n:5d}  {where}")
    print(f"  other threads during stalls: {loop['other_threads_during_stalls'][:5]}")
    print(f"  garbage collections after {loop['gc_after_s']:.0f} s: {loop['gc']}")
    allocs = report.get("allocations")
    if allocs:
        print(f"  traced MB over time: {allocs['traced_mb_over_time']}")
        first = allocs["first_snapshot_at_s"]
        print(f"  top allocation growth since the snapshot at {first:.0f} s (kB, blocks):")
        for where, kb, n in allocs["top_growth_kb_since_first"][:12]:
            print(f"  {kb:+9.1f} kB {n:+6d}  {where}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=30.0)
    parser.add_argument("--fault-every", type=float, default=15.0, metavar="S", help="seconds between faults")
    parser.add_argument("--rest-rate", type=float, default=20.0, help="REST requests per second")
    parser.add_argument("--settle", type=float, default=10.0, help="seconds without faults at the end")
    parser.add_argument("--plot", type=Path, default=REPO / "benchmarks" / "_out" / "soak.png")
    parser.add_argument("--json", type=Path, help="write the figures here")
    parser.add_argument("--keep-logs", action="store_true", help="keep the temporary directory with the logs")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")
    parser.add_argument("--probe", action="store_true",
                        help="run the service under benchmarks/soak_probe.py: what held the loop over 20 ms")
    parser.add_argument("--tracemalloc", action="store_true",
                        help="--probe plus tracemalloc snapshots: what grew (slows the service: "
                        "its lag figures are off)")
    parser.add_argument("--skip", action="append", default=[], metavar="NAME",
                        help=f"leave out a fault ({', '.join(FAULTS)}) or an upload kind (repeatable)")
    args = parser.parse_args()
    result = asyncio.run(soak(args))
    if args.json:
        args.json.write_text(json.dumps(result, indent=1, default=lambda o: None if o != o else o))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
