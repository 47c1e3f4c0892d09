"""`GET /tags`: what the reader sees now (tags read within the lost timeout), with their presence."""

from __future__ import annotations

import time

from fastapi import APIRouter, Request

from app.epc import epc_to_urn
from app.service.routes.common import service_of
from app.service.schemas import TagView

router = APIRouter(tags=["tags"])


@router.get(
    "/tags",
    response_model=list[TagView],
    summary="Tags in the reader's field now",
    description=(
        "Tags read within the presence lost timeout, newest read first. `present` is the presence rule's "
        "verdict (N reads within T seconds, not yet lost), which is what triggers posing."
    ),
)
async def get_tags(request: Request) -> list[TagView]:
    svc = service_of(request)
    orch = svc.require_orchestrator()
    now = time.monotonic()
    horizon = svc.settings.reader.lost_timeout_s
    tags = [t for t in orch.tags.values() if t.present or now - t.last_seen <= horizon]
    tags.sort(key=lambda t: t.last_seen, reverse=True)
    return [
        TagView(
            epc=t.epc,
            urn=epc_to_urn(t.epc),
            antenna=t.antenna,
            rssi_dbm=t.rssi_dbm,
            last_seen_s=round(max(0.0, now - t.last_seen), 3),
            reads=t.reads,
            present=t.present,
        )
        for t in tags
    ]
