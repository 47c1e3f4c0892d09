"""The dashboard: `GET /` serves the page (app/static/index.html), `GET /dashboard/scene` the surface
geometry it draws the poses on.

The page is plain HTML + ES modules + SVG under `app/static/` (mounted at `/static` by the app), with
no build step and nothing loaded from elsewhere. `/` and `/static/*` need no token (see
app.service.auth): a browser cannot put a bearer header on a navigation, and the page holds no data;
every call it makes (REST with `Authorization`, the websocket with `?token=`) is authenticated.

The scene is what the top view needs besides the poses: the camera's field of view on the surface
(the image border back-projected through the calibration onto Z = 0) and the antenna zones. No
setting describes an antenna's read range yet, so the zones are what the service can know: with the
synthetic camera, the simulated shelf (`app.sim.world.SHELF_MM`), where the simulated reader reads every
box; with a real camera, the field of view itself, marked `assumed` (SPEC §1: the camera's view is set
up to cover the antenna's read range).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from fastapi import APIRouter, Request
from fastapi.responses import FileResponse
from pydantic import BaseModel, Field

from app.service.problems import problem_responses
from app.service.routes.common import service_of

router = APIRouter(tags=["dashboard"])

STATIC_DIR = Path(__file__).resolve().parent.parent.parent / "static"
BORDER_SAMPLES = 12  # points per image edge: a distorted border is curved on the surface


class AntennaZone(BaseModel):
    antenna: int
    polygon: list[list[float]] = Field(description="[[X, Y], ...] on the surface, in `units`")
    source: str = Field(description="where the zone comes from: simulated shelf, or assumed = field of view")
    assumed: bool = False


class Scene(BaseModel):
    units: str
    calibration_model: str
    image_size: list[int]
    fov: list[list[float]] = Field(description="the camera's field of view on Z = 0: [[X, Y], ...]")
    antenna_zones: list[AntennaZone]
    camera_source: str
    reader_protocol: str
    reader_url: str | None
    antennas: list[int]
    lost_timeout_s: float


@router.get("/", include_in_schema=False)
async def index() -> FileResponse:
    # no-cache: an operator's tab that stays open for weeks picks up a new page on the next reload.
    return FileResponse(
        STATIC_DIR / "index.html", media_type="text/html", headers={"Cache-Control": "no-cache"}
    )


def field_of_view(calibration: Any, samples: int = BORDER_SAMPLES) -> list[list[float]]:
    """The image border (outer pixel edges), through the lens model, on the plane Z = 0."""
    w, h = calibration.image_size
    t = np.linspace(0.0, 1.0, samples, endpoint=False)
    x0, y0, x1, y1 = -0.5, -0.5, w - 0.5, h - 0.5
    border = np.concatenate(
        [
            np.c_[x0 + t * (x1 - x0), np.full_like(t, y0)],
            np.c_[np.full_like(t, x1), y0 + t * (y1 - y0)],
            np.c_[x1 - t * (x1 - x0), np.full_like(t, y1)],
            np.c_[np.full_like(t, x0), y1 - t * (y1 - y0)],
        ]
    )
    plane = calibration.ideal_to_plane(calibration.undistort_px(border), 0.0)
    return [[round(float(x), 3), round(float(y), 3)] for x, y in plane if np.isfinite(x) and np.isfinite(y)]


def _zones(settings: Any, units: str, fov: list[list[float]]) -> list[AntennaZone]:
    antennas = list(settings.reader.antennas)
    configured = getattr(settings.pose, "zones", {}) or {}
    if configured:
        # The shelf policy's zones (RFID_POSE_POSE__ZONES), as the policy uses them; antennas without
        # one read anywhere, drawn as the rest of this function would.
        out = [
            AntennaZone(antenna=a, polygon=[[float(x), float(y)] for x, y in poly], source="settings")
            for a in sorted(configured)
            for poly in configured[a]
        ]
        rest = [a for a in antennas if a not in configured]
        if not rest:
            return out
        return out + [z for z in _zones_without_settings(settings, units, fov) if z.antenna in rest]
    return _zones_without_settings(settings, units, fov)


def _zones_without_settings(settings: Any, units: str, fov: list[list[float]]) -> list[AntennaZone]:
    from drivers.cameras.registry import parse_camera_source

    antennas = list(settings.reader.antennas)
    if parse_camera_source(settings.camera.source).kind == "synthetic":
        from app.sim.world import SHELF_MM
        from app.units import convert_length

        sx, sy = (convert_length(v, "mm", units) for v in SHELF_MM)
        shelf = [[0.0, 0.0], [sx, 0.0], [sx, sy], [0.0, sy]]
        return [AntennaZone(antenna=a, polygon=shelf, source="simulated shelf") for a in antennas]
    return [
        AntennaZone(antenna=a, polygon=fov, source="assumed: the camera's field of view", assumed=True)
        for a in antennas
    ]


@router.get(
    "/dashboard/scene",
    response_model=Scene,
    summary="Surface geometry for the dashboard's top view",
    description=(
        "The camera's field of view on the surface (Z = 0) and the antenna zones, in the calibration's "
        "units, with the reader and camera the service was started with."
    ),
    responses=problem_responses(503),
)
async def scene(request: Request) -> Scene:
    svc = service_of(request)
    orch = svc.require_orchestrator()
    calib = orch.calibration
    fov = field_of_view(calib)
    s = svc.settings
    return Scene(
        units=calib.units,
        calibration_model=calib.model,
        image_size=list(calib.image_size),
        fov=fov,
        antenna_zones=_zones(s, calib.units, fov),
        camera_source=s.camera.source,
        reader_protocol=s.reader.protocol,
        reader_url=s.reader.url if orch.poller is not None else None,
        antennas=list(s.reader.antennas),
        lost_timeout_s=s.reader.lost_timeout_s,
    )
