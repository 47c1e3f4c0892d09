"""The camera interface: a capture on demand returns a frame taken after the request."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from datetime import datetime
from typing import Any

import numpy as np

from drivers.supervision import Spawn


@dataclass(frozen=True, slots=True)
class Frame:
    image: np.ndarray  # BGR uint8, H x W x 3
    index: int  # counter of frames produced by this camera
    captured_at: datetime  # UTC wall clock, for the pose JSON
    monotonic: float  # time.monotonic() at exposure, for "newer than the request"
    truth: Any = None  # ground truth from a synthetic camera (list of app.sim.render.BoxTruth)


@dataclass(slots=True)
class CameraStatus:
    source: str
    connected: bool
    frames: int = 0
    dropped: int = 0
    reconnects: int = 0
    last_frame_at: float | None = None
    last_error: str | None = None
    errors: dict[str, int] = field(default_factory=dict)


class CameraError(Exception):
    """The camera could not deliver a frame (device gone, file unreadable, timeout)."""


class Camera(ABC):
    """A source of current frames. Implementations must never return a frame exposed before the request."""

    @abstractmethod
    async def start(self, spawn: Spawn | None = None) -> None:
        """Open the source. A camera with a background thread runs it through `spawn` when given (its
        owner's supervisor: see drivers.supervision); cameras without one ignore it."""

    @abstractmethod
    async def capture(self, *, timeout_s: float = 2.0) -> Frame:
        """A frame whose exposure started after this call; raises CameraError."""

    @abstractmethod
    def status(self) -> CameraStatus: ...

    @abstractmethod
    async def close(self) -> None: ...

    async def __aenter__(self) -> Camera:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()
