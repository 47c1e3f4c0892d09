"""End to end with real processes: `rfid-pose reader-sim` on a pseudo-terminal, `rfid-pose pml-store`
over HTTP, `rfid-pose serve` with the synthetic camera rendering a scene file; the test puts the tag
into the simulated field through the simulator's control channel (its stdin), then checks that
`GET /pose/<epc>` gives P within 1 mm and R within 0.5° of the simulated truth, and that the
websocket delivers the same pose."""

from __future__ import annotations

import asyncio
import json
import math
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np
import pytest
import websockets
from service_doubles import PML_STORE, REPO, THESIS_EPC

from app.pose.dims import Dims
from app.sim.render import box_pose
from app.sim.world import WorldBox, save_scene

pytestmark = [pytest.mark.timeout(180), pytest.mark.slow]


class Proc:
    def __init__(self, *args: str, env: dict[str, str] | None = None, stdin: bool = False) -> None:
        self.popen = subprocess.Popen(
            [sys.executable, "-m", "app", *args],
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            stdin=subprocess.PIPE if stdin else subprocess.DEVNULL,
            env={**os.environ, **(env or {})},
            text=True,
        )

    def first_line(self) -> str:
        assert self.popen.stdout is not None
        line = self.popen.stdout.readline().strip()
        if not line:
            raise AssertionError(f"{self.popen.args} printed nothing: {self.popen.stderr.read()[-3000:]}")
        return line

    def send(self, line: str) -> str:
        assert self.popen.stdin is not None and self.popen.stdout is not None
        self.popen.stdin.write(line + "\n")
        self.popen.stdin.flush()
        return self.popen.stdout.readline().strip()

    def stop(self, sig: int = signal.SIGINT) -> tuple[int, str]:
        if self.popen.poll() is None:
            self.popen.send_signal(sig)
        try:
            _, err = self.popen.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            self.popen.kill()
            _, err = self.popen.communicate()
        return self.popen.returncode, err


def _rotation_error_deg(r1: np.ndarray, r2: np.ndarray) -> float:
    c = (np.trace(r1.T @ r2) - 1) / 2
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


