"""Figures for the service's hardening (issue 15), measured on a real `rfid-pose serve` process:

1. RSS of the server under repeated 40 Mpx uploads (8000 x 5000 PNG, flat grey: small file, big
   image), sequentially and four at once;
2. how long the event loop freezes while a crafted JPEG (20 MB of empty segments before any frame
   header) is uploaded: the worst `/healthz` latency during the upload, beside the plain one;
3. how long SIGTERM takes to end the process with three uploads of a 2000 x 2000 noise image in
   flight (bounded at 60 s, then kill -9, as an operator would).

`--tree DIR` runs the server from another checkout (e.g. `--tree /work/main` for "before"), same
machine, same run: compare the two trees' lines, not absolute times (the machine is shared).

    python benchmarks/bench_service_hardening.py [--tree DIR] [--uploads 10]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import httpx
import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from app.sim.render import CameraModel  # noqa: E402

FORM = {"length": "254", "width": "127", "height": "50.8"}


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start(tree: Path, extra_env: dict[str, str]) -> tuple[subprocess.Popen[str], str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("RFID_POSE_")}
    env.update(
        PYTHONPATH=str(tree),
        RFID_POSE_READER__URL=f"socket://127.0.0.1:{closed_port()}",
        RFID_POSE_LOG_LEVEL="warning",
        **extra_env,
    )
    proc = subprocess.Popen(
        [sys.executable, "-m", "app", "serve", "--port", "0"],
        cwd=tree,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    assert proc.stdout is not None
    url = proc.stdout.readline().strip()
    for _ in range(600):
        try:
            if httpx.get(url + "/healthz", timeout=5).status_code == 200:
                break
        except httpx.TransportError:
            time.sleep(0.1)
    return proc, url


def stop(proc: subprocess.Popen[str], bound_s: float = 60.0) -> tuple[float, bool]:
    """(seconds from SIGTERM to exit, whether it needed kill -9)."""
    started = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(bound_s)
        return time.monotonic() - started, False
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        return time.monotonic() - started, True


def png(image: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".png", image)
    assert ok
    return data.tobytes()


def calibration(w: int, h: int) -> bytes:
    return json.dumps(CameraModel.thesis_bench(w, h).to_calibration().to_file()).encode()


def post(url: str, image: bytes, calib: bytes | None, timeout: float = 300) -> int:
    files = {"image": ("i.png", image)}
    if calib is not None:
        files["calibration"] = ("c.json", calib)
    try:
        return httpx.post(url + "/detect", files=files, data=FORM, timeout=timeout).status_code
    except httpx.HTTPError:
        return -1


def bench_rss(tree: Path, env: dict[str, str], uploads: int) -> None:
    big = png(np.full((5000, 8000, 3), 128, np.uint8))
    calib = calibration(8000, 5000)
    proc, url = start(tree, env)
    try:
        before = rss_mb(proc.pid)
        statuses, after_each = [], []
        for _ in range(uploads):
            statuses.append(post(url, big, calib))
            after_each.append(rss_mb(proc.pid))
        peak = [before]
        done = threading.Event()

        def sample() -> None:
            while not done.is_set():
                peak.append(rss_mb(proc.pid))
                time.sleep(0.02)

        sampler = threading.Thread(target=sample)
        sampler.start()
        threads = [threading.Thread(target=lambda: statuses.append(post(url, big, calib))) for _ in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        done.set()
        sampler.join()
        settled = rss_mb(proc.pid)
        print(
            f"  RSS, {uploads} sequential 40 Mpx uploads: {before:.0f} MB before, "
            f"{after_each[0]:.0f} MB after the first, {after_each[-1]:.0f} MB after the last "
            f"(max {max(after_each):.0f} MB); 4 at once: peak {max(peak):.0f} MB, {settled:.0f} MB after"
        )
        print(f"  statuses: {sorted(set(statuses))} ({len(big) / 1e6:.2f} MB PNG)")
    finally:
        stop(proc)


def bench_loop_freeze(tree: Path, env: dict[str, str]) -> None:
    crafted = b"\xff\xd8" + b"\xff\xe0\x00\x02" * 4_990_000  # just under the 20 MB body limit
    proc, url = start(tree, env)
    try:
        with httpx.Client(base_url=url, timeout=60) as client:
            plain = []
            for _ in range(50):
                t0 = time.perf_counter()
                client.get("/healthz")
                plain.append(time.perf_counter() - t0)
            during: list[float] = []
            status: list[int] = []
            sender = threading.Thread(
                target=lambda: status.append(
                    httpx.post(
                        url + "/detect", files={"image": ("c.jpg", crafted)}, data=FORM, timeout=120
                    ).status_code
                )
            )
            sender.start()
            while sender.is_alive():
                t0 = time.perf_counter()
                client.get("/healthz")
                during.append(time.perf_counter() - t0)
            sender.join()
        print(
            f"  /healthz latency: plain median {statistics.median(plain) * 1000:.1f} ms, max "
            f"{max(plain) * 1000:.1f} ms; during the crafted 20 MB JPEG upload "
            f"max {max(during) * 1000:.1f} ms "
            f"over {len(during)} requests (upload answered {status})"
        )
    finally:
        stop(proc)


def bench_shutdown(tree: Path, env: dict[str, str]) -> None:
    rng = np.random.default_rng(7)
    noise = png(rng.integers(0, 256, (2000, 2000, 3), dtype=np.uint8))
    calib = calibration(2000, 2000)
    proc, url = start(tree, env)
    statuses: list[int] = []
    threads = [
        threading.Thread(target=lambda: statuses.append(post(url, noise, calib, 120))) for _ in range(3)
    ]
    for t in threads:
        t.start()
    time.sleep(3.0)  # uploaded and in the pose core (or waiting for it)
    took, killed = stop(proc)
    for t in threads:
        t.join(130)
    print(
        f"  SIGTERM with 3 noise uploads in flight: {'killed (-9) after' if killed else 'exited in'} "
        f"{took:.2f} s; clients got {statuses}"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tree", type=Path, default=REPO, help="checkout to run the server from")
    parser.add_argument("--uploads", type=int, default=10)
    parser.add_argument("--only", choices=["rss", "freeze", "shutdown"])
    args = parser.parse_args()
    tree = args.tree.resolve()
    # 40 Mpx is above this tree's default cap (24 Mpx); main has a fixed 40 Mpx limit and no setting.
    new = (tree / "app" / "service" / "uploads.py").is_file()
    env = {"RFID_POSE_HTTP__MAX_UPLOAD_PIXELS": "40000000"} if new else {}
    print(f"server tree: {tree} ({'with' if new else 'without'} the upload pool)")
    if args.only in (None, "rss"):
        bench_rss(tree, env, args.uploads)
    if args.only in (None, "freeze"):
        bench_loop_freeze(tree, env)
    if args.only in (None, "shutdown"):
        bench_shutdown(tree, env)


if __name__ == "__main__":
    main()
