"""Supervised background loops: a loop that raises is logged once with its traceback, counted,
reported by /readyz, restarted with back-off; teardown closes every part whatever failed.

The service test injects a presence tracker that raises (the real tracker, wrapped) into the real
app with the real PML client and synthetic camera; the reader is the test's FakePoller."""

from __future__ import annotations

import asyncio
import logging

import pytest
from service_doubles import THESIS_EPC, build_test_app, running, store_pml_client, wait_for

from app.presence import PresenceTracker
from app.service.supervisor import Supervisor, close_all

pytestmark = pytest.mark.timeout(60)


async def test_a_failing_loop_is_logged_once_counted_and_restarted_until_it_runs(caplog):
    runs = 0
    started = asyncio.Event()

    async def loop() -> None:
        nonlocal runs
        runs += 1
        if runs <= 3:
            raise RuntimeError("boom")
        started.set()
        await asyncio.sleep(3600)

    sup = Supervisor(initial_backoff_s=0.01, max_backoff_s=0.04, stable_after_s=0.2)
    with caplog.at_level(logging.INFO, logger="app.service.supervisor"):
        sup.spawn("flaky", loop)
        await asyncio.wait_for(started.wait(), 10)
        st = sup.loops["flaky"]
        assert st.failures == 3 and st.restarts == 3 and not sup.healthy
        assert "flaky failed 3x, last: RuntimeError: boom" in sup.describe()
        await wait_for(lambda: sup.healthy, timeout_s=10)
        await sup.stop()
    tracebacks = [r for r in caplog.records if r.exc_info is not None]
    assert len(tracebacks) == 1 and "flaky" in tracebacks[0].getMessage()
    assert sum("failed again" in r.getMessage() for r in caplog.records) == 2
    assert st.state == "stopped"


async def test_a_loop_that_returns_is_finished_not_restarted():
    calls = 0

    async def once() -> None:
        nonlocal calls
        calls += 1

    sup = Supervisor(initial_backoff_s=0.01)
    task = sup.spawn("once", once)
    await task
    assert calls == 1 and sup.loops["once"].state == "finished" and sup.healthy
    await sup.stop()


async def test_close_all_runs_every_closer_whatever_the_others_did(caplog):
    closed: list[str] = []

    async def ok(name: str) -> None:
        closed.append(name)

    async def broken() -> None:
        raise OSError("device gone")

    async def hangs() -> None:
        await asyncio.sleep(3600)

    await close_all(
        [("a", lambda: ok("a")), ("broken", broken), ("hangs", hangs), ("b", lambda: ok("b"))],
        timeout_s=0.2,
    )
    assert closed == ["a", "b"]
    text = caplog.text
    assert "closing broken failed" in text and "closing hangs took longer" in text


class RaisingPresence(PresenceTracker):
    """The real tracker, made to raise in `update` while `failing` is set."""

    failing = True

    def update(self, reads):  # type: ignore[override]
        if self.failing:
            raise RuntimeError("presence exploded")
        return super().update(reads)


class ClosingPml:
    """The real PML client, recording that it was closed."""

    def __init__(self) -> None:
        self.inner = store_pml_client()
        self.closed = False

    def __getattr__(self, name: str):
        return getattr(self.inner, name)

    async def aclose(self) -> None:
        self.closed = True
        await self.inner.aclose()


async def test_a_raising_presence_is_logged_counted_unready_restarted_and_teardown_closes_all(caplog):
    presence = RaisingPresence(1, 1.0, 0.5)
    pml = ClosingPml()
    app, poller, _ = build_test_app(presence=presence, pml=pml)
    with caplog.at_level(logging.INFO):
        async with running(app) as client:
            orch = app.state.service.orchestrator
            orch.supervisor.stable_after_s = 0.3
            camera = orch.camera
            closes: list[str] = []
            real_close = camera.close

            async def camera_close() -> None:
                closes.append("camera")
                await real_close()
                raise OSError("camera close failed")  # teardown must still close the PML client

            camera.close = camera_close
            poller.push([])  # a round: the reader answers

            async def unready():
                r = await client.get("/readyz")
                return r if r.status_code == 503 and not r.json()["components"]["tasks"]["ok"] else None

            async def ready_reader():
                r = await client.get("/readyz")
                return r.json()["components"]["reader"]["ok"]

            await wait_for(ready_reader)
            poller.push([THESIS_EPC])
            r = await wait_for(unready)
            tasks = r.json()["components"]["tasks"]
            assert "reader rounds failed" in tasks["detail"] and "presence exploded" in tasks["detail"]
            assert tasks["info"]["reader rounds"]["failures"] >= 1
            metrics = (await client.get("/metrics")).text
            assert 'rfid_pose_task_failures_total{loop="reader rounds"} 1.0' in metrics

            presence.failing = False
            poller.push([THESIS_EPC])  # the restarted loop consumes rounds again

            async def posed():
                r = await client.get(f"/pose/{THESIS_EPC}")
                return r.status_code == 200 and r.json()["status"] != "pending"

            await wait_for(posed)
            await wait_for(lambda: orch.supervisor.healthy)
            assert (await client.get("/readyz")).json()["components"]["tasks"]["ok"] is True
    tracebacks = [
        r for r in caplog.records if r.exc_info is not None and "presence exploded" in str(r.exc_info[1])
    ]
    assert len(tracebacks) == 1
    assert "camera close failed" in caplog.text
    assert poller.stopped and closes == ["camera"] and pml.closed
