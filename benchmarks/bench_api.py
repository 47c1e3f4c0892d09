"""REST benchmark of the service against a bare FastAPI peer, in the same run, from a separate process.

1. `GET /pose/{epc}` req/s (wrk, 2 threads, 32 connections, 10 s) of the full service — the demo
   stack: reader simulator on a pty polled at 10 Hz, PML store over HTTP, synthetic camera, the box
   re-posed at 10 Hz — divided by the req/s of a bare FastAPI + uvicorn endpoint returning a
   constant pose. Two alternating rounds; the figure is the ratio of the means. Target >= 0.8.
2. `GET /pose/{epc}` latency at a fixed 1,000 req/s (open loop, 16 keep-alive connections, 10 s,
   latency from the scheduled send time), service and peer. Target p99 <= 10 ms.
3. Event-loop lag (the service's own 50 ms sleep probe, from /metrics) while posing 1920x1080
   frames at 10 Hz (file camera of a rendered 1080p shelf). Target p99 <= 5 ms.

Run: `python benchmarks/bench_api.py` (needs `wrk`: apt-get install -y wrk).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from service_common import (
    THESIS_EPC,
    Child,
    bucket_quantile,
    counter,
    histogram,
    machine,
    open_loop,
    quantile,
    wait_http,
    wrk,
)


def serve_peer() -> None:
    """The bare peer: FastAPI + uvicorn[standard], one route returning a constant pose."""
    import uvicorn
    from fastapi import FastAPI

    from app.net import tcp_listener
    from app.service.schemas import EXAMPLE_POSE

    app = FastAPI()

    @app.get("/pose/{epc}")
    async def pose(epc: str) -> dict:
        return EXAMPLE_POSE

    sock = tcp_listener("127.0.0.1", 0)
    print(f"http://127.0.0.1:{sock.getsockname()[1]}", flush=True)
    uvicorn.Server(uvicorn.Config(app, access_log=False, log_level="warning")).run(sockets=[sock])


def _pose_ok(r) -> bool:  # type: ignore[no-untyped-def]
    return r.status_code == 200 and r.json()["status"] == "ok"


def bench_rest(seconds: int) -> dict[str, object]:
    peer = Child([sys.executable, __file__, "--peer"])
    service = Child.app("demo", "--still", "--port", "0", env={"RFID_POSE_POSE__REPOSE_INTERVAL_S": "0.1"})
    try:
        path = f"/pose/{THESIS_EPC}"
        wait_http(peer.first + path)
        wait_http(service.first + path, ok=_pose_ok)
        wait_http(service.first + "/readyz")
        before = wait_http(service.first + "/metrics").text
        t0 = time.monotonic()
        # A plain hex EPC is answered by the middleware's stored-JSON fast path; a request with a query
        # (or a URN spelling) takes the documented FastAPI route (normalise, validate, look up): both
        # are measured.
        routed = f"/pose/{THESIS_EPC}?fresh=false"
        rounds: dict[str, list] = {"peer": [], "service": [], "service_routed": []}
        for _ in range(2):
            rounds["peer"].append(wrk(peer.first + path, seconds=seconds))
            rounds["service"].append(wrk(service.first + path, seconds=seconds))
            rounds["service_routed"].append(wrk(service.first + routed, seconds=seconds))
        elapsed = time.monotonic() - t0
        after = wait_http(service.first + "/metrics").text
        poses = counter(after, "rfid_pose_poses_total", '{status="ok"}') - counter(
            before, "rfid_pose_poses_total", '{status="ok"}'
        )
        rounds_done = counter(after, "rfid_pose_reader_rounds_total") - counter(
            before, "rfid_pose_reader_rounds_total"
        )
        lag_q, lag_n = bucket_quantile(
            histogram(before, "rfid_pose_event_loop_lag_seconds"),
            histogram(after, "rfid_pose_event_loop_lag_seconds"),
            0.99,
        )

        fixed = {}
        for name, child, p in (
            ("service", service, path),
            ("service_routed", service, routed),
            ("peer", peer, path),
        ):
            host, port = child.first.removeprefix("http://").split(":")
            lat = asyncio.run(open_loop(host, int(port), p, rate=1000, seconds=seconds))
            fixed[name] = {
                "p50_ms": round(quantile(lat, 0.5), 2),
                "p99_ms": round(quantile(lat, 0.99), 2),
                "max_ms": round(max(lat), 2),
                "requests": len(lat),
            }
        svc = statistics.mean(r.rps for r in rounds["service"])
        svc_routed = statistics.mean(r.rps for r in rounds["service_routed"])
        bare = statistics.mean(r.rps for r in rounds["peer"])
        return {
            "wrk_rounds": {
                k: [{"rps": round(r.rps), "p50_ms": r.p50_ms, "p99_ms": r.p99_ms} for r in v]
                for k, v in rounds.items()
            },
            "service_rps": round(svc),
            "service_routed_rps": round(svc_routed),
            "peer_rps": round(bare),
            "ratio": round(svc / bare, 3),
            "ratio_routed": round(svc_routed / bare, 3),
            "poses_per_s_during_wrk": round(poses / elapsed, 2),
            "reader_rounds_per_s_during_wrk": round(rounds_done / elapsed, 2),
            "loop_lag_p99_ms_during_wrk_bucket_bound": lag_q * 1000,
            "loop_lag_samples": lag_n,
            "fixed_1000_rps": fixed,
        }
    finally:
        service.stop()
        peer.stop()


def bench_loop_lag_1080p(seconds: int) -> dict[str, object]:
    import cv2

    from app.pose.dims import Dims
    from app.sim.render import BoxPlacement, CameraModel, render

    tmp = Path(tempfile.mkdtemp(prefix="bench-1080p-"))
    cam = CameraModel.thesis_bench(1920, 1080)
    image = render(
        [BoxPlacement(Dims.sorted(254, 127, 50.8), 1, 30.0, 200.0, 150.0, THESIS_EPC)], cam, seed=1
    ).image
    cv2.imwrite(str(tmp / "shelf.png"), image)
    (tmp / "cal.json").write_text(json.dumps(cam.to_calibration().to_file()))
    store = Child.app("pml-store", "--dir", "pml_store", "--port", "0")
    sim = Child.app("reader-sim", "--protocol", "r2000", "--pty", "--tag", f"{THESIS_EPC}:1", "--no-stdin")
    service = Child.app(
        "serve",
        "--port",
        "0",
        env={
            "RFID_POSE_READER__URL": sim.first,
            "RFID_POSE_PML__URL_TEMPLATE": store.first + "/{epc}.xml",
            "RFID_POSE_CAMERA__SOURCE": f"file:{tmp / 'shelf.png'}",
            "RFID_POSE_CAMERA__CALIBRATION": str(tmp / "cal.json"),
            "RFID_POSE_POSE__REPOSE_INTERVAL_S": "0.1",
        },
    )
    try:
        wait_http(service.first + f"/pose/{THESIS_EPC}", ok=_pose_ok)
        before = wait_http(service.first + "/metrics").text
        t0 = time.monotonic()
        time.sleep(seconds)
        after = wait_http(service.first + "/metrics").text
        elapsed = time.monotonic() - t0
        q99, n = bucket_quantile(
            histogram(before, "rfid_pose_event_loop_lag_seconds"),
            histogram(after, "rfid_pose_event_loop_lag_seconds"),
            0.99,
        )
        q50, _ = bucket_quantile(
            histogram(before, "rfid_pose_event_loop_lag_seconds"),
            histogram(after, "rfid_pose_event_loop_lag_seconds"),
            0.50,
        )
        poses = counter(after, "rfid_pose_poses_total", '{status="ok"}') - counter(
            before, "rfid_pose_poses_total", '{status="ok"}'
        )
        core = histogram(after, "rfid_pose_pose_core_seconds")
        return {
            "poses_per_s": round(poses / elapsed, 2),
            "loop_lag_p50_ms_bucket_bound": q50 * 1000,
            "loop_lag_p99_ms_bucket_bound": q99 * 1000,
            "samples": n,
            "pose_core_runs": int(core.get(float("inf"), 0)),
        }
    finally:
        service.stop()
        sim.stop()
        store.stop()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--peer", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--seconds", type=int, default=10)
    args = parser.parse_args()
    if args.peer:
        serve_peer()
        return
    print(f"machine: {machine()}", flush=True)
    rest = bench_rest(args.seconds)
    print(json.dumps({"rest": rest}, indent=2), flush=True)
    lag = bench_loop_lag_1080p(max(20, args.seconds * 2))
    print(json.dumps({"loop_lag_1080p_10hz": lag}, indent=2), flush=True)


if __name__ == "__main__":
    main()
