"""`/healthz` (the process answers; never needs a token) and `/readyz` (reader, camera, PML store)."""

from __future__ import annotations

import time
from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse

from app import __version__
from app.service.problems import PROBLEM_MEDIA_TYPE, problem_body, problem_responses
from app.service.routes.common import service_of
from app.service.schemas import ComponentHealth, Liveness, Readiness

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Liveness, summary="Liveness: the process answers")
async def healthz() -> Liveness:
    return Liveness(version=__version__)


@router.get(
    "/readyz",
    response_model=Readiness,
    summary="Readiness: reader, camera and PML store answer, no background loop failing",
    description=(
        "200 when reader, camera and PML store answer and no background loop (`tasks`) is failing; "
        "otherwise 503 with a problem body whose `components` say which is not ready."
    ),
    responses=problem_responses(503),
)
async def readyz(request: Request) -> Any:
    svc = service_of(request)
    orch = svc.orchestrator
    now = time.monotonic()
    if orch is None:
        comps = {
            n: ComponentHealth(ok=False, detail="starting", since_s=0.0)
            for n in ("reader", "camera", "pml", "tasks")
        }
    else:
        info: dict[str, dict[str, Any]] = {"reader": {}, "camera": {}, "pml": {}}
        if orch.poller is not None:
            st = orch.poller.status()
            info["reader"] = {
                "url": st.url,
                "protocol": st.protocol,
                "rounds": st.rounds,
                "reconnects": st.reconnects,
                "errors": dict(st.errors),
                "last_error": st.last_error,
            }
        cam = orch.camera.status()
        info["camera"] = {
            "source": cam.source,
            "frames": cam.frames,
            "dropped": cam.dropped,
            "reconnects": cam.reconnects,
            "errors": dict(cam.errors),
            "last_error": cam.last_error,
        }
        info["pml"] = dict(orch.pml.stats())
        info["tasks"] = orch.supervisor.info()
        comps = {
            name: ComponentHealth(
                ok=h.ok, detail=h.detail, since_s=round(now - h.since, 3), info=info.get(name, {})
            )
            for name, h in orch.health.items()
        }
    ready = all(c.ok for c in comps.values())
    if ready:
        return Readiness(ready=True, components=comps)
    down = ", ".join(f"{n}: {c.detail}" for n, c in comps.items() if not c.ok)
    body = problem_body(
        503,
        "Not ready",
        down,
        kind="not-ready",
        ready=False,
        components={n: c.model_dump() for n, c in comps.items()},
    )
    return JSONResponse(body, status_code=503, media_type=PROBLEM_MEDIA_TYPE)
