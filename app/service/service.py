"""What the routes reach through `request.app.state.service`: the running parts of one app instance."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from app.service.hub import Hub
from app.service.metrics import ServiceMetrics
from app.service.pose_store import PoseStore
from app.settings import Settings

if TYPE_CHECKING:
    from app.service.orchestrator import Orchestrator
    from app.service.uploads import UploadPool


@dataclass
class Service:
    settings: Settings
    store: PoseStore
    hub: Hub
    metrics: ServiceMetrics
    orchestrator: Orchestrator | None = None  # set by the lifespan once the parts are up
    # POST /detect decodes and poses whole images in its own bounded pool (see app.service.uploads).
    uploads: UploadPool | None = None  # set by the lifespan, like the orchestrator

    def shutting_down(self) -> None:
        """The stop signal came (called from the signal handler): uploads answer 503 now, so open
        requests end before the grace period instead of being cancelled at its end (a 500)."""
        if self.uploads is not None:
            self.uploads.close_soon()

    def require_orchestrator(self) -> Orchestrator:
        from app.service.problems import ProblemError

        if self.orchestrator is None:
            raise ProblemError(503, "Service starting", "the service is not running yet", kind="not-ready")
        return self.orchestrator
