"""`opencv:<index|path|url>`: a cv2.VideoCapture drained by its own thread (Frigate's capture pattern).

Why a thread: a capture device queues frames, and a `read()` on demand would hand back the oldest one
queued, taken before the request. The thread reads continuously, keeps only the newest frame and
counts the ones nobody asked for (`dropped`). A capture on demand waits for a frame whose grab began
after the request, so it is never one that sat in a buffer while the box moved.

When the device fails (read returns nothing, the file ends, the USB cable is pulled) the thread
releases it, waits with a growing back-off and opens it again; each failure is counted by kind and the
status says what happened. Video files are throttled to their frame rate so that they behave like a
device instead of spinning the CPU at decoding speed, and are re-opened at their end (they loop).

A bug that escapes the thread (a backend that raises where it should return False) would end it
with the camera silently frozen. Started with a `spawn` (drivers.supervision), the thread is awaited
by a loop its owner supervises: its death is counted (`thread_died`), marks the camera disconnected
and is raised there, so the owner logs it, reports it and starts a new thread after a back-off.
Without one, the death is logged here with its traceback.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import threading
import time
from collections.abc import Callable
from datetime import UTC, datetime
from typing import Any

import cv2
import numpy as np

from drivers.cameras.base import Camera, CameraError, CameraStatus, Frame
from drivers.supervision import Spawn

log = logging.getLogger(__name__)

CaptureFactory = Callable[[int | str], Any]


def _default_factory(target: int | str) -> Any:
    return cv2.VideoCapture(target)


class OpenCVCamera(Camera):
    def __init__(
        self,
        target: int | str,
        *,
        source: str | None = None,
        width: int | None = None,
        height: int | None = None,
        fps: float | None = None,
        reconnect_delay_s: float = 0.2,
        max_reconnect_delay_s: float = 5.0,
        capture_factory: CaptureFactory = _default_factory,
    ) -> None:
        self.target = target
        self.width = width
        self.height = height
        self.fps = fps
        self.reconnect_delay_s = reconnect_delay_s
        self.max_reconnect_delay_s = max_reconnect_delay_s
        self._factory = capture_factory
        self._status = CameraStatus(source=source or f"opencv:{target}", connected=False)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._supervised: asyncio.Task[None] | None = None  # the owner's loop around the thread
        self._loop: asyncio.AbstractEventLoop | None = None
        self._waiters: list[tuple[float, asyncio.Future[Frame]]] = []
        self._latest: Frame | None = None
        self._latest_taken = True
        self._index = 0
        # A file (not a device index, not a stream URL) is throttled to its own frame rate.
        self._is_file = isinstance(target, str) and "://" not in target and not target.startswith("/dev/")

    # -- thread side ---------------------------------------------------------------------------------

    def _count_error(self, kind: str, message: str) -> None:
        with self._lock:
            self._status.errors[kind] = self._status.errors.get(kind, 0) + 1
            self._status.last_error = message
            self._status.connected = False

    def _open(self) -> Any | None:
        try:
            cap = self._factory(self.target)
        except Exception as exc:  # a backend may raise instead of returning a closed capture
            self._count_error("open_failed", f"cannot open {self._status.source}: {exc}")
            return None
        if not cap.isOpened():
            self._count_error("open_failed", f"cannot open {self._status.source}")
            with contextlib.suppress(Exception):
                cap.release()
            return None
        # Ask the driver to queue as little as it can; the thread drains whatever it queues anyway.
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
        if self.width:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.width)
        if self.height:
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height)
        if self.fps:
            cap.set(cv2.CAP_PROP_FPS, self.fps)
        return cap

    def _frame_period(self, cap: Any) -> float:
        if not self._is_file:
            return 0.0
        fps = self.fps or float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        return 1.0 / fps if fps > 0 else 1.0 / 30.0

    def _run(self) -> None:
        delay = self.reconnect_delay_s
        first = True
        while not self._stop.is_set():
            cap = self._open()
            if cap is None:
                self._stop.wait(delay)
                delay = min(delay * 2, self.max_reconnect_delay_s)
                continue
            if not first:
                with self._lock:
                    self._status.reconnects += 1
                log.info("camera %s re-opened", self._status.source)
            first = False
            with self._lock:
                self._status.connected = True
            period = self._frame_period(cap)
            try:
                ok = self._read_until_failure(cap, period)
            finally:
                with contextlib.suppress(Exception):
                    cap.release()
            if ok:
                delay = self.reconnect_delay_s  # a working session resets the back-off
            if not self._stop.is_set():
                self._stop.wait(delay)
                delay = min(delay * 2, self.max_reconnect_delay_s)

    def _read_until_failure(self, cap: Any, period: float) -> bool:
        """Read frames until the device fails or we stop; True when at least one frame came."""
        got_any = False
        next_due = time.monotonic()
        while not self._stop.is_set():
            if period:
                wait = next_due - time.monotonic()
                if wait > 0:
                    self._stop.wait(wait)
                next_due = max(next_due + period, time.monotonic() - period)
            grab_started = time.monotonic()
            try:
                ok, image = cap.read()
            except Exception as exc:  # pulled USB devices raise from some backends
                self._count_error("read_failed", f"{self._status.source}: read raised {exc}")
                return got_any
            if not ok or image is None:
                if self._is_file and got_any:
                    self._count_error("end_of_file", f"{self._status.source}: end of file, re-opening")
                else:
                    self._count_error("read_failed", f"{self._status.source}: read returned no frame")
                return got_any
            got_any = True
            self._publish(np.ascontiguousarray(image), grab_started)
        return got_any

    def _publish(self, image: np.ndarray, grab_started: float) -> None:
        with self._lock:
            self._index += 1
            frame = Frame(
                image=image, index=self._index, captured_at=datetime.now(UTC), monotonic=grab_started
            )
            ready = [fut for requested, fut in self._waiters if requested <= grab_started]
            self._waiters = [(r, f) for r, f in self._waiters if r > grab_started]
            if not self._latest_taken:
                self._status.dropped += 1  # the previous frame was replaced before anyone asked for it
            self._latest = frame
            self._latest_taken = bool(ready)
            self._status.frames += 1
            self._status.last_frame_at = time.monotonic()
            self._status.connected = True
        loop = self._loop
        if ready and loop is not None:
            # RuntimeError: the loop closed while we were reading; nobody is waiting any more.
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(self._resolve, ready, frame)

    @staticmethod
    def _resolve(futures: list[asyncio.Future[Frame]], frame: Frame) -> None:
        for fut in futures:
            if not fut.done():
                fut.set_result(frame)

    # -- loop side -----------------------------------------------------------------------------------

    async def start(self, spawn: Spawn | None = None) -> None:
        if self._thread is not None or self._supervised is not None:
            return
        self._loop = asyncio.get_running_loop()
        if spawn is not None:
            self._supervised = spawn(f"camera capture {self._status.source}", self._capture_thread)
            return
        name = f"camera {self._status.source}"
        self._thread = threading.Thread(target=self._run_logged, name=name, daemon=True)
        self._thread.start()

    def _run_logged(self) -> None:
        try:
            self._run()
        except Exception as exc:
            self._thread_died(exc)
            log.exception("camera %s: capture thread died; no more frames", self._status.source)

    def _thread_died(self, exc: BaseException) -> None:
        why = f"{type(exc).__name__}: {exc}"
        self._count_error("thread_died", f"{self._status.source}: capture thread died: {why}")

    async def _capture_thread(self) -> None:
        """Run one capture thread and wait for its end; raise what ended it (for a supervisor)."""
        if self._stop.is_set():
            return
        loop = asyncio.get_running_loop()
        ended: asyncio.Future[BaseException | None] = loop.create_future()

        def body() -> None:
            error: BaseException | None = None
            try:
                self._run()
            except BaseException as exc:  # handed to the awaiting loop, which raises it
                error = exc
            with contextlib.suppress(RuntimeError):  # the loop is closed: nobody awaits the end
                loop.call_soon_threadsafe(_settle, ended, error)

        self._thread = threading.Thread(target=body, name=f"camera {self._status.source}", daemon=True)
        self._thread.start()
        error = await ended
        if error is not None:
            self._thread_died(error)
            raise RuntimeError(
                f"camera {self._status.source}: capture thread died: {type(error).__name__}: {error}"
            ) from error

    async def capture(self, *, timeout_s: float = 2.0) -> Frame:
        if (self._thread is None and self._supervised is None) or self._stop.is_set():
            raise CameraError("camera is not started")
        requested = time.monotonic()
        fut: asyncio.Future[Frame] = asyncio.get_running_loop().create_future()
        with self._lock:
            self._waiters.append((requested, fut))
        try:
            async with asyncio.timeout(timeout_s):
                return await fut
        except TimeoutError:
            with self._lock:
                self._waiters = [(r, f) for r, f in self._waiters if f is not fut]
                why = self._status.last_error if not self._status.connected else None
                self._status.errors["timeout"] = self._status.errors.get("timeout", 0) + 1
            raise CameraError(
                f"no frame from {self._status.source} within {timeout_s} s" + (f" ({why})" if why else "")
            ) from None

    def status(self) -> CameraStatus:
        with self._lock:
            # A copy, with its own errors dict, so the caller never sees the thread mutate it.
            return dataclasses.replace(self._status, errors=dict(self._status.errors))

    async def close(self) -> None:
        self._stop.set()
        supervised, self._supervised = self._supervised, None
        if supervised is not None:
            supervised.cancel()  # the owner's loop; the thread itself ends on _stop, joined below
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await supervised
        thread, self._thread = self._thread, None
        if thread is not None:
            # A read blocked on a dead device may never return; the thread is a daemon, so don't hang.
            await asyncio.to_thread(thread.join, 5.0)
            if thread.is_alive():
                log.warning("camera thread of %s did not stop within 5 s", self._status.source)
        with self._lock:
            waiters, self._waiters = self._waiters, []
            self._status.connected = False
        for _, fut in waiters:
            if not fut.done():
                fut.set_exception(CameraError("camera closed"))


def _settle(fut: asyncio.Future[BaseException | None], error: BaseException | None) -> None:
    if not fut.done():
        fut.set_result(error)
