"""`file:<path>`: a still image on disk, read again at every capture.

Re-reading makes the file a live source: replace the image (e.g. `cp photo2.jpg current.jpg`) and the
next capture sees it. Decoding runs in a worker thread so that a large JPEG never blocks the loop.
"""

from __future__ import annotations

import asyncio
import itertools
import logging
import time
from datetime import UTC, datetime
from pathlib import Path

import cv2
import numpy as np

from drivers.cameras.base import Camera, CameraError, CameraStatus, Frame
from drivers.supervision import Spawn

log = logging.getLogger(__name__)


class StillCamera(Camera):
    def __init__(self, path: str | Path, *, source: str | None = None) -> None:
        self.path = Path(path)
        self._status = CameraStatus(source=source or f"file:{self.path}", connected=False)
        self._counter = itertools.count(1)
        self._closed = False

    async def start(self, spawn: Spawn | None = None) -> None:
        # Nothing runs in the background (each capture reads the file), so `spawn` is not needed.
        # A missing file at start is reported, not fatal: it may be written later.
        if self.path.is_file():
            self._status.connected = True
        else:
            self._fail("missing", f"{self.path} does not exist")

    def _fail(self, kind: str, message: str) -> None:
        self._status.connected = False
        self._status.last_error = message
        self._status.errors[kind] = self._status.errors.get(kind, 0) + 1

    def _read(self) -> np.ndarray:
        data = np.fromfile(self.path, dtype=np.uint8)  # OSError if missing; imdecode copes with any path
        image = cv2.imdecode(data, cv2.IMREAD_COLOR)
        if image is None:
            raise ValueError(f"{self.path} is not an image OpenCV can decode")
        return image

    async def capture(self, *, timeout_s: float = 2.0) -> Frame:
        if self._closed:
            raise CameraError("camera is closed")
        requested = time.monotonic()
        try:
            async with asyncio.timeout(timeout_s):
                image = await asyncio.to_thread(self._read)
        except TimeoutError:
            self._fail("timeout", f"reading {self.path} took longer than {timeout_s} s")
            raise CameraError(self._status.last_error) from None
        except OSError as exc:
            self._fail("unreadable", f"cannot read {self.path}: {exc.strerror or exc}")
            raise CameraError(self._status.last_error) from None
        except ValueError as exc:
            self._fail("undecodable", str(exc))
            raise CameraError(str(exc)) from None
        now = time.monotonic()
        # The file is read after the request, so the frame is current by construction.
        frame = Frame(
            image=image,
            index=next(self._counter),
            captured_at=datetime.now(UTC),
            monotonic=max(now, requested),
        )
        self._status.connected = True
        self._status.frames += 1
        self._status.last_frame_at = now
        return frame

    def status(self) -> CameraStatus:
        return self._status

    async def close(self) -> None:
        self._closed = True
        self._status.connected = False
