"""What the routes reach through `request.app.state.service`: the running parts of one app instance."""

from __future__ import annotations

import asyncio
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from app.service.hub import Hub
from app.service.metrics import ServiceMetrics
from app.service.pose_store import PoseStore
from app.settings import Settings

if TYPE_CHECKING:
    from app.service.orchestrator import Orchestrator


@dataclass
class Service:
    settings: Settings
    store: PoseStore
    hub: Hub
    metrics: ServiceMetrics
    orchestrator: Orchestrator | None = None  # set by the lifespan once the parts are up
    # POST /detect decodes and poses whole images: at most this many at once, and few waiting.
    detect_slots: asyncio.Semaphore = field(default_factory=lambda: asyncio.Semaphore(2))
    detect_waiting: int = 0
    max_detect_waiting: int = 4

    def require_orchestrator(self) -> Orchestrator:
        from app.service.problems import ProblemError

        if self.orchestrator is None:
            raise ProblemError(503, "Service starting", "the service is not running yet", kind="not-ready")
        return self.orchestrator
