"""app.service.memory: start-up objects frozen out of the collector's walks; the native heap trimmed."""

from __future__ import annotations

import asyncio
import gc
import logging

import pytest
from service_doubles import build_test_app, running, wait_for

from app.service import memory

pytestmark = pytest.mark.timeout(60)


async def test_the_service_freezes_its_start_up_objects_and_trims_the_native_heap(caplog):
    app, _, _ = build_test_app()
    async with running(app):
        assert gc.get_freeze_count() > 10_000  # modules, schemas, OpenCV wrappers: frozen for good
        assert memory.freeze_startup_objects() is False  # once per process
        info = app.state.service.orchestrator.supervisor.info()
        assert info["native heap trim"]["state"] == "running"
        # A full collection no longer walks them: it only sees what was made since the freeze.
        assert len(gc.get_objects(generation=2)) < gc.get_freeze_count()


async def test_trim_loop_calls_malloc_trim_off_the_loop(caplog):
    if memory._malloc_trim() is None:
        pytest.skip("not glibc: nothing to trim")
    blocks = [bytearray(1 << 20) for _ in range(64)]  # 64 MB of native heap, then freed
    del blocks
    with caplog.at_level(logging.DEBUG, logger="app.service.memory"):
        task = asyncio.create_task(memory.trim_native_heap(interval_s=0.01))
        await wait_for(lambda: "malloc_trim: RSS" in caplog.text)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
    assert "malloc_trim: RSS" in caplog.text
