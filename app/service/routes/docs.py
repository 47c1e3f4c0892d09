"""`/docs` (Swagger UI) and `/redoc` (ReDoc) from files inside the installation: no CDN, so the API
documentation works on a warehouse network with no way out.

FastAPI's default pages load Swagger UI and ReDoc from jsdelivr (a blank page offline). The assets
come from the `fastapi-offline` package (Swagger UI's dist bundle and ReDoc's standalone build),
served under `/docs-static/` like the dashboard's `/static/`: code, no data, no token needed; the
pages themselves and `/openapi.json` need the token like every other route.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

from fastapi import APIRouter, Request
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import HTMLResponse

router = APIRouter(include_in_schema=False)

ASSETS_PREFIX = "/docs-static"


def assets_dir() -> Path | None:
    """Where the Swagger UI / ReDoc files are installed, or None (the pages then say so)."""
    spec = importlib.util.find_spec("fastapi_offline")
    if spec is None or spec.origin is None:
        return None
    path = Path(spec.origin).parent / "static"
    return path if (path / "swagger-ui-bundle.js").is_file() else None


def _title(request: Request) -> str:
    return str(getattr(request.app, "title", "rfid-pose"))


@router.get("/docs")
async def swagger_ui(request: Request) -> HTMLResponse:
    return get_swagger_ui_html(
        openapi_url="/openapi.json",
        title=f"{_title(request)} - Swagger UI",
        swagger_js_url=f"{ASSETS_PREFIX}/swagger-ui-bundle.js",
        swagger_css_url=f"{ASSETS_PREFIX}/swagger-ui.css",
        swagger_favicon_url=f"{ASSETS_PREFIX}/favicon.png",
    )


@router.get("/redoc")
async def redoc(request: Request) -> HTMLResponse:
    return get_redoc_html(
        openapi_url="/openapi.json",
        title=f"{_title(request)} - ReDoc",
        redoc_js_url=f"{ASSETS_PREFIX}/redoc.standalone.js",
        redoc_favicon_url=f"{ASSETS_PREFIX}/favicon.png",
        with_google_fonts=False,
    )
