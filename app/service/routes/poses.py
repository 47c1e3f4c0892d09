"""`GET /pose/{epc}` and `GET /poses`: the latest pose of one EPC, or of all.

Bodies are the JSON the pose store serialised when the pose was stored, sent as they are: no
pydantic round trip per request (this is the hot path of the service).
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path, Query, Request
from fastapi.responses import Response

from app.models import Pose
from app.service.orchestrator import NotPresent
from app.service.problems import ProblemError, problem_responses
from app.service.routes.common import parse_epc, service_of
from app.service.schemas import EXAMPLE_AMBIGUOUS, EXAMPLE_AMBIGUOUS_SHELF, EXAMPLE_POSE

router = APIRouter(tags=["poses"])

MAX_PAGE = 10_000

EPC_DOC = (
    "24 hexadecimal digits (either case) or an EPC URN such as urn:epc:id:sgtin:0614141.812345.12345; "
    "the answer names it in canonical upper-case hex"
)


@router.get(
    "/pose/{epc}",
    response_model=Pose,
    summary="Latest pose of one EPC",
    description=(
        "The latest pose of the box carrying `epc`. A pose that could not be determined is still **200**, "
        "with `status` saying why (`no_pattern`, `ambiguous`, `not_in_view`, `pml_error`, `camera_error`, "
        "`reader_error`, `pending`) and `detail` in words; P and R are then null (an `ambiguous` pose of the "
        "shelf policy lists its `candidates`). A box that left the field keeps its last "
        "pose with `present: false`. With `fresh=true` the answer waits (up to the configured timeout) for a "
        "pose from a frame taken after the request."
    ),
    responses={
        200: {
            "content": {
                "application/json": {
                    "examples": {
                        "ok": {"summary": "a box posed", "value": EXAMPLE_POSE},
                        "ambiguous": {"summary": "two EPCs in the field", "value": EXAMPLE_AMBIGUOUS},
                        "ambiguous_shelf": {
                            "summary": "two boxes of one SKU, nothing tells them apart (shelf policy)",
                            "value": EXAMPLE_AMBIGUOUS_SHELF,
                        },
                    }
                }
            }
        },
        **problem_responses(404, 409, 422, 504),
    },
)
async def get_pose(
    request: Request,
    epc: Annotated[str, Path(description=EPC_DOC, examples=["354A57182C246FFFFFFFFFFF"])],
    fresh: Annotated[
        bool, Query(description="wait for a pose from a frame taken after this request")
    ] = False,
) -> Response:
    key = parse_epc(epc)
    svc = service_of(request)
    if fresh:
        orch = svc.require_orchestrator()
        try:
            stored = await orch.fresh_pose(key, svc.settings.pose.fresh_timeout_s)
        except NotPresent:
            known = svc.store.get(key) is not None
            raise ProblemError(
                409 if known else 404,
                "Not in the field" if known else "Unknown EPC",
                f"EPC {key} is not in the reader's field now, so no fresh frame can show it"
                + ("; GET without fresh=true gives its last pose" if known else "; it was never seen"),
                kind="not-present" if known else "unknown-epc",
            ) from None
        except TimeoutError:
            raise ProblemError(
                504,
                "No fresh pose in time",
                f"no pose of {key} from a new frame within {svc.settings.pose.fresh_timeout_s:g} s",
                kind="fresh-timeout",
            ) from None
    else:
        found = svc.store.get(key)
        if found is None:
            raise ProblemError(
                404, "Unknown EPC", f"EPC {key} has never been seen by this service", kind="unknown-epc"
            )
        stored = found
    return Response(stored.json, media_type="application/json")


@router.get(
    "/poses",
    response_model=list[Pose],
    summary="Latest pose of every EPC seen",
    description=(
        "Every EPC the service has seen, present or not (filter with `present`), oldest change first. "
        "Paginated with `limit` and `offset` (without `limit`: all of them, as before); the answer's "
        "`X-Total-Count` header gives the number of matching EPCs and, when more follow, a "
        '`Link: <...>; rel="next"` header the next page. The order is by last change, so an EPC posed '
        "again while a client pages moves to the end (it may be seen twice, never lost: the last page "
        "has it)."
    ),
    responses={
        200: {
            "content": {"application/json": {"example": [EXAMPLE_POSE]}},
            "headers": {
                "X-Total-Count": {"description": "matching EPCs, all pages", "schema": {"type": "integer"}},
                "Link": {
                    "description": 'the next page (rel="next"), when there is one',
                    "schema": {"type": "string"},
                },
            },
        },
        **problem_responses(422),
    },
)
async def get_poses(
    request: Request,
    present: Annotated[
        bool | None, Query(description="only boxes in the field (true) or gone (false)")
    ] = None,
    limit: Annotated[
        int | None, Query(ge=1, le=MAX_PAGE, description=f"at most this many (1..{MAX_PAGE}); default: all")
    ] = None,
    offset: Annotated[int, Query(ge=0, description="skip this many first")] = 0,
) -> Response:
    entries = service_of(request).store.all()
    if present is not None:
        entries = [e for e in entries if e.pose.present is present]
    total = len(entries)
    page = entries[offset : offset + limit] if limit is not None else entries[offset:]
    headers = {"X-Total-Count": str(total)}
    if limit is not None and offset + limit < total:
        nxt = request.url.include_query_params(offset=offset + limit, limit=limit)
        headers["Link"] = f'<{nxt.path}?{nxt.query}>; rel="next"'
    body = b"[" + b",".join(e.json for e in page) + b"]"
    return Response(body, media_type="application/json", headers=headers)
