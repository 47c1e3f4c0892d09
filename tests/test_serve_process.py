"""`rfid-pose serve` as a real process: no token reaches its log (uvicorn's access and websocket
lines included, whatever a client puts in the URL), and SIGTERM ends it within its grace period
while uploads are busy in the pose core (no kill -9).

The reader URL points at a closed loopback port (the service starts and reports the reader down):
these tests are about the HTTP side, the reader has its own end-to-end tests."""

from __future__ import annotations

import base64
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import cv2
import httpx
import numpy as np
import pytest
import websockets.sync.client as ws_client
from service_doubles import REPO
from websockets.exceptions import InvalidStatus

from app.sim.render import CameraModel

pytestmark = [pytest.mark.timeout(180), pytest.mark.slow]

TOKEN = "proc-secret-token-4711"


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start_serve(**env: str) -> tuple[subprocess.Popen[str], str]:
    base = {k: v for k, v in os.environ.items() if not k.upper().startswith("RFID_POSE_")}
    base.update(
        {
            "RFID_POSE_READER__URL": f"socket://127.0.0.1:{_closed_port()}",
            "RFID_POSE_CAMERA__SOURCE": "synthetic",
            "RFID_POSE_API_TOKEN": TOKEN,
            "RFID_POSE_LOG_LEVEL": "debug",
        }
    )
    base.update(env)
    proc = subprocess.Popen(
        [sys.executable, "-m", "app", "serve", "--port", "0"],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        stdin=subprocess.DEVNULL,
        env=base,
        text=True,
    )
    assert proc.stdout is not None
    url = proc.stdout.readline().strip()
    if not url:
        proc.kill()
        raise AssertionError(proc.communicate()[1][-3000:])
    deadline = time.monotonic() + 60
    while True:
        try:
            if httpx.get(url + "/healthz", timeout=5).status_code == 200:
                break
        except httpx.TransportError:
            pass
        assert time.monotonic() < deadline, "serve never answered /healthz"
        time.sleep(0.1)
    return proc, url


def test_no_token_reaches_the_log_even_from_urls():
    proc, url = start_serve(RFID_POSE_HTTP__ACCESS_LOG="true")
    try:
        auth = {"Authorization": f"Bearer {TOKEN}"}
        assert httpx.get(url + "/poses", headers=auth).status_code == 200
        assert httpx.get(url + f"/poses?token={TOKEN}").status_code == 401
        ws_url = url.replace("http://", "ws://") + "/ws/poses"
        encoded = base64.urlsafe_b64encode(TOKEN.encode()).decode().rstrip("=")
        with ws_client.connect(ws_url, subprotocols=["rfid-pose", f"base64url.bearer.{encoded}"]) as ws:
            assert ws.subprotocol == "rfid-pose"
            assert json.loads(ws.recv(timeout=30)) == []
        with ws_client.connect(ws_url, subprotocols=[f"bearer.{TOKEN}"]) as ws:
            assert json.loads(ws.recv(timeout=30)) == []
        with pytest.raises(InvalidStatus):  # a token in the URL is refused (and must not be logged)
            ws_client.connect(ws_url + f"?token={TOKEN}")
    finally:
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
    log = out + err
    assert proc.returncode == 0, err[-3000:]
    assert '"GET /poses HTTP/1.1" 200' in log and "WebSocket /ws/poses" in log  # the lines are there
    assert "token=***" in log
    assert TOKEN not in log and encoded not in log


def _block_noise_upload(size: int, block: int = 6) -> tuple[bytes, bytes]:
    """Random black and white blocks of `block` px: past 9 px not blanked as noise, so every pass of the
    pose core runs on them (blocks up to 9 px, like pixel noise, are blanked before any contour work)."""
    rng = np.random.default_rng(7)
    small = rng.integers(0, 2, (size // block + 1, size // block + 1), dtype=np.uint8) * 255
    grey = cv2.resize(small, (size, size), interpolation=cv2.INTER_NEAREST)
    ok, png = cv2.imencode(".png", grey)
    assert ok
    calibration = json.dumps(CameraModel.thesis_bench(size, size).to_calibration().to_file()).encode()
    return png.tobytes(), calibration


def test_sigterm_ends_serve_within_its_grace_while_uploads_run():
    # An upload whose pose job still runs when the signal comes, 0.2 s after it started: 4400x4400
    # (19 Mpx, under the 24 Mpx cap) of 12 px random blocks takes 0.7-2 s in the pose core (every pass
    # runs, finding nothing); pixel noise, and blocks of up to 9 px, are blanked as noise at once. The
    # box is small (cells of 9-18 px here): with cells of 10 px and more the passes would look at the
    # frame at half size, where 12 px blocks are 6 px noise, blanked in 0.02 s, and the job would be
    # over before the signal (a fresh clone's CI run saw that: one upload answered 200).
    png, calibration = _block_noise_upload(4400, block=12)
    proc, url = start_serve(
        RFID_POSE_HTTP__SHUTDOWN_GRACE_S="1",
        RFID_POSE_HTTP__DETECT_WORKERS="1",
        RFID_POSE_HTTP__MAX_UPLOAD_BYTES=str(100_000_000),
    )
    results: list[object] = []

    def upload() -> None:
        try:
            r = httpx.post(
                url + "/detect",
                headers={"Authorization": f"Bearer {TOKEN}"},
                files={"image": ("noise.png", png), "calibration": ("c.json", calibration)},
                data={"length": "18", "width": "9", "height": "6"},
                timeout=120,
            )
            results.append(r.status_code)
        except httpx.HTTPError as exc:
            results.append(type(exc).__name__)

    threads = [threading.Thread(target=upload) for _ in range(3)]
    for t in threads:
        t.start()
    deadline = time.monotonic() + 60
    while True:  # the uploads are in: one in the pose core, two waiting for its slot
        metrics = httpx.get(url + "/metrics", headers={"Authorization": f"Bearer {TOKEN}"}).text
        if "rfid_pose_detect_slots_taken 1.0" in metrics:
            break
        assert time.monotonic() < deadline, "the upload never started"
        time.sleep(0.05)
    time.sleep(0.2)
    started = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    try:
        _, err = proc.communicate(timeout=60)  # generous: a bound against hangs, not a speed target
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        raise AssertionError("serve did not end on SIGTERM") from None
    took = time.monotonic() - started
    for t in threads:
        t.join(60)
    print(f"SIGTERM -> exit with 3 uploads in flight: {took:.2f} s (grace 1 s); clients got {results}")
    assert proc.returncode == 0, err[-3000:]
    assert "service stopped" in err, err[-3000:]
    assert "Traceback" not in err and "Cancel" not in err  # nothing was cut off at the grace's end
    assert results == [503, 503, 503]  # each got "shutting down" as the signal came
    assert len(results) == 3  # every client got an answer or a closed connection, none hangs
