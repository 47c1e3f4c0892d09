"""The drivers' own background work under the service's supervisor (drivers.supervision): the
reader poller's loop and the OpenCV camera's capture thread. Each is made to fail by a bug injected
into a real part (the real R2000 driver against the simulator over TCP on 127.0.0.1; a real
cv2.VideoCapture on a real video file), and must be logged once with its traceback, counted,
reported by /readyz and /metrics (the poller, through the real app) or by the supervisor and the
camera's status (the camera), and restarted with back-off."""

from __future__ import annotations

import asyncio
import logging

import cv2
import numpy as np
import pytest
from service_doubles import build_test_app, running, wait_for

from app.service.supervisor import Supervisor
from drivers.cameras.opencv_camera import OpenCVCamera
from drivers.readers.poller import ReaderPoller
from drivers.readers.registry import create_reader
from drivers.readers.simserver import ReaderSimulator

pytestmark = pytest.mark.timeout(60)

EPC = "3034257BF7194E4000003039"


async def test_a_poller_loop_that_dies_is_reported_by_readyz_and_restarted(caplog):
    sim = ReaderSimulator("r2000", seed=7)
    sim.field.put(EPC, 1, -50)
    url = await sim.start_tcp()
    reader = create_reader("r2000", url, reply_timeout_s=2.0)
    bugs = {"inventory": 1, "close": 0}
    real_inventory, real_close = reader.inventory, reader.close

    async def inventory():
        if bugs["inventory"]:
            bugs["inventory"] -= 1
            bugs["close"] = 1  # the close that follows fails
            raise RuntimeError("driver bug in a round")  # the poller survives this one itself...
        return await real_inventory()

    async def close():
        if bugs["close"]:
            bugs["close"] -= 1
            raise RuntimeError("close failed too")  # ...but not its close: that ends the loop
        await real_close()

    reader.inventory, reader.close = inventory, close  # type: ignore[method-assign]
    poller = ReaderPoller(reader, poll_interval_s=0.02, backoff_initial_s=0.01)
    app, _, _ = build_test_app(poller=poller)
    name = f"reader poller {url}"
    try:
        with caplog.at_level(logging.INFO):
            async with running(app) as client:
                orch = app.state.service.orchestrator
                orch.supervisor.stable_after_s = 0.5

                async def unready():
                    r = await client.get("/readyz")
                    tasks = r.json()["components"]["tasks"]
                    return tasks if r.status_code == 503 and not tasks["ok"] else None

                tasks = await wait_for(unready)
                assert f"{name} failed 1x, last: RuntimeError: close failed too" in tasks["detail"]
                metrics = (await client.get("/metrics")).text
                assert f'rfid_pose_task_failures_total{{loop="{name}"}} 1.0' in metrics
                # Restarted: rounds come again, the field is read, the loop is healthy again.
                rounds = orch.rounds
                await wait_for(lambda: orch.rounds > rounds + 5)
                await wait_for(lambda: EPC in orch.present)
                await wait_for(lambda: orch.supervisor.healthy)
                r = await client.get("/readyz")
                assert r.json()["components"]["tasks"]["ok"] is True
                assert r.json()["components"]["tasks"]["info"][name]["restarts"] == 1
    finally:
        await sim.stop()
    tracebacks = [
        r for r in caplog.records if r.exc_info is not None and "close failed too" in str(r.exc_info[1])
    ]
    assert len(tracebacks) == 1 and name in tracebacks[0].getMessage()
    assert not poller.running


class _BuggyBackend:
    """A real cv2.VideoCapture whose `get` raises for the first `bugs` opens (a backend bug)."""

    bugs = 2
    opened = 0

    def __init__(self, target) -> None:
        self.cap = cv2.VideoCapture(target)
        _BuggyBackend.opened += 1

    def get(self, prop):
        if _BuggyBackend.bugs:
            _BuggyBackend.bugs -= 1
            raise cv2.error("backend bug in get")
        return self.cap.get(prop)

    def __getattr__(self, name):
        return getattr(self.cap, name)


async def test_a_camera_thread_that_dies_is_counted_reported_and_started_again(tmp_path, caplog):
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 50.0, (160, 120))
    for i in range(10):
        writer.write(np.full((120, 160, 3), 20 * i, np.uint8))
    writer.release()
    _BuggyBackend.bugs, _BuggyBackend.opened = 2, 0
    sup = Supervisor(initial_backoff_s=0.05, max_backoff_s=0.2, stable_after_s=0.3)
    cam = OpenCVCamera(str(path), reconnect_delay_s=0.01, capture_factory=_BuggyBackend)
    name = f"camera capture opencv:{path}"
    with caplog.at_level(logging.INFO):
        await cam.start(spawn=sup.spawn)
        try:
            await wait_for(lambda: sup.loops[name].failures == 2)
            assert not sup.healthy and "backend bug in get" in sup.describe()
            assert cam.status().errors["thread_died"] == 2
            frame = await cam.capture(timeout_s=10)  # the third thread captures
            assert frame.image.shape == (120, 160, 3)
            assert sup.loops[name].restarts == 2 and _BuggyBackend.opened >= 3
            await wait_for(lambda: sup.healthy)
        finally:
            await cam.close()
            await sup.stop()
    assert sup.loops[name].state in ("stopped", "finished")
    assert not cam.status().connected
    tracebacks = [r for r in caplog.records if r.exc_info is not None and name in r.getMessage()]
    assert len(tracebacks) == 1  # the same error again is one line, not another traceback
    with pytest.raises(Exception, match="not started"):
        await cam.capture(timeout_s=0.1)


async def test_an_unsupervised_camera_thread_that_dies_is_logged_with_its_traceback(tmp_path, caplog):
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 50.0, (160, 120))
    writer.write(np.zeros((120, 160, 3), np.uint8))
    writer.release()
    _BuggyBackend.bugs = 1
    cam = OpenCVCamera(str(path), capture_factory=_BuggyBackend)
    with caplog.at_level(logging.ERROR):
        await cam.start()
        try:
            await wait_for(lambda: cam.status().errors.get("thread_died") == 1)
            await asyncio.sleep(0)
        finally:
            await cam.close()
    assert any(r.exc_info is not None and "capture thread died" in r.getMessage() for r in caplog.records)


async def test_an_unsupervised_poller_loop_that_dies_is_logged_with_its_traceback(caplog):
    sim = ReaderSimulator("r2000", seed=7)
    url = await sim.start_tcp()
    reader = create_reader("r2000", url, reply_timeout_s=2.0)

    async def inventory():
        raise RuntimeError("driver bug in a round")

    async def close():
        raise RuntimeError("close failed too")

    reader.inventory, reader.close = inventory, close  # type: ignore[method-assign]
    poller = ReaderPoller(reader, poll_interval_s=0.02)
    try:
        with caplog.at_level(logging.ERROR):
            poller.start()
            await wait_for(lambda: not poller.running)
            await asyncio.sleep(0)  # the done callback runs
    finally:
        await sim.stop()
    ended = [r for r in caplog.records if "poll loop ended by an error" in r.getMessage()]
    assert len(ended) == 1 and "close failed too" in str(ended[0].exc_info[1])
