"""POST /detect runs in its own bounded pool: live posing goes on while an upload is stuck in the
pose core, a stuck upload hits its deadline (504), a client that disconnects is abandoned (a queued
upload is never started), the pixel cap is a setting, and the JPEG header walk is bounded.

The pose core is the real one; where a test needs an upload that does not finish, the analyse
function given to the app blocks on an event for images of the upload's (unusual) size only, so the
live pipeline's 640x480 frames take the real path."""

from __future__ import annotations

import asyncio
import socket
import struct
import threading
import time

import cv2
import numpy as np
import pytest
from service_doubles import (
    THESIS_EPC,
    ServerThread,
    build_test_app,
    catalogue,
    running,
    service_settings,
    wait_for,
)

from app.pose.estimate import analyse_frame
from app.service.routes.detect import MAX_JPEG_SEGMENTS, _jpeg_size, check_image_bytes
from app.service.uploads import UploadPool

pytestmark = pytest.mark.timeout(90)

UPLOAD_SHAPE = (480, 640)  # rows, cols: the service's calibration size, so it fits


def _png(image: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".png", image)
    assert ok
    return data.tobytes()


UPLOAD = _png(np.full((*UPLOAD_SHAPE, 3), 7, np.uint8))  # a flat grey image: only uploads look like it
FORM = {"length": "254", "width": "127", "height": "50.8"}


class BlockingAnalyse:
    """The real pose core, except that images of the upload's kind wait for `release`."""

    def __init__(self) -> None:
        self.release = threading.Event()
        self.upload_calls = 0
        self.entered = threading.Event()

    def __call__(self, image, calibration, dims, method):
        if image.shape[:2] == UPLOAD_SHAPE and int(image[0, 0, 0]) == 7:
            self.upload_calls += 1
            self.entered.set()
            self.release.wait(60)
        return analyse_frame(image, calibration, dims, method=method)


async def test_live_posing_goes_on_while_an_upload_is_stuck_and_the_upload_gets_504():
    analyse = BlockingAnalyse()
    settings = service_settings(http={"detect_timeout_s": 1.5})
    app, poller, world = build_test_app(settings, analyse=analyse)
    world.put(catalogue()[THESIS_EPC])
    try:
        async with running(app) as client:
            upload = asyncio.create_task(
                client.post("/detect", files={"image": ("u.png", UPLOAD)}, data=FORM)
            )
            await asyncio.to_thread(analyse.entered.wait, 30)
            poller.push([THESIS_EPC])

            async def posed():
                r = await client.get(f"/pose/{THESIS_EPC}")
                return r.status_code == 200 and r.json()["status"] == "ok"

            await wait_for(posed)  # the live pipeline posed while the upload holds its pool
            assert not upload.done()
            r = await upload
            assert r.status_code == 504 and r.headers["content-type"] == "application/problem+json"
            assert r.json()["type"] == "urn:rfid-pose:problem:detect-timeout"
            pool = app.state.service.uploads
            assert pool.taken == 1  # the call still runs in its thread and keeps its slot
            analyse.release.set()
            await wait_for(lambda: pool.taken == 0)
            assert pool.counts["timed_out"] == 1
    finally:
        analyse.release.set()


def _raw_upload(port: int, body: bytes, boundary: str = "b0undary") -> socket.socket:
    """Send a complete multipart POST /detect and return the socket without reading the answer."""
    parts = []
    for name, value in FORM.items():
        parts.append(
            f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"\r\n\r\n{value}\r\n'.encode()
        )
    parts.append(
        f'--{boundary}\r\nContent-Disposition: form-data; name="image"; filename="u.png"\r\n'
        "Content-Type: image/png\r\n\r\n".encode()
        + body
        + b"\r\n"
    )
    parts.append(f"--{boundary}--\r\n".encode())
    payload = b"".join(parts)
    head = (
        f"POST /detect HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n"
        f"Content-Type: multipart/form-data; boundary={boundary}\r\nContent-Length: {len(payload)}\r\n\r\n"
    ).encode()
    sock = socket.create_connection(("127.0.0.1", port))
    sock.sendall(head + payload)
    return sock


