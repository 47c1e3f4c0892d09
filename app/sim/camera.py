"""`synthetic`: a Camera that renders the simulated shelf (`app.sim.world.World`) with the project's
renderer (`app.sim.render`), each frame carrying the ground truth of every box in it.

A capture takes the world's state *after* the request and renders it in a worker thread, so the
frame is current by construction, and the event loop never runs the renderer. Rendering a frame
costs tens of milliseconds at 640x480; while the world has not changed since the last frame the same
pixels are served again with a new index and time (`reuse_unchanged`, on by default) — a still
scene under a camera whose sensor noise happens to repeat — so that re-posing a box that stays
costs the pose core, not the simulation.
"""

from __future__ import annotations

import asyncio
import itertools
import logging
import threading
import time
from datetime import UTC, datetime
from typing import Any

from drivers.cameras.base import Camera, CameraError, CameraStatus, Frame
from drivers.supervision import Spawn

log = logging.getLogger(__name__)


class SyntheticCamera(Camera):
    def __init__(
        self,
        world: Any | None,
        *,
        camera_model: Any | None = None,
        width: int | None = None,
        height: int | None = None,
        source: str = "synthetic",
        seed: int | None = None,
        reuse_unchanged: bool = True,
        photometry: Any | None = None,
    ) -> None:
        from app.sim.render import CameraModel
        from app.sim.world import World

        self.world = world if world is not None else World()
        self._no_world = world is None
        self.model = camera_model or CameraModel.thesis_bench(width or 640, height or 480)
        self.reuse_unchanged = reuse_unchanged
        self.photometry = photometry
        self._seed = seed
        self._status = CameraStatus(source=source, connected=False)
        self._counter = itertools.count(1)
        self._cache: tuple[int, Any] | None = None  # (world version, RenderResult)
        self._render_lock = threading.Lock()
        self._closed = False

    def calibration(self) -> Any:
        """The exact pinhole calibration of the simulated camera (what a perfect calibration finds)."""
        return self.model.to_calibration()

    async def start(self, spawn: Spawn | None = None) -> None:
        # Renders on demand, nothing in the background: `spawn` is not needed.
        if self._no_world:
            log.warning("synthetic camera without a world or scene file: it shows an empty shelf")
        self._closed = False
        self._status.connected = True

    def _render(self) -> tuple[Any, float]:
        from app.sim.render import render

        with self._render_lock:
            version, placements = self.world.snapshot()
            taken = time.monotonic()
            cached = self._cache
            if self.reuse_unchanged and cached is not None and cached[0] == version:
                return cached[1], taken
            seed = None if self._seed is None else self._seed + version
            kwargs: dict[str, Any] = {"seed": seed}
            if self.photometry is not None:
                kwargs["photometry"] = self.photometry
            result = render(placements, self.model, **kwargs)
            result.image.setflags(write=False)  # frames may share it (reuse_unchanged): nobody may draw on it
            self._cache = (version, result)
            return result, taken

    async def capture(self, *, timeout_s: float = 2.0) -> Frame:
        if self._closed:
            raise CameraError("camera is closed")
        try:
            async with asyncio.timeout(timeout_s):
                result, taken = await asyncio.to_thread(self._render)
        except TimeoutError:
            self._count("timeout", f"rendering took longer than {timeout_s} s")
            raise CameraError(self._status.last_error) from None
        except Exception as exc:  # a renderer bug must read as a camera failure, not kill the caller
            log.exception("synthetic render failed")
            self._count("render_failed", f"render failed: {exc}")
            raise CameraError(self._status.last_error) from None
        self._status.frames += 1
        self._status.last_frame_at = time.monotonic()
        self._status.connected = True
        return Frame(
            image=result.image, index=next(self._counter), captured_at=datetime.now(UTC), monotonic=taken,
            truth=list(result.truths),
        )

    def _count(self, kind: str, message: str) -> None:
        self._status.errors[kind] = self._status.errors.get(kind, 0) + 1
        self._status.last_error = message

    def status(self) -> CameraStatus:
        return self._status

    async def close(self) -> None:
        self._closed = True
        self._status.connected = False
