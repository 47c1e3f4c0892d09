"""The fleet view's own routes: `GET /pose/{epc}`, `GET /poses`, `GET /stations`, `/healthz`,
`/readyz`, and `/` (the fleet page of the dashboard). The websocket `/ws/poses` and `/metrics` are the
station's own routers, over the fleet's pose store and hub: the same JSON, the same problem bodies."""

from __future__ import annotations

import time
from pathlib import Path as FsPath
from typing import Annotated, Any

from fastapi import APIRouter, Path, Query, Request
from fastapi.responses import FileResponse, JSONResponse, Response

from app import __version__
from app.fleet.view import StationView
from app.models import Pose
from app.service.problems import PROBLEM_MEDIA_TYPE, ProblemError, problem_body, problem_responses
from app.service.routes.common import parse_epc, service_of
from app.service.routes.poses import EPC_DOC
from app.service.schemas import EXAMPLE_POSE, ComponentHealth, Liveness, Readiness

router = APIRouter()

STATIC_DIR = FsPath(__file__).resolve().parent.parent / "static"


def _fleet(request: Request) -> Any:
    return request.app.state.fleet


@router.get(
    "/pose/{epc}",
    response_model=Pose,
    tags=["poses"],
    summary="Newest pose of one EPC from any station",
    description=(
        "The newest pose of the box carrying `epc`, from whichever station saw it last (`station`). "
        "A box in an online station's field beats a departed one; then the later frame wins."
    ),
    responses={
        200: {"content": {"application/json": {"example": {**EXAMPLE_POSE, "station": "shelf-a"}}}},
        **problem_responses(404, 422),
    },
)
async def get_pose(
    request: Request,
    epc: Annotated[str, Path(description=EPC_DOC, examples=["354A57182C246FFFFFFFFFFF"])],
) -> Response:
    key = parse_epc(epc)
    found = service_of(request).store.get(key)
    if found is None:
        raise ProblemError(
            404, "Unknown EPC", f"EPC {key} has never been seen by any station", kind="unknown-epc"
        )
    return Response(found.json, media_type="application/json")


@router.get(
    "/poses",
    response_model=list[Pose],
    tags=["poses"],
    summary="Newest pose of every EPC any station has seen",
    description="Filter with `present` and `station`; oldest change first.",
)
async def get_poses(
    request: Request,
    present: Annotated[bool | None, Query(description="only boxes in a field (true) or gone (false)")] = None,
    station: Annotated[str | None, Query(description="only this station's boxes")] = None,
) -> Response:
    entries = service_of(request).store.all()
    if present is not None:
        entries = [e for e in entries if e.pose.present is present]
    if station is not None:
        entries = [e for e in entries if e.pose.station == station]
    return Response(b"[" + b",".join(e.json for e in entries) + b"]", media_type="application/json")


@router.get(
    "/stations",
    response_model=list[StationView],
    tags=["stations"],
    summary="Every station seen on the broker: online or offline, since when, how many boxes",
)
async def get_stations(request: Request) -> list[StationView]:
    views: list[StationView] = _fleet(request).view.station_views()
    return views


@router.get("/healthz", response_model=Liveness, tags=["health"], summary="Liveness: the process answers")
async def healthz() -> Liveness:
    return Liveness(version=__version__)


@router.get(
    "/readyz",
    response_model=Readiness,
    tags=["health"],
    summary="Readiness: connected to the broker",
    responses=problem_responses(503),
)
async def readyz(request: Request) -> Any:
    fleet = _fleet(request)
    sub = fleet.subscriber
    view = fleet.view
    info = {
        "broker": sub.broker.where,
        "connects": sub.connects,
        "disconnects": sub.disconnects,
        "last_error": sub.last_error,
        "messages": view.received,
        "stations": len(view.stations),
        "epcs": len(view.store),
    }
    detail = "connected" if sub.connected else f"not connected ({sub.last_error or 'connecting'})"
    now = time.monotonic()
    comp = ComponentHealth(ok=sub.connected, detail=detail, since_s=round(now - sub.since, 3), info=info)
    if sub.connected:
        return Readiness(ready=True, components={"broker": comp})
    body = problem_body(
        503,
        "Not ready",
        f"broker: {detail}",
        kind="not-ready",
        ready=False,
        components={"broker": comp.model_dump()},
    )
    return JSONResponse(body, status_code=503, media_type=PROBLEM_MEDIA_TYPE)


@router.get("/", include_in_schema=False)
async def index() -> FileResponse:
    return FileResponse(
        STATIC_DIR / "fleet.html", media_type="text/html", headers={"Cache-Control": "no-cache"}
    )