def test_uploads_whose_client_is_gone_are_abandoned_and_queued_ones_never_start():
    analyse = BlockingAnalyse()
    app, _, _ = build_test_app(service_settings(http={"detect_timeout_s": 60}), analyse=analyse)
    try:
        with ServerThread(app) as server:
            pool = server.call(lambda: app.state.service.uploads)
            running_sock = _raw_upload(server.port, UPLOAD)
            assert analyse.entered.wait(30)
            queued_sock = _raw_upload(server.port, UPLOAD)
            deadline = time.monotonic() + 30
            while pool.waiting != 1:
                assert time.monotonic() < deadline
                time.sleep(0.02)
            queued_sock.close()  # gone while waiting for a slot: never started
            running_sock.close()  # gone while its call runs: the result is dropped
            while pool.counts["abandoned"] != 2:
                assert time.monotonic() < deadline
                time.sleep(0.02)
            assert analyse.upload_calls == 1 and pool.waiting == 0
            analyse.release.set()
            while pool.taken != 0:
                assert time.monotonic() < deadline
                time.sleep(0.02)
            assert analyse.upload_calls == 1
    finally:
        analyse.release.set()


async def test_the_pixel_cap_is_a_setting_and_refused_before_decoding():
    settings = service_settings(http={"max_upload_pixels": 640 * 480 - 1})
    app, _, _ = build_test_app(settings)
    async with running(app) as client:
        r = await client.post("/detect", files={"image": ("u.png", UPLOAD)}, data=FORM)
        assert r.status_code == 413 and "640x480 pixels; the limit is 307199" in r.json()["detail"]
        assert "RFID_POSE_HTTP__MAX_UPLOAD_PIXELS" in r.json()["detail"]


def test_the_jpeg_header_walk_is_bounded_by_segments_not_bytes():
    # Millions of empty APP segments before any frame header: refused after MAX_JPEG_SEGMENTS.
    crafted = b"\xff\xd8" + b"\xff\xe0\x00\x02" * 5_000_000
    started = time.perf_counter()
    assert _jpeg_size(crafted) is None
    took = time.perf_counter() - started
    with pytest.raises(Exception, match="truncated or corrupt"):
        check_image_bytes(crafted)
    assert took < 1.0  # a safety net: the walk is MAX_JPEG_SEGMENTS steps, microseconds
    # A real JPEG (a few segments) still gives its size.
    _, jpg = cv2.imencode(".jpg", np.zeros((48, 64, 3), np.uint8))
    assert _jpeg_size(jpg.tobytes()) == (64, 48)
    many = (
        b"\xff\xd8"
        + b"\xff\xe0\x00\x02" * (MAX_JPEG_SEGMENTS - 2)
        + b"\xff\xc0\x00\x11\x08"
        + struct.pack(">HH", 48, 64)
    )
    assert _jpeg_size(many) == (64, 48)


async def test_a_closed_pool_refuses_and_wakes_its_waiters():
    pool = UploadPool(workers=1, deadline_s=30)
    gate = threading.Event()
    async with pool.job() as first:
        running_call = asyncio.create_task(first.run(gate.wait, 30))
        await asyncio.sleep(0.05)

        async def second():
            async with pool.job() as job:
                await job.run(lambda: None)

        waiter = asyncio.create_task(second())
        await wait_for(lambda: pool.waiting == 1)
        await pool.close()
        with pytest.raises(Exception, match="stopping"):
            await waiter
        with pytest.raises(Exception, match="stopping"):
            await running_call
    gate.set()
    with pytest.raises(Exception, match="stopping"):
        async with pool.job():
            pass


async def test_busy_is_refused_before_the_image_is_read():
    # The guard comes first: with the pool full, even a broken image is 503, not 415.
    app, _, _ = build_test_app()
    async with running(app) as client:
        pool = app.state.service.uploads
        pool.waiting = pool.workers + pool.max_waiting
        r = await client.post("/detect", files={"image": ("x.txt", b"not an image")}, data=FORM)
        assert r.status_code == 503 and r.json()["type"].endswith("busy")
        pool.waiting = 0
        r = await client.post("/detect", files={"image": ("x.txt", b"not an image")}, data=FORM)
        assert r.status_code == 415


def test_an_idle_pool_thread_keeps_nothing_of_its_last_job():
    import gc
    import weakref

    from app.service.threads import DaemonExecutor

    class Big:
        pass

    refs: list[weakref.ref[Big]] = []

    def make() -> Big:
        big = Big()
        refs.append(weakref.ref(big))
        return big

    pool = DaemonExecutor(1, "test")
    try:
        fut = pool.submit(make)
        fut.result(10)
        del fut
        deadline = time.monotonic() + 10
        while refs[0]() is not None:  # the thread drops its locals as soon as the call returned
            assert time.monotonic() < deadline, "the idle thread still holds the last result"
            gc.collect()
            time.sleep(0.01)
    finally:
        pool.shutdown()