@pytest.mark.parametrize("protocol", ["r2000", "bri", "llrp"])
async def test_pose_over_rest_and_websocket_matches_the_simulated_truth(tmp_path: Path, protocol: str):
    box = WorldBox(THESIS_EPC, Dims.sorted(254.0, 127.0, 50.8), side_up=2, phi_deg=37.5, x=205.0, y=148.0)
    scene = tmp_path / "scene.json"
    save_scene(scene, [box])
    p_true, r_true = box_pose(box.placement())

    procs: list[Proc] = []
    try:
        store = Proc("pml-store", "--dir", str(PML_STORE), "--port", "0")
        procs.append(store)
        store_url = store.first_line()
        where = ["--tcp", "0"] if protocol == "llrp" else ["--pty"]  # LLRP readers are on the network
        sim = Proc("reader-sim", "--protocol", protocol, *where, "--seed", "1", stdin=True)
        procs.append(sim)
        pty = sim.first_line()
        service = Proc(
            "serve",
            "--port",
            "0",
            env={
                "RFID_POSE_READER__PROTOCOL": protocol,
                "RFID_POSE_READER__URL": pty,
                "RFID_POSE_READER__POLL_INTERVAL_S": "0.05",
                "RFID_POSE_PML__URL_TEMPLATE": store_url + "/{epc}.xml",
                "RFID_POSE_CAMERA__SOURCE": f"synthetic:{scene}",
                "RFID_POSE_API_TOKEN": "e2e-token-123456",
                "RFID_POSE_POSE__REPOSE_INTERVAL_S": "0",  # one pose per arrival: REST and ws agree
                "RFID_POSE_READER__KEEPALIVE_S": "0.5",
            },
        )
        procs.append(service)
        url = service.first_line()
        headers = {"Authorization": "Bearer e2e-token-123456"}

        async with httpx.AsyncClient(base_url=url, headers=headers, timeout=30) as client:
            for _ in range(600):
                try:
                    if (await client.get("/readyz")).status_code == 200:
                        break
                except httpx.TransportError:
                    pass
                await asyncio.sleep(0.1)
            else:
                raise AssertionError("the service never became ready")
            assert (await client.get(f"/pose/{THESIS_EPC}")).status_code == 404

            ws_url = url.replace("http", "ws") + "/ws/poses"
            async with websockets.connect(ws_url, additional_headers=headers) as ws:
                assert json.loads(await ws.recv()) == []  # snapshot: nothing yet
                assert sim.send(f"put {THESIS_EPC} 1").startswith("ok")  # the box's tag enters the field
                while True:
                    msg = json.loads(await asyncio.wait_for(ws.recv(), 60))
                    if isinstance(msg, dict) and msg.get("epc") == THESIS_EPC and msg["status"] == "ok":
                        ws_pose = msg
                        break
                rest = (await client.get(f"/pose/{THESIS_EPC}")).json()
                assert rest["status"] == "ok" and rest["present"] is True
                assert np.linalg.norm(np.array(rest["P"]) - p_true) < 1.0
                assert _rotation_error_deg(np.array(rest["R"]), r_true) < 0.5
                assert rest["side"] == 2 and rest["units"] == "mm"
                assert (
                    ws_pose["P"] == rest["P"]
                    and ws_pose["R"] == rest["R"]
                    and ws_pose["frame"] == rest["frame"]
                )

                assert sim.send(f"remove {THESIS_EPC}").startswith("ok")  # it leaves
                while True:
                    msg = json.loads(await asyncio.wait_for(ws.recv(), 60))
                    if isinstance(msg, dict) and msg.get("epc") == THESIS_EPC and msg["present"] is False:
                        break
                gone = (await client.get(f"/pose/{THESIS_EPC}")).json()
                assert gone["present"] is False and gone["P"] == rest["P"]  # the last pose is kept

            if protocol == "llrp":
                # A dead link (the reader freezes, TCP stays open) shows in /readyz and /metrics.
                assert sim.send("fault half_open") == "ok"
                for _ in range(300):
                    info = (await client.get("/readyz")).json()["components"]["reader"]["info"]
                    if info["reconnects"] >= 1:
                        break
                    await asyncio.sleep(0.1)
                assert info["protocol"] == "llrp" and info["reconnects"] >= 1, info
                assert info["errors"].get("timeout", 0) >= 1, info
                metrics = (await client.get("/metrics")).text
                assert re.search(r'^rfid_pose_reader_errors_total\{kind="timeout"\} [1-9]', metrics, re.M)
                assert re.search(r"^rfid_pose_reader_reconnects_total [1-9]", metrics, re.M)
    finally:
        results = [(p.popen.args[3], *p.stop()) for p in reversed(procs)]
    for name, code, err in results:
        assert code == 0, f"{name} exited {code}: {err[-2000:]}"


async def test_the_demo_runs_on_the_simulated_llrp_reader() -> None:
    demo = Proc("demo", "--protocol", "llrp", "--port", "0", "--still", "--seed", "3")
    try:
        url = demo.first_line()
        async with httpx.AsyncClient(base_url=url, timeout=30) as client:
            for _ in range(600):
                try:
                    poses = (await client.get("/poses")).json()
                    if any(p["status"] == "ok" for p in poses):
                        break
                except httpx.TransportError:
                    pass
                await asyncio.sleep(0.1)
            else:
                raise AssertionError("the LLRP demo posed nothing")
            ready = (await client.get("/readyz")).json()
            reader = ready["components"]["reader"]["info"]
            assert reader["protocol"] == "llrp" and reader["url"].startswith("tcp://127.0.0.1:")
            assert reader["errors"] == {} and reader["reconnects"] == 0
    finally:
        code, err = demo.stop()
    assert code == 0, err[-2000:]
    assert "LLRP reader 127.0.0.1:" in err and "connected (4 antennas" in err
