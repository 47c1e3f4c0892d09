"""Fleet benchmark (SPEC §14): simulated stations publishing poses through one Mosquitto into
`rfid-pose fleet`, and a station's REST/websocket figures with MQTT on versus off, in the same run.

1. Fleet: `--stations` (200) plain MQTT clients x `--boxes` (5) boxes, each box's pose published at
   `--rate` (10 Hz) retained at `--qos` (1), from a separate process (benchmarks/mqtt_load.py: one real
   MQTT connection per station; PUBACKs counted), spread evenly over the period, through a private
   Mosquitto (Debian's, loopback) into `rfid-pose fleet` in its own process. Printed: pose messages/s
   sent and taken by the fleet view (its /metrics counter) over the window; pose change -> fleet
   websocket latency (a client subscribed to `--probes` EPCs; receive time - the pose's `captured_at`,
   which the publisher sets when it sends) and pose change -> fleet `GET /pose` latency (one EPC polled
   every 2 ms on a keep-alive connection: when the answer shows a new frame, receive time -
   `captured_at`; includes up to 2 ms of polling); p50/p99 of each; CPU used by fleet, broker and
   publishers; then fleet memory per known EPC (RSS growth while `--distinct` (20,000) new EPCs arrive,
   divided by their number). Targets: 10,000 pose messages/s into the fleet view with p99 <= 50 ms.
2. Station: the websocket benchmark's server (bench_ws.py --serve: the real app, a pose stored 30
   times/s) with RFID_POSE_MQTT__URL unset and set (to the same Mosquitto), off then on, `--station-pairs`
   times: `GET /pose/{epc}` latency at a fixed 1,000 req/s (service_common.open_loop) and websocket latency
   of 50 clients (bench_ws.run_clients). Target: on within noise of off.

Run: `python benchmarks/bench_fleet.py [--stations 200 --boxes 5 --rate 10 --seconds 20]`
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from service_common import THESIS_EPC, Child, counter, machine, open_loop, quantile, rss_mb, wait_http

PREFIX = "rfid-pose"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Broker:
    """Debian's mosquitto on a free loopback port, no persistence."""

    def __init__(self, workdir: Path) -> None:
        self.port = free_port()
        conf = workdir / "mosquitto.conf"
        conf.write_text(
            f"listener {self.port} 127.0.0.1\nallow_anonymous true\npersistence false\n"
            "max_queued_messages 100000\nmax_inflight_messages 1000\nlog_dest stderr\nlog_type error\n"
        )
        exe = shutil.which("mosquitto") or "/usr/sbin/mosquitto"
        self.popen = subprocess.Popen([exe, "-c", str(conf)], stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 10
        while True:
            try:
                socket.create_connection(("127.0.0.1", self.port), 0.5).close()
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise RuntimeError("mosquitto did not start") from None
                time.sleep(0.05)

    @property
    def url(self) -> str:
        return f"mqtt://127.0.0.1:{self.port}"

    def stop(self) -> None:
        self.popen.terminate()
        self.popen.wait(10)


def cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def epc_of(station: int, box: int) -> str:
    return f"3034257BF7{station:08X}{box:06X}"


# -- the publisher process -------------------------------------------------------------------------


POSE_TEMPLATE = (
    '{"epc":"%s","status":"ok","detail":null,"P":[%.3f,152.4,25.0],'
    '"R":[[1.0,0.0,0.0],[0.0,1.0,0.0],[0.0,0.0,1.0]],"units":"mm","side":1,"theta_deg":0.0,'
    '"delta_deg":0.0,"phi_deg":0.0,"euler_xyz_deg":[0.0,0.0,0.0],"euler_zyz_deg":[0.0,0.0,0.0],'
    '"quaternion":[1.0,0.0,0.0,0.0],"image_px":[319.5,239.5],'
    '"dims":{"length":254.0,"width":127.0,"height":50.0},"captured_at":"%s","frame":%d,"present":true,'
    '"method":"pinhole","quality":{"pattern_px":120.0,"pattern_area_px":5000.0,'
    '"cell_margins":[0.9,0.9,0.9,0.9,0.9],"size_error":0.01,"threshold":128.0},"antenna":1,'
    '"urn":null,"station":"%s"}'
)


async def publish(args: argparse.Namespace) -> None:
    from mqtt_load import connect

    host, port = args.mqtt.removeprefix("mqtt://").split(":")
    clients = []
    for i in range(0, args.stations, 25):
        clients += await asyncio.gather(
            *(
                connect(host, int(port), f"bench-station-{args.first + s}-{os.getpid()}", args.qos)
                for s in range(i, min(i + 25, args.stations))
            )
        )
    print("ready", flush=True)
    names = [f"bench-{args.first + s:04d}".encode() for s in range(args.stations)]
    topics = [
        [f"{PREFIX}/{names[s].decode()}/pose/{epc_of(args.first + s, b)}" for b in range(args.boxes)]
        for s in range(args.stations)
    ]
    epcs = [[epc_of(args.first + s, b).encode() for b in range(args.boxes)] for s in range(args.stations)]
    template = POSE_TEMPLATE.encode()
    if args.distinct:
        # Memory phase: `distinct` EPCs never seen before, once each, from the first client.
        c = clients[0]
        now = datetime.now(UTC).isoformat().replace("+00:00", "Z").encode()
        for k in range(0, args.distinct, 50):
            batch = []
            for j in range(k, min(k + 50, args.distinct)):
                epc = f"3034257BF8{j:014X}"
                topic = f"{PREFIX}/{names[0].decode()}/pose/{epc}"
                batch.append((topic, template % (epc.encode(), 1.0, now, 1, names[0])))
            c.publish(batch)
            if k % 500 == 0:
                await asyncio.sleep(0.01)
        await asyncio.sleep(2)
        sent = c.sent
    else:
        period = 1.0 / args.rate
        slot = period / args.stations  # station s publishes its boxes at s * slot into each period
        start = time.perf_counter() + 0.1
        end = start + args.seconds
        k = 0  # index of the next (period, station) slot
        while True:
            now = time.perf_counter()
            if now >= end:
                break
            due_until = int((now - start) / slot)
            stamp = datetime.now(UTC).isoformat().replace("+00:00", "Z").encode()
            while k <= due_until:
                s = k % args.stations
                frame = k // args.stations
                x = 200.0 + (frame % 100) * 0.1
                clients[s].publish(
                    [
                        (topics[s][b], template % (epcs[s][b], x, stamp, frame, names[s]))
                        for b in range(args.boxes)
                    ]
                )
                k += 1
            await asyncio.sleep(0.002)
        elapsed = time.perf_counter() - start
        sent = sum(c.sent for c in clients)
    await asyncio.gather(*(c.disconnect() for c in clients), return_exceptions=True)
    acked = sum(c.acked for c in clients)
    report: dict[str, object] = {"sent": sent, "acked": acked if args.qos else None}
    if not args.distinct:
        report |= {"seconds": round(elapsed, 2), "rate": round(sent / elapsed)}
    print(json.dumps(report), flush=True)


# -- measurements ----------------------------------------------------------------------------------


async def ws_latency(url: str, probes: list[str], seconds: float) -> list[float]:
    import websockets

    lat: list[float] = []
    async with websockets.connect(url.replace("http", "ws") + "/ws/poses", max_size=None) as ws:
        await ws.send(json.dumps({"subscribe": probes}))
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                msg = json.loads(await asyncio.wait_for(ws.recv(), 5))
            except TimeoutError:
                continue
            if isinstance(msg, dict) and msg.get("captured_at"):
                lat.append((time.time() - datetime.fromisoformat(msg["captured_at"]).timestamp()) * 1000)
    return lat


async def get_latency(url: str, epc: str, seconds: float) -> tuple[list[float], list[float]]:
    import re

    host, port = url.removeprefix("http://").split(":")
    reader, writer = await asyncio.open_connection(host, int(port))
    request = f"GET /pose/{epc} HTTP/1.1\r\nHost: {host}\r\n\r\n".encode()
    change: list[float] = []
    rtt: list[float] = []
    last_frame = None
    end = time.monotonic() + seconds
    try:
        while time.monotonic() < end:
            t0 = time.perf_counter()
            writer.write(request)
            head = await reader.readuntil(b"\r\n\r\n")
            length = int(re.search(rb"(?i)content-length:\s*(\d+)", head).group(1))  # type: ignore[union-attr]
            body = await reader.readexactly(length)
            rtt.append((time.perf_counter() - t0) * 1000)
            if head.startswith(b"HTTP/1.1 200"):
                pose = json.loads(body)
                if last_frame is not None and pose["frame"] != last_frame:
                    change.append(
                        (time.time() - datetime.fromisoformat(pose["captured_at"]).timestamp()) * 1000
                    )
                last_frame = pose["frame"]
            await asyncio.sleep(0.002)
    finally:
        writer.close()
    return change, rtt


def summary(values: list[float]) -> dict[str, float]:
    if not values:
        return {"n": 0}
    return {
        "n": len(values),
        "p50_ms": round(quantile(values, 0.5), 2),
        "p99_ms": round(quantile(values, 0.99), 2),
        "max_ms": round(max(values), 2),
    }


def bench_fleet(args: argparse.Namespace, broker: Broker) -> dict[str, object]:
    fleet = Child.app("fleet", "--mqtt", broker.url, "--port", "0", "--qos", str(args.fleet_qos))
    pubs: list[Child] = []
    try:
        wait_http(fleet.first + "/readyz")
        rss_empty = rss_mb(fleet.pid)
        per = -(-args.stations // args.publishers)
        for i in range(args.publishers):
            n = min(per, args.stations - i * per)
            pubs.append(
                Child(
                    [
                        sys.executable,
                        __file__,
                        "--publish",
                        "--mqtt",
                        broker.url,
                        "--first",
                        str(i * per),
                        "--stations",
                        str(n),
                        "--boxes",
                        str(args.boxes),
                        "--rate",
                        str(args.rate),
                        "--seconds",
                        str(args.seconds + 4),
                        "--qos",
                        str(args.qos),
                    ]
                )
            )
        time.sleep(3.0)  # warm-up: every EPC known, caches hot
        probes = [epc_of(s, 0) for s in range(0, args.stations, max(1, args.stations // args.probes))][
            : args.probes
        ]
        m0 = wait_http(fleet.first + "/metrics").text
        cpu0 = {
            "fleet": cpu_s(fleet.pid),
            "broker": cpu_s(broker.popen.pid),
            "publishers": sum(cpu_s(p.pid) for p in pubs),
        }
        t0 = time.monotonic()

        async def measure() -> tuple[
            list[float], tuple[list[float], list[float]], tuple[list[float], list[float]]
        ]:
            return await asyncio.gather(
                ws_latency(fleet.first, probes, args.seconds - 1),
                get_latency(fleet.first, probes[0], args.seconds - 1),
                get_latency(fleet.first, probes[-1], args.seconds - 1),
            )

        ws_lat, (g1, rtt1), (g2, rtt2) = asyncio.run(measure())
        dt = time.monotonic() - t0
        m1 = wait_http(fleet.first + "/metrics").text
        cpu1 = {
            "fleet": cpu_s(fleet.pid),
            "broker": cpu_s(broker.popen.pid),
            "publishers": sum(cpu_s(p.pid) for p in pubs),
        }
        received = counter(m1, "rfid_pose_fleet_messages_received_total") - counter(
            m0, "rfid_pose_fleet_messages_received_total"
        )
        sent = [json.loads(p.popen.stdout.readline()) for p in pubs]  # type: ignore[union-attr]
        for p in pubs:
            p.stop()
        known = counter(m1, "rfid_pose_poses_stored")
        rss_known = rss_mb(fleet.pid)
        # Memory per known EPC: many new EPCs, once each.
        before = rss_mb(fleet.pid)
        dist = Child(
            [
                sys.executable,
                __file__,
                "--publish",
                "--mqtt",
                broker.url,
                "--first",
                "0",
                "--stations",
                "1",
                "--boxes",
                "1",
                "--distinct",
                str(args.distinct),
                "--qos",
                str(args.qos),
            ]
        )
        json.loads(dist.popen.stdout.readline())  # type: ignore[union-attr]
        target = known + args.distinct
        deadline = time.monotonic() + 120
        stored = 0.0
        while time.monotonic() < deadline:
            stored = counter(wait_http(fleet.first + "/metrics").text, "rfid_pose_poses_stored")
            if stored >= target:
                break
            time.sleep(0.5)
        dist.stop()
        after = rss_mb(fleet.pid)
        return {
            "stations": args.stations,
            "boxes": args.boxes,
            "rate_hz": args.rate,
            "qos": args.qos,
            "fleet_qos": args.fleet_qos,
            "publishers": sent,
            "window_s": round(dt, 2),
            "fleet_received_per_s": round(received / dt),
            "ws_change_latency": summary(ws_lat),
            "get_change_latency": summary(g1 + g2),
            "get_request_rtt": summary(rtt1 + rtt2),
            "cpu_cores": {k: round((cpu1[k] - cpu0[k]) / dt, 2) for k in cpu0},
            "fleet_cpu_us_per_msg": round((cpu1["fleet"] - cpu0["fleet"]) / max(1.0, received) * 1e6, 1),
            "load_average": os.getloadavg()[0],
            "fleet_rss_mb": {"empty": round(rss_empty, 1), f"{int(known)}_epcs": round(rss_known, 1)},
            "memory_per_epc_kb": round((after - before) * 1024 / max(1.0, stored - known), 2),
            "distinct_epcs_added": int(stored - known),
        }
    finally:
        for p in pubs:
            p.stop()
        fleet.stop()


def bench_station(args: argparse.Namespace, broker: Broker) -> dict[str, object]:
    from bench_ws import run_clients

    out: dict[str, list[dict[str, object]]] = {"off": [], "on": []}
    for mode in ("off", "on") * args.station_pairs:
        env = (
            {"RFID_POSE_MQTT__URL": broker.url, "RFID_POSE_STATION": "bench-station"} if mode == "on" else {}
        )
        server = Child(
            [sys.executable, str(Path(__file__).with_name("bench_ws.py")), "--serve", "--rate", "30"], env=env
        )
        try:
            wait_http(server.first + f"/pose/{THESIS_EPC}")
            host, port = server.first.removeprefix("http://").split(":")
            rest = asyncio.run(
                open_loop(host, int(port), f"/pose/{THESIS_EPC}", rate=1000, seconds=args.station_seconds)
            )
            ws = asyncio.run(
                run_clients(server.first.replace("http", "ws") + "/ws/poses", 50, args.station_seconds)
            )
            published = counter(
                wait_http(server.first + "/metrics").text, "rfid_pose_mqtt_messages_published_total"
            )
            out[mode].append(
                {
                    "rest_1000rps_p50_ms": round(quantile(rest, 0.5), 2),
                    "rest_1000rps_p99_ms": round(quantile(rest, 0.99), 2),
                    "ws_p50_ms": ws["p50_ms"],
                    "ws_p99_ms": ws["p99_ms"],
                    "mqtt_published": int(published),
                }
            )
            print(json.dumps({f"station_mqtt_{mode}": out[mode][-1]}), flush=True)
        finally:
            server.stop()
    mean = lambda mode, key: sum(float(r[key]) for r in out[mode]) / len(out[mode])  # noqa: E731
    ratios = {
        k: round(mean("on", k) / mean("off", k), 2)
        for k in ("rest_1000rps_p50_ms", "rest_1000rps_p99_ms", "ws_p50_ms", "ws_p99_ms")
    }
    return {"runs": out, "on_over_off": ratios}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--publish", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--mqtt", help=argparse.SUPPRESS)
    parser.add_argument("--first", type=int, default=0, help=argparse.SUPPRESS)
    parser.add_argument("--distinct", type=int, default=0, help=argparse.SUPPRESS)
    parser.add_argument("--stations", type=int, default=200)
    parser.add_argument("--boxes", type=int, default=5)
    parser.add_argument("--rate", type=float, default=10.0)
    parser.add_argument("--qos", type=int, default=1)
    parser.add_argument(
        "--fleet-qos", dest="fleet_qos", type=int, default=0, help="QoS of the fleet's subscriptions"
    )
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--publishers", type=int, default=1, help="publisher processes")
    parser.add_argument("--probes", type=int, default=20, help="EPCs the websocket client subscribes to")
    parser.add_argument("--memory-epcs", dest="memory_epcs", type=int, default=20_000)
    parser.add_argument("--station-seconds", type=float, default=8.0)
    parser.add_argument("--skip-station", action="store_true")
    parser.add_argument(
        "--station-pairs",
        dest="station_pairs",
        type=int,
        default=2,
        help="station runs off then on, this many times",
    )
    args = parser.parse_args()
    if args.publish:
        try:
            import uvloop  # the service's own loop (uvicorn[standard]); a cheaper load generator
        except ImportError:
            asyncio.run(publish(args))
        else:
            uvloop.run(publish(args))
        return
    args.distinct = args.memory_epcs
    print(f"machine: {machine()}", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        broker = Broker(Path(tmp))
        try:
            fleet = bench_fleet(args, broker)
            print(json.dumps({"fleet": fleet}), flush=True)
            if not args.skip_station:
                print(json.dumps({"station": bench_station(args, broker)}), flush=True)
        finally:
            broker.stop()


if __name__ == "__main__":
    main()
